"""The client of ``omniunet-serve``: one frame in, one map out."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np

from ..errors import InputError
from .protocol import decode_meta, recv_message, send_message


def request(socket_path: str | Path, rgb, depth=None, thermal=None, *, deadline_ms: float | None = None,
            registered: bool = False, timeout: float = 30.0) -> dict:
    """Client side: send one frame, return ``labels``, ``confidence`` and the meta fields.

    Raises:
        InputError: the service refused the frame (its reason).
    """
    arrays = {"rgb": np.asarray(rgb)}
    if depth is not None:
        arrays["depth"] = np.asarray(depth)
    if thermal is not None:
        arrays["thermal"] = np.asarray(thermal)
    if deadline_ms is not None:
        arrays["deadline_ms"] = np.float64(deadline_ms)
    if registered:
        arrays["registered"] = np.bool_(True)
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(socket_path))
        send_message(s, arrays)
        reply = recv_message(s, limit=1 << 31)
    meta = decode_meta(reply["meta"])
    if "error" in meta:
        raise InputError(meta["error"])
    return {"labels": reply["labels"], "confidence": reply["confidence"], **meta}
