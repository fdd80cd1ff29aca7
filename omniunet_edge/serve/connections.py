"""One client of the service: :class:`Connection`, its socket, where its current request
stands (:data:`IDLE` ... :data:`CLOSED`), its deadlines, its reads and writes, the budget
bytes it holds (``reserved``) and its fate when the service stops. The I/O thread over all
of them is :mod:`.io_loop`'s.
"""

from __future__ import annotations

import collections
import math
import socket

from .protocol import length_prefix

_MiB = 2**20
#: Seconds without a byte after which a request still arriving does not hold up a stop.
DRAIN_STALL = 1.0

#: A connection's states: waiting for a request, reading its length, waiting for budget,
#: reading its body, with a worker, writing the reply, closed.
IDLE, HEADER, PARKED, BODY, WORKING, WRITING, CLOSED = range(7)


class Connection:
    """One client's socket and where its current request stands."""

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
        self.state = IDLE
        self.header = bytearray()
        self.n = 0
        self.buf = None
        self.got = 0
        self.deadline = now + idle_timeout
        self.reserved = 0  # bytes of the budget this connection holds
        self.out: collections.deque = collections.deque()
        self.close_after = False
        self.parked_until = 0.0
        self.last_active = now
        self.registered = 0

    @property
    def closed(self) -> bool:
        return self.state == CLOSED

    def has_pending_bytes(self) -> bool:
        """Whether the client has begun another request (bytes waiting unread)."""
        try:
            return bool(self.sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT))
        except OSError:
            return False

    def wait_until(self) -> float:
        """When this connection next needs the I/O loop without an event of its socket."""
        return self.parked_until if self.state == PARKED else math.inf if self.state == WORKING else self.deadline

    def receive(self, now: float, read_timeout: float) -> str:
        """Read what has arrived: ``"gone"`` (the client hung up or failed: close it),
        ``"header"`` (the 8-byte length is in), ``"body"`` (the request is in whole) or
        ``"more"``. The first byte of a request starts its ``read_timeout``."""
        chunk = b""
        try:
            if self.state == BODY:
                with memoryview(self.buf) as view:
                    k = self.sock.recv_into(view[self.got:], min(self.n - self.got, _MiB))
            else:
                chunk = self.sock.recv(8 - len(self.header))
                k = len(chunk)
        except (BlockingIOError, InterruptedError):
            return "more"
        except OSError:
            return "gone"
        if k == 0:
            return "gone"
        self.last_active = now
        if self.state == BODY:
            self.got += k
            return "body" if self.got == self.n else "more"
        if self.state == IDLE:
            self.state = HEADER
            self.deadline = now + read_timeout
        self.header += chunk
        return "header" if len(self.header) == 8 else "more"

    def start_reply(self, payload: bytes, close_after: bool, now: float, read_timeout: float) -> None:
        """Queue ``payload`` (with its length) to send; the client has ``read_timeout`` to take it."""
        self.buf = None
        self.state = WRITING
        self.close_after = close_after or self.close_after
        self.out = collections.deque([memoryview(length_prefix(len(payload))), memoryview(payload)])
        self.deadline = now + read_timeout

    def send(self) -> str:
        """Send what the socket takes: ``"sent"`` (the whole reply), ``"more"`` or ``"gone"``."""
        while self.out:
            head = self.out[0]
            try:
                k = self.sock.send(head)
            except (BlockingIOError, InterruptedError):
                return "more"
            except OSError:  # the client went away
                return "gone"
            if k < len(head):
                self.out[0] = head[k:]
                return "more"
            self.out.popleft()
        return "sent"

    def while_stopping(self, now: float, *, first: bool, timed_out: bool) -> tuple[bool, str | None]:
        """Its fate in one step of the drain: (close it now, what its client is told or
        None). ``first``: the stop has just come; ``timed_out``: the drain timeout is over."""
        if first and self.state == IDLE and not self.has_pending_bytes():
            return True, "service stopping"
        if self.state in (HEADER, BODY) and now - self.last_active >= DRAIN_STALL:
            return True, "service stopping: the request stalled"  # no progress: it does not hold the stop
        if timed_out:
            begun = self.state in (HEADER, BODY, PARKED, WORKING)
            return True, "service stopping: the request did not finish within the drain timeout" if begun else None
        return False, None
