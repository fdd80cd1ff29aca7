"""The client of ``omniunet-serve``: one frame in, one map out.

Every failure is an :class:`~omniunet_edge.errors.OmniUnetError`: ``InputError`` when the
frame is refused (locally, over the size limit or not a plain array; or by the service,
with its reason), ``ServiceError`` when the service cannot be reached or does not answer
(no socket, connection refused, timed out, closed mid-reply, busy past the timeout,
stopping). A call whose ``timeout`` ran out raises :class:`ServiceTimeout`, a
``ServiceError`` whose message says what timed out and after how many seconds. A full
listen backlog (``EAGAIN`` on connect) and a ``busy`` reply are retried with a short
backoff until ``timeout`` runs out.
"""

from __future__ import annotations

import errno
import math
import socket
import time
from pathlib import Path

import numpy as np

from ..errors import InputError, OmniUnetError, ServiceError, one_line
from .protocol import MAX_REQUEST, decode_meta, encode_npz, length_prefix, recv_message

#: The largest reply read (on the wire and decoded): labels and confidence of the model's
#: size (3.2 MB at 720x900) and meta, with room to spare.
MAX_REPLY = 256 * 2**20
_BACKOFF_FIRST, _BACKOFF_MAX = 0.005, 0.1


class _Retry(Exception):
    """The service is busy, or its backlog is full: try again after a pause."""


__all__ = ["InputError", "ServiceError", "ServiceTimeout", "request"]


class ServiceTimeout(ServiceError):
    """The call's ``timeout`` ran out: ``what`` timed out (connecting, sending the request,
    waiting for the reply) after ``timeout_s`` seconds, at ``socket_path``."""

    def __init__(self, what: str, timeout_s: float, socket_path: str) -> None:
        super().__init__(f"{what} omniunet-serve at {socket_path} timed out after {timeout_s:g} s (the call's timeout)")
        self.what, self.timeout_s, self.socket_path = what, timeout_s, socket_path


def request(socket_path: str | Path, rgb, depth=None, thermal=None, *, deadline_ms: float | None = None,
            registered: bool = False, timeout: float = 30.0, max_request: int = MAX_REQUEST) -> dict:
    """Client side: send one frame to the ``omniunet-serve`` listening at ``socket_path``
    and return its map.

    ``request(socket_path, rgb, depth=None, thermal=None, *, deadline_ms=None,
    registered=False, timeout=30.0, max_request=MAX_REQUEST) -> dict``

    Args:
        socket_path: the service's Unix socket (its ``--socket``).
        rgb: (H, W, 3) uint8, RGB: the colour frame on the depth grid (raw: the rig's size,
            1280x720 on MaRTA; registered: the model's size).
        depth: (H, W) float metres, or uint16 scaled by the service's ``depth_scale``
            (RealSense: 1 mm); None: run without depth (flagged).
        thermal: float Celsius, on the thermal grid (raw: 640x480 on MaRTA) or, registered,
            the model's size; None: run without thermal (flagged).
        deadline_ms: this frame's deadline; the reply's ``late`` says whether it was missed.
        registered: the frames are already registered and cropped to the model's size.
        timeout: seconds for the whole call: connecting (retries included), sending, and
            the reply; None waits as long as it takes.
        max_request: the service's request limit (its ``--max-request-mb``); a larger frame
            is refused here, unsent.

    Returns:
        ``{"labels": (H, W) uint8 class ids, "confidence": (H, W) float32, "modalities":
        [sensor names used], "flags": {flag: count}, "timings": {stage: ms}, "late": bool}``
        (H, W the model's size).

    Raises:
        InputError: the frame was refused, here or by the service (its reason).
        ServiceTimeout: no answer within ``timeout`` (a ServiceError; it says what timed
            out and the timeout in seconds).
        ServiceError: the service could not be reached, closed the connection, stayed
            busy, or is stopping.
    """
    if timeout is not None and not (isinstance(timeout, (int, float)) and timeout > 0):
        raise InputError(f"timeout must be a positive number of seconds or None, got {timeout!r}")
    arrays = {"rgb": rgb}
    if depth is not None:
        arrays["depth"] = depth
    if thermal is not None:
        arrays["thermal"] = thermal
    if deadline_ms is not None:
        arrays["deadline_ms"] = np.float64(deadline_ms)
    if registered:
        arrays["registered"] = np.bool_(True)
    try:
        raw = sum(np.asarray(a).nbytes for a in arrays.values())
        if raw > max_request:  # refused before encoding a copy of it
            raise InputError(f"frame of {raw} bytes is over the {max_request}-byte limit")
        payload = encode_npz(arrays)
    except OmniUnetError:
        raise
    except Exception as exc:  # noqa: BLE001 - np.asarray/np.savez of whatever the caller passed
        raise InputError(one_line(f"frame cannot be sent: {type(exc).__name__}: {exc}")) from None
    if len(payload) > max_request:
        raise InputError(f"message of {len(payload)} bytes is over the {max_request}-byte limit")
    end = time.monotonic() + timeout if timeout is not None else math.inf
    pause = _BACKOFF_FIRST
    busy: _Retry | None = None
    while True:
        try:
            return _exchange(str(socket_path), payload, end, timeout)
        except _Retry as why:
            busy = why
            if time.monotonic() + pause >= end:
                break
            time.sleep(pause)
            pause = min(2 * pause, _BACKOFF_MAX)
        except ServiceTimeout:
            if busy is None:
                raise
            break
    raise ServiceError(one_line(f"omniunet-serve at {socket_path} stayed busy for {timeout:g} s: {busy}"))


