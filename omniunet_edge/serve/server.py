"""``omniunet-serve``: one warm ``Segmenter`` behind a Unix socket, for systemd.

The rover software that does not use ROS 2 sends frames to a long-running service instead
of loading the model (and on a Jetson, the TensorRT engine) itself; the wire format is
:mod:`.protocol`'s, the client :mod:`.client`'s. The service fails closed:

* **One owner per socket.** :class:`SocketClaim` takes an ``flock`` on ``PATH.lock``
  (which holds the owner's pid) and probes ``PATH`` with a connect, before the model is
  loaded. A second instance on the path of a live one (lock held, or anything answering
  there) is refused with one line on stderr and exit status 1; a stale socket (lock free,
  connection refused) is replaced; a path that is not a socket is never deleted. A missing
  socket directory, a path too long for a Unix socket or an unbindable path is one line
  naming the path.
* **Bounded threads.** One I/O thread (a selector: accept, non-blocking reads and writes,
  every timeout) and ``Limits.workers`` worker threads (decode, segment, encode; the
  warm-up and heartbeat inferences run there too); no thread per connection. At most
  ``Limits.max_connections`` are open: past that, a connection idle for 0.5 s or more is
  closed with a ``busy`` reply to make room, or, when none is, the newcomer gets a
  ``busy`` reply. The listen backlog is ``Limits.backlog``.
* **Bounded time.** A request must arrive whole within ``Limits.read_timeout`` of its first
  byte (else a ``timeout`` reply and hang-up); a connection with no request begun is closed
  after ``Limits.idle_timeout``; a reply not taken within ``read_timeout`` is dropped.
* **Bounded memory.** Every byte held for a request (its wire bytes, received into an
  anonymous mapping returned to the system afterwards; its decoded arrays; its reply) is
  reserved from one budget of ``Limits.budget`` bytes across all connections. A request
  that does not fit waits, unread, up to ``Limits.busy_wait``, then gets a ``busy`` reply
  (the client retries). :func:`.protocol.decode_npz` reads the zip directory and every
  ``.npy`` header first and refuses more than ``Limits.max_members`` members, an inflated
  size or a declared array size over ``Limits.max_decoded``, a compression other than
  deflate, and object, structured, string or complex dtypes, before allocating anything.
* **Every failure is a reply.** A refused message or frame gets ``{"error": reason,
  "kind": "input"}``, and the connection is closed after a refused message (the stream may
  be out of step). :func:`answer` never raises: every ``OmniUnetError``, ``ValueError`` and
  ``TypeError`` of the Segmenter becomes an error reply, and anything else is logged with
  its traceback and answered with ``kind: "internal"``. No handler error stops a thread.
* **Clean stop.** :func:`serve` returns when ``stop`` is set (the CLI sets it on SIGTERM and
  SIGINT): it stops accepting (connections already in the backlog are taken) and removes
  the socket, answers idle connections ``stopping``, lets every request already begun
  arrive, run and get its reply within ``drain_timeout`` (10 s), joins the I/O thread and
  every worker, then removes the lock. The interpreter never exits while a worker is inside
  ONNX Runtime: if one still is after the drain timeout, its client gets a ``stopping``
  reply, the socket and lock are removed, :class:`DrainTimeout` is raised, and the CLI
  logs it and ends the process with ``os._exit(1)``.
* **A watchdog that means something.** systemd (``Type=notify``) gets ``READY=1`` once the
  model is warm and the socket listens (logged at INFO as ``listening on PATH
  (provider)``). ``WATCHDOG=1`` is sent every ``WatchdogSec / 4`` only while an inference
  completed within the watchdog window (default ``WatchdogSec / 2``) and the I/O loop is
  turning: a frame counts, and after ``WatchdogSec / 4`` without one the service runs a
  heartbeat inference (a blank input through ``seg.session.run``) on its worker pool. A
  hung TensorRT or CUDA call stops the pings, so systemd restarts the service.

This module is long on purpose: the selector thread and the worker pool are one state
machine over the connections, kept in one place so that its invariants (every byte held is
in the budget, every connection is answered or closed, nothing outlives a stop) are read
together. What has no connection state lives beside it: :mod:`.claim` (one owner per
socket), :mod:`.limits` (the limits and the byte budget), :mod:`.systemd` (sd_notify and the
watchdog interval), :mod:`.protocol` (the wire format) and :mod:`.client`.
"""

