"""``omniunet-serve``: one warm ``Segmenter`` behind a Unix socket, for systemd.

The rover software that does not use ROS 2 sends frames to a long-running service instead
of loading the model (and on a Jetson, the TensorRT engine) itself; the wire format is
:mod:`.protocol`'s, the client :mod:`.client`'s. A bad frame gets an error reply; the
service keeps running.

systemd: ``Type=notify`` gets ``READY=1`` once the model is warm (TensorRT engine built or
loaded), and ``WATCHDOG=1`` every half ``WatchdogSec`` while the service is healthy.
"""

from __future__ import annotations

import logging
import os
import socket
import socketserver
import struct
import threading
from pathlib import Path

import numpy as np

from ..errors import InputError, OmniUnetError, one_line
from ..segmenter import Segmenter
from .protocol import encode_meta, recv_message, send_message

log = logging.getLogger(__name__)


def sd_notify(message: str) -> bool:
    """Send one sd_notify message to $NOTIFY_SOCKET; False when not run by systemd or when
    it cannot be delivered. Never blocks and never raises: a full or vanished notify socket
    must not stall or kill the service."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]  # abstract namespace
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.setblocking(False)
            s.connect(addr)
            s.send(message.encode())
    except OSError as exc:
        log.warning("sd_notify %r not delivered: %s", message.split("\n")[0], exc)
        return False
    return True


class _Handler(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        seg: Segmenter = self.server.segmenter  # type: ignore[attr-defined]
        while True:
            try:
                req = recv_message(self.request)
            except (ConnectionError, struct.error):
                return
            except InputError as exc:
                # The stream is out of step after a refused length: answer, then hang up.
                send_message(self.request, {"meta": encode_meta({"error": str(exc)})})
                return
            send_message(self.request, answer(seg, req))


def answer(seg: Segmenter, req: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The reply to one request (never raises for a bad frame)."""
    try:
        if "rgb" not in req:
            raise InputError("request has no 'rgb' array")
        deadline = float(req["deadline_ms"]) if "deadline_ms" in req else None
        run = seg.segment_registered if bool(req.get("registered", False)) else seg.segment
        r = run(req["rgb"], req.get("depth"), req.get("thermal"), deadline_ms=deadline)
    except OmniUnetError as exc:
        return {"meta": encode_meta({"error": str(exc)})}
    except (TypeError, ValueError) as exc:
        return {"meta": encode_meta({"error": one_line(f"malformed request: {exc}")})}
    meta = {"modalities": list(r.modalities), "flags": r.flags, "timings": r.timings, "late": r.late}
    return {"labels": r.labels, "confidence": r.confidence, "meta": encode_meta(meta)}


class Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True

    def __init__(self, path: str | Path, segmenter: Segmenter) -> None:
        path = Path(path)
        if path.is_socket():
            path.unlink()  # a stale socket from a previous run
        self.segmenter = segmenter
        super().__init__(str(path), _Handler)
        os.chmod(path, 0o660)


def serve(seg: Segmenter, socket_path: str | Path, stop: threading.Event | None = None) -> None:
    """Warm up, tell systemd we are ready, serve until ``stop`` is set (or forever)."""
    first = seg.warmup()
    log.info("warm: first run %.0f ms on %s", first, seg.providers[0])
    stop = stop or threading.Event()
    with Server(socket_path, seg) as server:
        thread = threading.Thread(target=server.serve_forever, name="omniunet-serve", daemon=True)
        thread.start()
        sd_notify(f"READY=1\nSTATUS=serving on {socket_path} ({seg.providers[0]})")
        usec = int(os.environ.get("WATCHDOG_USEC", "0"))
        while not stop.wait(usec / 2e6 if usec else 3600):
            if usec:
                sd_notify("WATCHDOG=1")
        sd_notify("STOPPING=1")
        server.shutdown()
