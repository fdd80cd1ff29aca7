"""The service's I/O thread: :class:`ConnectionLoop`, one selector over the listening
socket and every :class:`~.connections.Connection` (accept, evict, read, admit to the
budget, write, sweep the timeouts, close; then the drain). No thread per connection.

Its interface with the workers (:mod:`.execution`) is the byte budget. A request received
whole leaves as a :class:`~.execution.RequestJob` holding its wire bytes' reservation (the
``submit`` given to :meth:`ConnectionLoop.listen`), and comes back as a
:class:`~.execution.Reply` holding its payload's (:meth:`ConnectionLoop.deliver`, the one
call a worker makes here). Every other byte a connection holds (a request arriving, an
error reply) is reserved and released here, in ``Connection.reserved``.
"""

from __future__ import annotations

import collections
import logging
import math
import mmap
import selectors
import socket
import threading
import time
from collections.abc import Callable

from .claim import SocketClaim
from .connections import BODY, CLOSED, HEADER, IDLE, PARKED, WORKING, WRITING, Connection
from .execution import Reply, RequestJob, encode_reply
from .limits import Budget, Limits
from .protocol import error_reply, length_prefix, read_length

log = logging.getLogger(__name__)

#: Seconds a connection must have been idle before a newcomer may take its place.
EVICT_AFTER = 0.5


