"""The service's life: :func:`serve` reads as start (claim, worker pool, warm-up, listen,
``READY=1``) -> main loop (the :class:`Watchdog`'s ticks) -> stop (drain, join, clean up),
and :class:`DrainTimeout` for a stop that a hung inference holds up.

:class:`Watchdog` is pure: ``tick(now, last_completed, io_alive_at)`` says whether to queue
a heartbeat inference and whether to send ``WATCHDOG=1``, so it is tested without threads
or systemd.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from ..errors import ServiceError
from ..segmenter import Segmenter
from .claim import SocketClaim
from .execution import WorkerPool
from .io_loop import ConnectionLoop
from .limits import Limits
from .systemd import sd_notify, watchdog_seconds

log = logging.getLogger(__name__)

_MiB = 2**20


class DrainTimeout(ServiceError):
    """Requests were still running inside the Segmenter when the drain timeout ran out."""


@dataclass(frozen=True)
class Tick:
    """What one watchdog tick asks for: queue a heartbeat inference, send ``WATCHDOG=1``;
    ``withheld``: the pings are withheld (nothing fresh within the window); ``age``: seconds
    since the service was last seen working."""

    heartbeat: bool
    ping: bool
    withheld: bool
    age: float


class Watchdog:
    """systemd's watchdog, honestly: ``WATCHDOG=1`` every ``period / 4`` only while an
    inference completed within ``window`` (default ``period / 2``) and the I/O loop turns
    (it does every 0.5 s); a heartbeat inference is asked for after ``period / 4`` without
    one. A change between pinging and withholding is logged once."""

    def __init__(self, period: float, window: float | None = None) -> None:
        self.ping_every = period / 4
        self.heartbeat_after = period / 4
        self.window = window if window is not None else period / 2
        #: Seconds between ticks: a quarter of the shorter interval, 5 ms to 0.5 s.
        self.tick_s = min(0.5, max(0.005, min(self.ping_every, self.heartbeat_after) / 4))
        self._last_ping = -math.inf
        self._withheld = False

    def tick(self, now: float, last_completed: float, io_alive_at: float) -> Tick:
        idle = now - last_completed
        # fresh only if an inference completed and the I/O loop went round (it does every 0.5 s)
        age = max(idle, now - io_alive_at - 0.5)
        ping = False
        if age <= self.window:
            if self._withheld:
                log.warning("watchdog: inference completes again; WATCHDOG=1 resumes")
                self._withheld = False
            if now - self._last_ping >= self.ping_every:
                ping = True
                self._last_ping = now
        elif not self._withheld:
            log.error("watchdog: no inference completed (or the I/O loop stalled) for %.1f s; withholding"
                      " WATCHDOG=1", age)
            self._withheld = True
        return Tick(heartbeat=idle >= self.heartbeat_after, ping=ping, withheld=self._withheld, age=age)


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
        limits = limits or Limits()
        loop = ConnectionLoop(claim, limits)
        pool = WorkerPool(seg, limits, loop.budget, loop.deliver)
        try:
            _run(loop, pool, seg, stop, drain_timeout, watchdog_window)
        finally:
            _shutdown(loop, pool, drain_timeout)
    finally:
        claim.release()


def _run(loop: ConnectionLoop, pool: WorkerPool, seg: Segmenter, stop: threading.Event, drain_timeout: float,
         watchdog_window: float | None) -> None:
    pool.call(seg.warmup, stop, drain_timeout)  # logs its first run
    if stop.is_set():
        return
    loop.listen(pool.submit)
    lim = loop.limits
    path = loop.claim.path
    log.info("listening on %s (%s)", path, seg.providers[0])
    log.info("limits: %d workers, %d connections, %.0f MiB a request, %.0f MiB in flight,"
             " read timeout %g s, idle timeout %g s", lim.workers, lim.max_connections, lim.max_request / _MiB,
             lim.budget / _MiB, lim.read_timeout, lim.idle_timeout)
    sd_notify(f"READY=1\nSTATUS=serving on {path} ({seg.providers[0]})")
    period = watchdog_seconds()
    if period is None:
        while not stop.wait(0.5):
            pass
    else:
        dog = Watchdog(period, watchdog_window)
        log.info("watchdog: WATCHDOG=1 every %g s while an inference completed within %g s;"
                 " heartbeat inference after %g s idle", dog.ping_every, dog.window, dog.heartbeat_after)
        while not stop.wait(dog.tick_s):
            tick = dog.tick(time.monotonic(), pool.last_completed, loop.io_alive_at)
            if tick.heartbeat:
                pool.heartbeat()
            if tick.ping:
                sd_notify("WATCHDOG=1")
    sd_notify("STOPPING=1")
    log.info("stopping: draining requests in flight (up to %g s)", drain_timeout)


def _shutdown(loop: ConnectionLoop, pool: WorkerPool, drain_timeout: float) -> None:
    """Drain, then join the I/O thread and every worker.

    Raises:
        DrainTimeout: a worker was still running after ``drain_timeout``.
    """
    deadline = time.monotonic() + drain_timeout
    pool.stop_heartbeats()
    if loop.listening:
        loop.drain(drain_timeout)
        if not loop.join(max(0.0, deadline - time.monotonic()) + 1.0):
            log.error("the I/O thread did not stop")
    loop.claim.remove_socket()
    alive = pool.join(deadline)
    if alive:
        raise DrainTimeout(f"{alive} worker(s) still inside the Segmenter {drain_timeout:g} s after the stop"
                           " request (a hung inference?)")
    loop.close()
