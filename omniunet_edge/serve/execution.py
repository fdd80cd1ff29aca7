"""The service's request execution: :func:`answer` (one request, one reply, never a raise)
and the :class:`WorkerPool` that runs the jobs: a :class:`RequestJob` (decode, segment,
encode), a :class:`CallJob` (the warm-up) and a :class:`HeartbeatJob` (the watchdog's blank
inference), one class per job, each with its ``run``.

The byte budget is the interface with the connections (:mod:`.connections`). Reserved bytes
change hands at two points only: a :class:`RequestJob` comes in holding its request's wire
bytes (``n``, reserved by the I/O thread; the worker releases them once the arrays are
decoded and reserves the arrays' bytes before reading them), and a :class:`Reply` goes out
holding its payload's bytes (reserved here with ``Budget.force``; the connection releases
them once the reply is sent or dropped).
"""

from __future__ import annotations

import io
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import contract
from ..errors import InputError, OmniUnetError, one_line
from ..segmenter import Segmenter
from .limits import Budget, Limits
from .protocol import REQUEST_FIELDS, decode_npz, encode_meta, error_reply

log = logging.getLogger(__name__)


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


def encode_reply(reply: dict[str, np.ndarray]) -> bytes:
    """A reply's ``.npz`` bytes (no length prefix)."""
    buf = io.BytesIO()
    np.savez(buf, **reply)
    return buf.getvalue()


@dataclass(frozen=True)
class Reply:
    """What a worker hands the connections: the payload for ``conn``, its ``len(payload)``
    bytes already reserved, and whether to hang up after it."""

    conn: Any
    payload: bytes
    close_after: bool


class _Busy(Exception):
    """No budget for a request's decoded arrays within busy_wait."""


class RequestJob:
    """One request received whole: ``buf`` holds its ``n`` wire bytes, reserved in the
    budget; from here on the worker owns that reservation. ``conn`` is opaque here (only
    ``conn.closed`` is read) and travels back in the :class:`Reply`."""

    __slots__ = ("buf", "conn", "n")

    def __init__(self, conn: Any, buf: Any, n: int) -> None:
        self.conn, self.buf, self.n = conn, buf, n

    def run(self, pool: WorkerPool) -> None:
        budget, limits = pool.budget, pool.limits
        held = [self.n]  # bytes reserved for this request: its wire bytes, then its arrays
        close_after = False
        try:
            if self.conn.closed:
                return

            def reserve(n: int) -> None:
                if not budget.acquire(n, limits.busy_wait):
                    raise _Busy(n)
                held[0] += n

            try:
                req = decode_npz(self.buf, max_decoded=limits.max_decoded, max_members=limits.max_members,
                                 names=REQUEST_FIELDS, before_read=reserve)
            except InputError as exc:
                reply, close_after = error_reply(str(exc)), True  # a bad message: answer, then hang up
            except _Busy:
                reply, close_after = error_reply(
                    f"service busy: no room for the request's arrays within {limits.busy_wait:g} s;"
                    " try again", kind="busy"), True
            else:
                self.buf = None  # the wire bytes go; only the arrays are held now
                budget.release(self.n)
                held[0] -= self.n
                reply = answer(pool.segmenter, req)
                del req
                if "labels" in reply:
                    pool.completed()
            payload = encode_reply(reply)
        except Exception as exc:
            log.exception("unexpected error serving a request")
            payload, close_after = encode_reply(error_reply(f"internal error: {type(exc).__name__}: {exc}",
                                                            kind="internal")), True
        finally:
            self.buf = None
            budget.release(held[0])
        budget.force(len(payload))
        pool.deliver(Reply(self.conn, payload, close_after))


class CallJob:
    """``fn()`` on a worker (the warm-up): its result or exception for the caller."""

    __slots__ = ("done", "error", "fn", "result")

    def __init__(self, fn: Callable[[], Any]) -> None:
        self.fn = fn
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None

    def run(self, pool: WorkerPool) -> None:
        try:
            self.result = self.fn()
            pool.completed()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            self.error = exc
        finally:
            self.done.set()


class HeartbeatJob:
    """The watchdog's inference: a blank input through ``seg.session.run`` (the Segmenter's
    ``warmup`` where it has no session); a failure is logged, never raised."""

    __slots__ = ()

    def run(self, pool: WorkerPool) -> None:
        try:
            pool.run_heartbeat()
            pool.completed()
        except Exception as exc:  # noqa: BLE001
            log.error("heartbeat inference failed: %s", one_line(f"{type(exc).__name__}: {exc}"))
        finally:
            pool.heartbeat_done()


Job = RequestJob | CallJob | HeartbeatJob


class WorkerPool:
    """``limits.workers`` threads that run jobs in order; the replies go to ``deliver``."""

    def __init__(self, segmenter: Segmenter, limits: Limits, budget: Budget, deliver: Callable[[Reply], None]) -> None:
        self.segmenter = segmenter
        self.limits = limits
        self.budget = budget
        self.deliver = deliver
        self.last_completed = time.monotonic()  # when an inference last completed
        self._jobs: queue.Queue[Job | None] = queue.Queue()
        self._lock = threading.Lock()
        self._heartbeat_pending = False
        self._heartbeats_stopped = False
        self._heartbeat_input: tuple[np.ndarray, np.ndarray] | None = None
        self._threads = [threading.Thread(target=self._work, name=f"omniunet-worker-{i}", daemon=True)
                         for i in range(limits.workers)]
        for t in self._threads:
            t.start()

    def submit(self, job: RequestJob) -> None:
        """Queue a request received whole (its wire bytes' reservation comes with it)."""
        self._jobs.put(job)

    def completed(self) -> None:
        self.last_completed = time.monotonic()

    def call(self, fn: Callable[[], Any], stop: threading.Event | None = None, timeout: float = math.inf) -> Any:
        """Run ``fn()`` on the pool and return its result (raise its exception). Waits until
        it finishes, or returns None once ``stop`` is set and ``timeout`` more seconds have
        passed (it may still be running then)."""
        job = CallJob(fn)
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
        """Queue one heartbeat inference unless one is pending (or the service stops)."""
        with self._lock:
            if self._heartbeat_pending or self._heartbeats_stopped:
                return
            self._heartbeat_pending = True
        self._jobs.put(HeartbeatJob())

    def stop_heartbeats(self) -> None:
        with self._lock:
            self._heartbeats_stopped = True

    def heartbeat_done(self) -> None:
        with self._lock:
            self._heartbeat_pending = False

    def run_heartbeat(self) -> None:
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

    def join(self, deadline: float) -> int:
        """Stop every worker once its job is done, waiting until ``deadline`` (monotonic; an
        idle worker gets a short grace past it); how many are still running."""
        for _ in self._threads:
            self._jobs.put(None)
        for t in self._threads:  # an idle worker takes its sentinel at once: a short grace for it
            t.join(max(0.2, deadline - time.monotonic()))
        return sum(t.is_alive() for t in self._threads)

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                job.run(self)
            except Exception:  # a worker never dies
                log.exception("unexpected error in a worker")