class ConnectionLoop:
    """The I/O thread (after :meth:`listen`) over every connection of one socket."""

    def __init__(self, claim: SocketClaim, limits: Limits) -> None:
        self.claim = claim
        self.limits = limits
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.budget = Budget(limits.budget, self.wake)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._conns: dict[int, Connection] = {}
        self._parked: collections.deque[Connection] = collections.deque()
        self._replies: collections.deque[Reply] = collections.deque()
        self._accept_paused_until = 0.0
        self._draining = threading.Event()
        self._drain_deadline = math.inf
        self._listener: socket.socket | None = None
        self._submit: Callable[[RequestJob], None] | None = None
        self._io: threading.Thread | None = None
        self.io_alive_at = math.inf  # when the I/O loop last went round (inf: not started)

    def wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:  # full (a wake-up is pending anyway) or closed at shutdown
            pass

    def deliver(self, reply: Reply) -> None:
        """A worker's reply (its payload's bytes reserved): the I/O thread sends it."""
        self._replies.append(reply)
        self.wake()

    def listen(self, submit: Callable[[RequestJob], None]) -> None:
        """Bind the socket and start the I/O thread; each request received whole goes to
        ``submit`` (the worker pool's)."""
        self._submit = submit
        self._listener = self.claim.bind(self.limits.backlog)
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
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
        timeout = min([0.5, *(c.wait_until() - now for c in self._conns.values())])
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
                    if mask & selectors.EVENT_READ and conn.state in (IDLE, HEADER, BODY):
                        self._on_readable(conn)
                    if mask & selectors.EVENT_WRITE and conn.state == WRITING:
                        self._flush(conn)
                except Exception:
                    log.exception("unexpected error on a connection; closing it")
                    self._close(conn)
        while self._replies:
            reply = self._replies.popleft()
            conn = reply.conn
            if conn.state == CLOSED:
                self.budget.release(len(reply.payload))
                continue
            conn.reserved += len(reply.payload)  # the connection owns the reply's reservation now
            self._reply_bytes(conn, reply.payload, reply.close_after)
        self._admit_parked()
        self._sweep(time.monotonic())
        if self._draining.is_set():
            return self._drain_step()
        return False

    def _set_events(self, conn: Connection, events: int) -> None:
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
            conn = Connection(sock, now, self.limits.idle_timeout)
            self._conns[id(conn)] = conn
            self._set_events(conn, selectors.EVENT_READ)

    def _evict_idle(self, now: float) -> bool:
        """Make room: the longest-idle connection (no request begun, idle at least
        ``EVICT_AFTER`` s) gets a ``busy`` reply and is closed. False if there is none."""
        idle = [c for c in self._conns.values() if c.state == IDLE and now - c.last_active >= EVICT_AFTER]
        if not idle:
            return False
        victim = min(idle, key=lambda c: c.last_active)
        self._send_quietly(victim.sock, "service busy: idle connection closed to make room; try again", "busy")
        self._close(victim)
        return True

    @staticmethod
    def _send_quietly(sock: socket.socket, reason: str, kind: str) -> None:
        """A small error reply, sent without waiting (what does not fit is lost)."""
        data = encode_reply(error_reply(reason, kind))
        try:
            sock.send(length_prefix(len(data)) + data)
        except OSError:
            pass

    def _refuse_now(self, sock: socket.socket, reason: str, kind: str) -> None:
        self._send_quietly(sock, reason, kind)
        sock.close()

    def _on_readable(self, conn: Connection) -> None:
        now = time.monotonic()
        got = conn.receive(now, self.limits.read_timeout)
        if got == "gone":
            self._close(conn)
        elif got == "header":
            self._on_header(conn, now)
        elif got == "body":
            self._set_events(conn, 0)
            conn.state = WORKING
            job = RequestJob(conn, conn.buf, conn.n)
            conn.buf = None
            conn.reserved -= conn.n  # the worker owns the wire bytes' reservation now
            self._submit(job)

    def _on_header(self, conn: Connection, now: float) -> None:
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
            conn.state = PARKED
            conn.parked_until = min(conn.deadline, now + self.limits.busy_wait)
            self._set_events(conn, 0)
            self._parked.append(conn)

    def _start_body(self, conn: Connection) -> None:
        conn.reserved += conn.n
        conn.buf = mmap.mmap(-1, conn.n)  # pages are taken only as bytes arrive; unmapped when dropped
        conn.got = 0
        conn.state = BODY
        self._set_events(conn, selectors.EVENT_READ)

    def _admit_parked(self) -> None:
        while self._parked:
            conn = self._parked[0]
            if conn.state != PARKED:
                self._parked.popleft()
                continue
            if not self.budget.try_acquire(conn.n):
                return
            self._parked.popleft()
            self._start_body(conn)

    def _reply_now(self, conn: Connection, reason: str, kind: str = "input") -> None:
        """An error reply, then hang up (the stream is out of step)."""
        data = encode_reply(error_reply(reason, kind))
        self.budget.force(len(data))
        conn.reserved += len(data)
        self._reply_bytes(conn, data, close_after=True)

    def _reply_bytes(self, conn: Connection, payload: bytes, close_after: bool) -> None:
        conn.start_reply(payload, close_after, time.monotonic(), self.limits.read_timeout)
        self._set_events(conn, selectors.EVENT_WRITE)
        self._flush(conn)

    def _flush(self, conn: Connection) -> None:
        sent = conn.send()
        if sent == "gone":
            self._close(conn)
        elif sent == "sent":
            self._after_reply(conn)

    def _after_reply(self, conn: Connection) -> None:
        self.budget.release(conn.reserved)
        conn.reserved = 0
        if conn.close_after:
            self._close(conn)
            return
        if self._draining.is_set() and not conn.has_pending_bytes():
            self._close(conn)  # stopping: no next request has begun on this connection
            return
        now = time.monotonic()
        conn.state = IDLE
        conn.last_active = now
        conn.deadline = now + self.limits.idle_timeout
        self._set_events(conn, selectors.EVENT_READ)

    def _sweep(self, now: float) -> None:
        for conn in list(self._conns.values()):
            if conn.state == PARKED and now >= conn.parked_until:
                self._parked.remove(conn)
                conn.state = HEADER  # out of the queue; answered below
                self._reply_now(conn, f"service busy: {self.budget.used} of {self.budget.total} bytes in flight;"
                                " try again", kind="busy")
            elif conn.state == IDLE and now >= conn.deadline:
                self._close(conn)
            elif conn.state in (HEADER, BODY) and now >= conn.deadline:
                log.info("closing a connection: request not received within %g s", self.limits.read_timeout)
                self._reply_now(conn, f"timeout: request not received within {self.limits.read_timeout:g} s",
                                kind="timeout")
            elif conn.state == WRITING and now >= conn.deadline:
                log.info("closing a connection: reply not taken within %g s", self.limits.read_timeout)
                self._close(conn)

    def _close(self, conn: Connection) -> None:
        if conn.state == CLOSED:
            return
        if conn.registered:
            try:
                self._sel.unregister(conn.sock)
            except (KeyError, ValueError):
                pass
            conn.registered = 0
        conn.state = CLOSED
        conn.buf = None
        conn.out.clear()
        self.budget.release(conn.reserved)
        conn.reserved = 0
        self._conns.pop(id(conn), None)
        try:
            conn.sock.close()
        except OSError:
            pass

    def drain(self, timeout: float) -> None:
        """Stop accepting; requests begun finish within ``timeout`` seconds."""
        self._drain_deadline = time.monotonic() + timeout
        self._draining.set()
        self.wake()

    def _drain_step(self) -> bool:
        first = self._listener is not None
        if first:
            self._accept(draining=True)  # connections already in the backlog count as begun
            try:
                self._sel.unregister(self._listener)
            except (KeyError, ValueError):
                pass
            self._listener.close()
            self._listener = None
            self.claim.remove_socket()
        now = time.monotonic()
        timed_out = now >= self._drain_deadline
        for conn in list(self._conns.values()):
            close, reason = conn.while_stopping(now, first=first, timed_out=timed_out)
            if reason is not None:
                self._send_quietly(conn.sock, reason, "stopping")
            if close:
                self._close(conn)
        return timed_out or not self._conns

    @property
    def listening(self) -> bool:
        """Whether :meth:`listen` started the I/O thread."""
        return self._io is not None

    def join(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the I/O thread (after :meth:`drain`); False if it is
        still running."""
        if self._io is not None:
            self._io.join(timeout)
            return not self._io.is_alive()
        return True

    def close(self) -> None:
        """Free the wake-up pair (and the selector, where the I/O thread never ran)."""
        if self._io is None:
            self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    def stats(self) -> dict[str, int]:
        """Connections open, requests waiting for budget, bytes in flight and their peak."""
        conns = self._conns
        return {"connections": len(conns), "parked": sum(c.state == PARKED for c in conns.values()),
                "in_flight_bytes": self.budget.used, "peak_in_flight_bytes": self.budget.peak}