from __future__ import annotations

import collections
import io
import logging
import math
import mmap
import queue
import selectors
import socket
import threading
import time
from pathlib import Path

import numpy as np

from .. import contract
from ..errors import InputError, OmniUnetError, ServiceError, one_line
from ..segmenter import Segmenter
from .claim import SocketClaim
from .limits import Budget, Limits
from .protocol import (
    REQUEST_FIELDS,
    decode_npz,
    encode_meta,
    error_reply,
    length_prefix,
    read_length,
)

from .systemd import sd_notify, watchdog_seconds

log = logging.getLogger(__name__)

_MiB = 2**20
#: Seconds a connection must have been idle before a newcomer may take its place.
_EVICT_AFTER = 0.5
#: Seconds without a byte after which a request still arriving does not hold up a stop.
_DRAIN_STALL = 1.0


class DrainTimeout(ServiceError):
    """Requests were still running inside the Segmenter when the drain timeout ran out."""


def answer(seg: Segmenter, req: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The reply to one request. Never raises: a frame the Segmenter refuses
    (``OmniUnetError``, ``ValueError``, ``TypeError``) gets its reason (``kind: "input"``);
    anything else is logged and answered with ``kind: "internal"``."""
    try:
        if "rgb" not in req:
            raise InputError("request has no 'rgb' array")
        deadline = float(req["deadline_ms"]) if "deadline_ms" in req else None
        run = seg.segment_registered if bool(req.get("registered", False)) else seg.segment
        r = run(req["rgb"], req.get("depth"), req.get("thermal"), deadline_ms=deadline)
        meta = {"modalities": list(r.modalities), "flags": r.flags, "timings": r.timings, "late": r.late}
        return {"labels": r.labels, "confidence": r.confidence, "meta": encode_meta(meta)}
    except OmniUnetError as exc:
        return error_reply(str(exc))
    except (TypeError, ValueError) as exc:
        return error_reply(f"malformed request: {exc}")
    except Exception as exc:  # a handler must never take the service down
        log.exception("unexpected error answering a request")
        return error_reply(f"internal error: {type(exc).__name__}: {exc}", kind="internal")


def _encode(reply: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **reply)
    return buf.getvalue()


# -- bookkeeping -------------------------------------------------------------------------


class _Busy(Exception):
    """No budget for a request's decoded arrays within busy_wait."""


_IDLE, _HEADER, _PARKED, _BODY, _WORKING, _WRITING, _CLOSED = range(7)


class _Conn:
    __slots__ = (
        "buf",
        "close_after",
        "deadline",
        "got",
        "header",
        "last_active",
        "n",
        "out",
        "parked_until",
        "registered",
        "reserved",
        "sock",
        "state",
    )

    def __init__(self, sock: socket.socket, now: float, idle_timeout: float) -> None:
        self.sock = sock
        self.state = _IDLE
        self.header = bytearray()
        self.n = 0
        self.buf = None
        self.got = 0
        self.deadline = now + idle_timeout
        self.reserved = 0
        self.out: collections.deque = collections.deque()
        self.close_after = False
        self.parked_until = 0.0
        self.last_active = now
        self.registered = 0


class _Job:
    __slots__ = ("buf", "conn", "done", "error", "fn", "kind", "n", "result")

    def __init__(self, kind: str, conn=None, buf=None, n: int = 0, fn=None) -> None:
        self.kind, self.conn, self.buf, self.n, self.fn = kind, conn, buf, n, fn
        self.done = threading.Event()
        self.result = None
        self.error: BaseException | None = None


# -- the service -------------------------------------------------------------------------


class Server:
    """The bounded service around one Segmenter: a worker pool, then (after :meth:`listen`)
    an I/O thread. :func:`serve` drives it; use that."""

    def __init__(self, segmenter: Segmenter, claim: SocketClaim, limits: Limits | None = None) -> None:
        self.segmenter = segmenter
        self.claim = claim
        self.limits = limits or Limits()
        self.path = claim.path
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.budget = Budget(self.limits.budget, self._wake)
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._done: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self.last_completed = time.monotonic()
        self._heartbeat_pending = False
        self._heartbeat_input = None
        self._draining = threading.Event()
        self._drain_deadline = math.inf
        self._listener: socket.socket | None = None
        self._io: threading.Thread | None = None
        self.io_alive_at = math.inf  # when the I/O loop last went round (inf: not started)
        self._workers = [threading.Thread(target=self._work, name=f"omniunet-worker-{i}", daemon=True)
                         for i in range(self.limits.workers)]
        for t in self._workers:
            t.start()

    # -- worker pool -----------------------------------------------------------------

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:  # full (a wake-up is pending anyway) or closed at shutdown
            pass

    def call(self, fn, stop: threading.Event | None = None, timeout: float = math.inf):
        """Run ``fn()`` on the worker pool and return its result (raise its exception).
        Waits until it finishes, or returns None once ``stop`` is set and ``timeout`` more
        seconds have passed (it may still be running then)."""
        job = _Job("call", fn=fn)
        self._jobs.put(job)
        give_up = math.inf
        while not job.done.wait(0.1):
            if stop is not None and stop.is_set() and give_up == math.inf:
                give_up = time.monotonic() + timeout
            if time.monotonic() > give_up:
                return None
        if job.error is not None:
            raise job.error
        return job.result

    def heartbeat(self) -> None:
        """Queue one heartbeat inference unless one is pending."""
        with self._lock:
            if self._heartbeat_pending or self._draining.is_set():
                return
            self._heartbeat_pending = True
        self._jobs.put(_Job("heartbeat"))

    def _run_heartbeat(self) -> None:
        seg = self.segmenter
        session = getattr(seg, "session", None)
        if session is None or not hasattr(session, "run"):
            seg.warmup()
            return
        if self._heartbeat_input is None:
            h, w = seg.size
            self._heartbeat_input = (np.zeros((1, len(contract.CHANNELS), h, w), dtype=np.float32),
                                     np.ones(len(contract.MODALITIES), dtype=np.float32))
        session.run(*self._heartbeat_input)

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if job.kind == "call":
                    try:
                        job.result = job.fn()
                        self.last_completed = time.monotonic()
                    except BaseException as exc:  # noqa: BLE001 - handed to the caller
                        job.error = exc
                    finally:
                        job.done.set()
                elif job.kind == "heartbeat":
                    try:
                        self._run_heartbeat()
                        self.last_completed = time.monotonic()
                    except Exception as exc:  # noqa: BLE001
                        log.error("heartbeat inference failed: %s", one_line(f"{type(exc).__name__}: {exc}"))
                    finally:
                        with self._lock:
                            self._heartbeat_pending = False
                else:
                    self._serve_request(job)
            except Exception:  # a worker never dies
                log.exception("unexpected error in a worker")

    def _serve_request(self, job: _Job) -> None:
        conn = job.conn
        held = [job.n]  # bytes reserved for this request: its wire bytes (the I/O thread's), then its arrays
        close_after = False
        try:
            if conn.state == _CLOSED:
                return

            def reserve(n: int) -> None:
                if not self.budget.acquire(n, self.limits.busy_wait):
                    raise _Busy(n)
                held[0] += n

            try:
                req = decode_npz(job.buf, max_decoded=self.limits.max_decoded, max_members=self.limits.max_members,
                                 names=REQUEST_FIELDS, before_read=reserve)
            except InputError as exc:
                reply, close_after = error_reply(str(exc)), True  # a bad message: answer, then hang up
            except _Busy:
                reply, close_after = error_reply(
                    f"service busy: no room for the request's arrays within {self.limits.busy_wait:g} s;"
                    " try again", kind="busy"), True
            else:
                job.buf = None  # the wire bytes go; only the arrays are held now
                self.budget.release(job.n)
                held[0] -= job.n
                reply = answer(self.segmenter, req)
                del req
                if "labels" in reply:
                    self.last_completed = time.monotonic()
            payload = _encode(reply)
        except Exception as exc:
            log.exception("unexpected error serving a request")
            payload, close_after = _encode(error_reply(f"internal error: {type(exc).__name__}: {exc}",
                                                       kind="internal")), True
        finally:
            job.buf = None
            self.budget.release(held[0])
        self.budget.force(len(payload))
        self._done.append((conn, payload, close_after))
        self._wake()

    # -- I/O -------------------------------------------------------------------------

    def listen(self) -> None:
        """Bind the socket and start the I/O thread."""
        self._listener = self.claim.bind(self.limits.backlog)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._conns: dict[int, _Conn] = {}
        self._parked: collections.deque[_Conn] = collections.deque()
        self._accept_paused_until = 0.0
        self._io = threading.Thread(target=self._io_loop, name="omniunet-io", daemon=True)
        self._io.start()

    def _io_loop(self) -> None:
        try:
            while True:
                try:
                    if self._io_step():
                        return
                except Exception:  # log, and keep serving
                    log.exception("unexpected error in the I/O loop")
                    time.sleep(0.01)
        finally:
            self._sel.close()

    def _io_step(self) -> bool:
        """One round of the I/O loop; True when the loop is done (drained)."""
        now = self.io_alive_at = time.monotonic()
        timeout = 0.5
        for c in self._conns.values():
            if c.state == _PARKED:
                timeout = min(timeout, c.parked_until - now)
            elif c.state != _WORKING:
                timeout = min(timeout, c.deadline - now)
        if self._accept_paused_until:
            timeout = min(timeout, self._accept_paused_until - now)
            if now >= self._accept_paused_until and self._listener is not None:
                self._accept_paused_until = 0.0
                self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        if self._draining.is_set():
            timeout = min(timeout, self._drain_deadline - now)
        for key, mask in self._sel.select(max(0.0, timeout)):
            if key.data == "listen":
                self._accept()
            elif key.data == "wake":
                try:
                    while self._wake_r.recv(4096):
                        pass
                except OSError:
                    pass
            else:
                conn = key.data
                try:
                    if mask & selectors.EVENT_READ and conn.state in (_IDLE, _HEADER, _BODY):
                        self._on_readable(conn)
                    if mask & selectors.EVENT_WRITE and conn.state == _WRITING:
                        self._flush(conn)
                except Exception:
                    log.exception("unexpected error on a connection; closing it")
                    self._close(conn)
        while self._done:
            conn, payload, close_after = self._done.popleft()
            if conn.state == _CLOSED:
                self.budget.release(len(payload))
                continue
            conn.reserved += len(payload)
            self._reply_bytes(conn, payload, close_after)
        self._admit_parked()
        self._sweep(time.monotonic())
        if self._draining.is_set():
            return self._drain_step()
        return False

    def _set_events(self, conn: _Conn, events: int) -> None:
        if conn.registered == events:
            return
        if conn.registered and events:
            self._sel.modify(conn.sock, events, conn)
        elif events:
            self._sel.register(conn.sock, events, conn)
        else:
            self._sel.unregister(conn.sock)
        conn.registered = events

    def _accept(self, draining: bool = False) -> None:
        if self._listener is None:
            return
        for _ in range(self.limits.backlog + 64 if draining else 64):
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # EMFILE, ENFILE, ENOBUFS: leave the rest in the backlog for now
                log.warning("accept failed: %s", exc)
                if not self._accept_paused_until:
                    self._sel.unregister(self._listener)
                    self._accept_paused_until = time.monotonic() + 0.1
                return
            sock.setblocking(False)
            now = time.monotonic()
            if len(self._conns) >= self.limits.max_connections and not self._evict_idle(now):
                self._refuse_now(sock, "service busy: every connection is mid-request; try again", "busy")
                continue
            conn = _Conn(sock, now, self.limits.idle_timeout)
            self._conns[id(conn)] = conn
            self._set_events(conn, selectors.EVENT_READ)

    def _evict_idle(self, now: float) -> bool:
        """Make room: the longest-idle connection (no request begun, idle at least
        ``_EVICT_AFTER`` s) gets a ``busy`` reply and is closed. False if there is none."""
        idle = [c for c in self._conns.values() if c.state == _IDLE and now - c.last_active >= _EVICT_AFTER]
        if not idle:
            return False
        victim = min(idle, key=lambda c: c.last_active)
        self._send_quietly(victim.sock, "service busy: idle connection closed to make room; try again", "busy")
        self._close(victim)
        return True

    @staticmethod
    def _send_quietly(sock: socket.socket, reason: str, kind: str) -> None:
        """A small error reply, sent without waiting (what does not fit is lost)."""
        data = _encode(error_reply(reason, kind))
        try:
            sock.send(length_prefix(len(data)) + data)
        except OSError:
            pass

    def _refuse_now(self, sock: socket.socket, reason: str, kind: str) -> None:
        self._send_quietly(sock, reason, kind)
        sock.close()

    def _on_readable(self, conn: _Conn) -> None:
        now = time.monotonic()
        if conn.state in (_IDLE, _HEADER):
            try:
                chunk = conn.sock.recv(8 - len(conn.header))
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._close(conn)
                return
            if not chunk:
                self._close(conn)
                return
            if conn.state == _IDLE:
                conn.state = _HEADER
                conn.deadline = now + self.limits.read_timeout
            conn.last_active = now
            conn.header += chunk
            if len(conn.header) == 8:
                self._on_header(conn, now)
            return
        # _BODY
        view = memoryview(conn.buf)
        try:
            k = conn.sock.recv_into(view[conn.got:], min(conn.n - conn.got, _MiB))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(conn)
            return
        finally:
            view.release()
        if k == 0:
            self._close(conn)
            return
        conn.last_active = now
        conn.got += k
        if conn.got == conn.n:
            self._set_events(conn, 0)
            conn.state = _WORKING
            job = _Job("request", conn=conn, buf=conn.buf, n=conn.n)
            conn.buf = None
            conn.reserved -= conn.n  # the worker owns the wire bytes' reservation now
            self._jobs.put(job)

    def _on_header(self, conn: _Conn, now: float) -> None:
        n = read_length(bytes(conn.header))
        conn.header = bytearray()
        if n > self.limits.max_request:
            self._reply_now(conn, f"message of {n} bytes is over the {self.limits.max_request}-byte limit")
            return
        if n == 0:
            self._reply_now(conn, "request is not an .npz of plain arrays: empty message")
            return
        conn.n = n
        if not self._parked and self.budget.try_acquire(n):
            self._start_body(conn)
        else:
            conn.state = _PARKED
            conn.parked_until = min(conn.deadline, now + self.limits.busy_wait)
            self._set_events(conn, 0)
            self._parked.append(conn)

    def _start_body(self, conn: _Conn) -> None:
        conn.reserved += conn.n
        conn.buf = mmap.mmap(-1, conn.n)  # pages are taken only as bytes arrive; unmapped when dropped
        conn.got = 0
        conn.state = _BODY
        self._set_events(conn, selectors.EVENT_READ)

    def _admit_parked(self) -> None:
        while self._parked:
            conn = self._parked[0]
            if conn.state != _PARKED:
                self._parked.popleft()
                continue
            if not self.budget.try_acquire(conn.n):
                return
            self._parked.popleft()
            self._start_body(conn)

    def _reply_now(self, conn: _Conn, reason: str, kind: str = "input") -> None:
        """An error reply, then hang up (the stream is out of step)."""
        data = _encode(error_reply(reason, kind))
        self.budget.force(len(data))
        conn.reserved += len(data)
        self._reply_bytes(conn, data, close_after=True)

    def _reply_bytes(self, conn: _Conn, payload: bytes, close_after: bool) -> None:
        conn.buf = None
        conn.state = _WRITING
        conn.close_after = close_after or conn.close_after
        conn.out = collections.deque([memoryview(length_prefix(len(payload))), memoryview(payload)])
        conn.deadline = time.monotonic() + self.limits.read_timeout
        self._set_events(conn, selectors.EVENT_WRITE)
        self._flush(conn)

    def _flush(self, conn: _Conn) -> None:
        while conn.out:
            head = conn.out[0]
            try:
                k = conn.sock.send(head)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # the client went away
                self._close(conn)
                return
            if k < len(head):
                conn.out[0] = head[k:]
                return
            conn.out.popleft()
        self._after_reply(conn)

    def _after_reply(self, conn: _Conn) -> None:
        self.budget.release(conn.reserved)
        conn.reserved = 0
        if conn.close_after:
            self._close(conn)
            return
        if self._draining.is_set() and not self._has_pending_bytes(conn):
            self._close(conn)  # stopping: no next request has begun on this connection
            return
        now = time.monotonic()
        conn.state = _IDLE
        conn.last_active = now
        conn.deadline = now + self.limits.idle_timeout
        self._set_events(conn, selectors.EVENT_READ)

    @staticmethod
    def _has_pending_bytes(conn: _Conn) -> bool:
        try:
            return bool(conn.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
        except OSError:
            return False

    def _sweep(self, now: float) -> None:
        for conn in list(self._conns.values()):
            if conn.state == _PARKED and now >= conn.parked_until:
                self._parked.remove(conn)
                conn.state = _HEADER  # out of the queue; answered below
                self._reply_now(conn, f"service busy: {self.budget.used} of {self.budget.total} bytes in flight;"
                                " try again", kind="busy")
            elif conn.state == _IDLE and now >= conn.deadline:
                self._close(conn)
            elif conn.state in (_HEADER, _BODY) and now >= conn.deadline:
                log.info("closing a connection: request not received within %g s", self.limits.read_timeout)
                self._reply_now(conn, f"timeout: request not received within {self.limits.read_timeout:g} s",
                                kind="timeout")
            elif conn.state == _WRITING and now >= conn.deadline:
                log.info("closing a connection: reply not taken within %g s", self.limits.read_timeout)
                self._close(conn)

    def _close(self, conn: _Conn) -> None:
        if conn.state == _CLOSED:
            return
        if conn.registered:
            try:
                self._sel.unregister(conn.sock)
            except (KeyError, ValueError):
                pass
            conn.registered = 0
        conn.state = _CLOSED
        conn.buf = None
        conn.out.clear()
        self.budget.release(conn.reserved)
        conn.reserved = 0
        self._conns.pop(id(conn), None)
        try:
            conn.sock.close()
        except OSError:
            pass

    # -- stopping ----------------------------------------------------------------------

    def drain(self, timeout: float) -> None:
        """Stop accepting; requests begun finish within ``timeout`` seconds."""
        self._drain_deadline = time.monotonic() + timeout
        self._draining.set()
        self._wake()

    def _drain_step(self) -> bool:
        if self._listener is not None:
            self._accept(draining=True)  # connections already in the backlog count as begun
            try:
                self._sel.unregister(self._listener)
            except (KeyError, ValueError):
                pass
            self._listener.close()
            self._listener = None
            self.claim.remove_socket()
            for conn in list(self._conns.values()):
                if conn.state == _IDLE and not self._has_pending_bytes(conn):
                    self._send_quietly(conn.sock, "service stopping", "stopping")
                    self._close(conn)
        now = time.monotonic()
        for conn in list(self._conns.values()):
            if conn.state in (_HEADER, _BODY) and now - conn.last_active >= _DRAIN_STALL:
                self._send_quietly(conn.sock, "service stopping: the request stalled", "stopping")
                self._close(conn)  # stopping: a request that makes no progress does not hold the stop
        if now >= self._drain_deadline:
            for conn in list(self._conns.values()):
                if conn.state in (_HEADER, _BODY, _PARKED, _WORKING):
                    self._send_quietly(conn.sock, "service stopping: the request did not finish within the"
                                       " drain timeout", "stopping")
                self._close(conn)
            return True
        return not self._conns

    def shutdown(self, drain_timeout: float) -> None:
        """Drain, then join the I/O thread and every worker.

        Raises:
            DrainTimeout: a worker was still running after ``drain_timeout``.
        """
        deadline = time.monotonic() + drain_timeout
        if self._io is not None:
            self.drain(drain_timeout)
            self._io.join(max(0.0, deadline - time.monotonic()) + 1.0)
            if self._io.is_alive():
                log.error("the I/O thread did not stop")
        self.claim.remove_socket()
        for _ in self._workers:
            self._jobs.put(None)
        for t in self._workers:  # an idle worker takes its sentinel at once: a short grace for it
            t.join(max(0.2, deadline - time.monotonic()))
        alive = sum(t.is_alive() for t in self._workers)
        if alive:
            raise DrainTimeout(f"{alive} worker(s) still inside the Segmenter {drain_timeout:g} s after the stop"
                               " request (a hung inference?)")
        self._wake_r.close()
        self._wake_w.close()

    def stats(self) -> dict[str, int]:
        """Connections open, requests waiting for budget, bytes in flight and their peak."""
        conns = getattr(self, "_conns", {})
        return {"connections": len(conns), "parked": sum(c.state == _PARKED for c in conns.values()),
                "in_flight_bytes": self.budget.used, "peak_in_flight_bytes": self.budget.peak}


def serve(seg: Segmenter, socket_path: str | Path, stop: threading.Event | None = None, *,
          limits: Limits | None = None, drain_timeout: float = 10.0, claim: SocketClaim | None = None,
          watchdog_window: float | None = None) -> None:
    """Claim the socket, warm up, tell systemd we are ready, serve until ``stop`` is set
    (or forever), drain, clean up.

    Args:
        seg: the Segmenter to serve.
        socket_path: the Unix socket.
        stop: set it to stop (the CLI sets it on SIGTERM/SIGINT).
        limits: threads, connections, sizes, budget and timeouts (default :class:`Limits`).
        drain_timeout: seconds requests begun before the stop get to finish.
        claim: an already held :class:`SocketClaim` of ``socket_path`` (the CLI takes it
            before loading the model); it is released on return.
        watchdog_window: seconds within which an inference must have completed for a
            ``WATCHDOG=1`` (default half of systemd's WatchdogSec).

    Raises:
        ServiceError: the socket is taken or cannot be bound.
        DrainTimeout: a request was still inside the Segmenter after ``drain_timeout``
            (the socket and lock are removed first; exit the process with ``os._exit``).
        OmniUnetError: the warm-up inference failed.
    """
    stop = stop or threading.Event()
    claim = claim or SocketClaim(socket_path)
    try:
        server = Server(seg, claim, limits)
        try:
            _serve(server, seg, stop, drain_timeout, watchdog_window)
        finally:
            server.shutdown(drain_timeout)
    finally:
        claim.release()


def _serve(server: Server, seg: Segmenter, stop: threading.Event, drain_timeout: float,
           watchdog_window: float | None) -> None:
    server.call(seg.warmup, stop, drain_timeout)  # logs its first run
    if stop.is_set():
        return
    server.listen()
    lim = server.limits
    log.info("listening on %s (%s)", server.path, seg.providers[0])
    log.info("limits: %d workers, %d connections, %.0f MiB a request, %.0f MiB in flight,"
             " read timeout %g s, idle timeout %g s", lim.workers, lim.max_connections, lim.max_request / _MiB,
             lim.budget / _MiB, lim.read_timeout, lim.idle_timeout)
    sd_notify(f"READY=1\nSTATUS=serving on {server.path} ({seg.providers[0]})")
    period = watchdog_seconds()
    if period is None:
        while not stop.wait(0.5):
            pass
    else:
        ping_every = period / 4
        heartbeat_after = period / 4
        window = watchdog_window if watchdog_window is not None else period / 2
        tick = min(0.5, max(0.005, min(ping_every, heartbeat_after) / 4))
        last_ping = -math.inf
        withheld = False
        log.info("watchdog: WATCHDOG=1 every %g s while an inference completed within %g s;"
                 " heartbeat inference after %g s idle", ping_every, window, heartbeat_after)
        while not stop.wait(tick):
            now = time.monotonic()
            idle = now - server.last_completed
            if idle >= heartbeat_after:
                server.heartbeat()
            # fresh only if an inference completed and the I/O loop went round (it does every 0.5 s)
            age = max(idle, now - server.io_alive_at - 0.5)
            if age <= window:
                if withheld:
                    log.warning("watchdog: inference completes again; WATCHDOG=1 resumes")
                    withheld = False
                if now - last_ping >= ping_every:
                    sd_notify("WATCHDOG=1")
                    last_ping = now
            elif not withheld:
                log.error("watchdog: no inference completed (or the I/O loop stalled) for %.1f s; withholding"
                          " WATCHDOG=1", age)
                withheld = True
    sd_notify("STOPPING=1")
    log.info("stopping: draining requests in flight (up to %g s)", drain_timeout)
