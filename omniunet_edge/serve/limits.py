"""What one ``omniunet-serve`` may hold (:class:`Limits`) and the byte budget shared by the
requests in flight (:class:`Budget`)."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from .protocol import MAX_DECODED, MAX_MEMBERS, MAX_REQUEST

_MiB = 2**20


@dataclass(frozen=True)
class Limits:
    """What one ``omniunet-serve`` may hold. Every field is a constructor and CLI option.

    Attributes:
        workers: worker threads (decode, segment, encode); the only threads besides the
            caller's and the one I/O thread.
        max_connections: open connections at most.
        backlog: the socket's listen backlog.
        max_request: bytes a request may have on the wire.
        max_decoded: array bytes a request's members may declare together.
        max_members: members a request's ``.npz`` may hold.
        budget: bytes held for requests in flight, across all connections.
        read_timeout: seconds a request may take to arrive once its first byte has (and a
            reply to be taken).
        idle_timeout: seconds a connection may stay open between requests.
        busy_wait: seconds a request waits for budget before a ``busy`` reply.
    """

    workers: int = 2
    max_connections: int = 64
    backlog: int = 128
    max_request: int = MAX_REQUEST
    max_decoded: int = MAX_DECODED
    max_members: int = MAX_MEMBERS
    budget: int = 256 * _MiB
    read_timeout: float = 10.0
    idle_timeout: float = 30.0
    busy_wait: float = 2.0

    def __post_init__(self) -> None:
        for name in ("workers", "max_connections", "backlog", "max_request", "max_decoded", "max_members", "budget"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be at least 1, not {getattr(self, name)}")
        for name in ("read_timeout", "idle_timeout", "busy_wait"):
            value = float(getattr(self, name))
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive number of seconds, not {getattr(self, name)}")
        if self.budget < self.max_request + self.max_decoded:
            raise ValueError(f"budget ({self.budget} bytes) must hold one whole request:"
                             f" max_request + max_decoded = {self.max_request + self.max_decoded} bytes")


class Budget:
    """Bytes held for requests in flight: reserved before they are held, released after."""

    def __init__(self, total: int, on_release) -> None:
        self.total = total
        self.used = 0
        self.peak = 0
        self._cond = threading.Condition()
        self._on_release = on_release

    def try_acquire(self, n: int) -> bool:
        with self._cond:
            if self.used + n > self.total:
                return False
            self._take(n)
            return True

    def acquire(self, n: int, timeout: float) -> bool:
        with self._cond:
            if not self._cond.wait_for(lambda: self.used + n <= self.total, timeout):
                return False
            self._take(n)
            return True

    def force(self, n: int) -> None:
        """Reserve past the budget (a reply: bounded by the model's size)."""
        with self._cond:
            self._take(n)

    def _take(self, n: int) -> None:
        self.used += n
        self.peak = max(self.peak, self.used)

    def release(self, n: int) -> None:
        if n <= 0:
            return
        with self._cond:
            self.used -= n
            self._cond.notify_all()
        self._on_release()