def _exchange(path: str, payload: bytes, end: float, timeout: float | None) -> dict:
    """One connection: send the request, read the reply."""
    def timed_out(what: str) -> ServiceTimeout:
        return ServiceTimeout(what, timeout, path)

    def left(what: str) -> float | None:
        remaining = end - time.monotonic()
        if remaining <= 0:
            raise timed_out(what)
        return None if remaining == math.inf else remaining

    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(left("connecting to"))
        try:
            s.connect(path)
        except (BlockingIOError, InterruptedError) as exc:  # EAGAIN: the listen backlog is full
            raise _Retry("its listen backlog is full") from exc
        except FileNotFoundError:
            raise ServiceError(f"no omniunet-serve at {path}: no such socket") from None
        except ConnectionRefusedError:
            raise ServiceError(f"connection refused at {path}: omniunet-serve is not running") from None
        except TimeoutError:
            raise timed_out("connecting to") from None
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                raise _Retry("its listen backlog is full") from exc
            raise ServiceError(one_line(f"cannot connect to omniunet-serve at {path}: {exc}")) from None
        send_failed: OSError | None = None
        try:
            s.settimeout(left("sending the request to"))
            s.sendall(length_prefix(len(payload)))
            s.sendall(payload)
        except TimeoutError:
            raise timed_out("sending the request to") from None
        except OSError as exc:  # refused mid-send (over a limit, busy): its reply is already here
            send_failed = exc
        try:
            s.settimeout(left("waiting for the reply of"))
            reply = recv_message(s, limit=MAX_REPLY, max_decoded=MAX_REPLY)
        except TimeoutError:
            raise timed_out("waiting for the reply of") from None
        except (ConnectionError, OSError) as exc:
            if send_failed is not None:
                raise ServiceError(one_line(f"omniunet-serve at {path} closed the connection while the request"
                                            f" was sent: {send_failed}")) from None
            raise ServiceError(one_line(f"omniunet-serve at {path} closed the connection mid-reply: {exc}")) from None
        except InputError as exc:
            raise ServiceError(one_line(f"malformed reply from omniunet-serve at {path}: {exc}")) from None
    try:
        meta = decode_meta(reply["meta"])
        if not isinstance(meta, dict):
            raise TypeError(f"meta is a {type(meta).__name__}")
    except Exception as exc:  # noqa: BLE001 - whatever a confused service sent
        raise ServiceError(one_line(f"malformed reply from omniunet-serve at {path}: {type(exc).__name__}: {exc}")) \
            from None
    if "error" in meta:
        reason = one_line(str(meta["error"]))
        kind = meta.get("kind", "input")
        if meta.get("busy") or kind == "busy":
            raise _Retry(reason)
        if kind == "input":
            raise InputError(reason)
        raise ServiceError(f"omniunet-serve at {path}: {reason}")
    if "labels" not in reply or "confidence" not in reply:
        raise ServiceError(f"malformed reply from omniunet-serve at {path}: no labels or confidence")
    return {"labels": reply["labels"], "confidence": reply["confidence"], **meta}
