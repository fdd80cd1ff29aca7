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

Three parts, one job each, meeting only at the byte budget: :mod:`.io_loop` (the I/O
thread: a :class:`~.io_loop.ConnectionLoop` over :mod:`.connections`' ``Connection`` objects),
:mod:`.execution` (:func:`answer` and the worker pool) and :mod:`.lifecycle` (:func:`serve`:
start, the watchdog's main loop, the drain). Reserved bytes change hands between the first
two at exactly two points, so the invariant "every byte held is in the budget" is checked
there: a ``RequestJob(conn, buf, n)`` goes to the workers holding its wire bytes, and a
``Reply(conn, payload, close_after)`` comes back holding its payload's. What has no
connection state lives beside them: :mod:`.claim` (one owner per socket), :mod:`.limits`
(the limits and the byte budget), :mod:`.systemd` (sd_notify and the watchdog interval),
:mod:`.protocol` (the wire format) and :mod:`.client`. This module is the front that names
them.
"""

from __future__ import annotations

from .claim import SocketClaim
from .execution import answer
from .lifecycle import DrainTimeout, Watchdog, serve
from .limits import Limits
from .systemd import sd_notify, watchdog_seconds

__all__ = ["DrainTimeout", "Limits", "SocketClaim", "Watchdog", "answer", "sd_notify", "serve", "watchdog_seconds"]
