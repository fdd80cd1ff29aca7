"""The loop every benchmark worker process runs once it is ready: answer the parent's
commands one at a time until it says ``quit``.

A leaf: it imports nothing from the package, so the workers (``workers.py``) and the peers
(``peers.py``) both build on it without importing each other.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from typing import Any


def serve(conn, handlers: dict[str, Callable[[], Any]]) -> None:
    """Answer each command ``conn`` receives with ``("ok", handlers[cmd]())``, or
    ``("error", traceback)`` where the handler raised, until ``"quit"``."""
    while True:
        cmd = conn.recv()
        if cmd == "quit":
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", handlers[cmd]()))
        except Exception:  # reported to the parent, which raises
            conn.send(("error", traceback.format_exc()))
