"""The systemd side of ``omniunet-serve``: sd_notify messages and the watchdog interval."""

from __future__ import annotations

import logging
import os
import socket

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


def watchdog_seconds() -> float | None:
    """systemd's WatchdogSec for this process ($WATCHDOG_USEC, honouring $WATCHDOG_PID), or None."""
    try:
        usec = int(os.environ.get("WATCHDOG_USEC", "0"))
    except ValueError:
        return None
    pid = os.environ.get("WATCHDOG_PID")
    if usec <= 0 or (pid and pid.strip() != str(os.getpid())):
        return None
    return usec / 1e6


# -- the socket's owner ------------------------------------------------------------------
