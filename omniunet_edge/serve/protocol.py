"""The wire protocol of ``omniunet-serve``: length-prefixed ``.npz`` messages.

* request: 8-byte big-endian length, then an ``.npz`` with ``rgb`` and optionally
  ``depth``, ``thermal``, ``deadline_ms`` and ``registered`` (raw frames unless set);
* reply: 8-byte big-endian length, then an ``.npz`` with ``labels``, ``confidence`` and
  ``meta`` (a JSON string as uint8: modalities, flags, timings, late), or only ``meta``
  holding ``{"error": ...}`` when the frame was refused.

Arrays are read with ``allow_pickle=False``, and a request over ``MAX_REQUEST`` bytes is
refused unread, so a confused or hostile client cannot run code or exhaust memory.
"""

from __future__ import annotations

import io
import json
import socket
import struct
import zipfile

import numpy as np

from ..errors import InputError, one_line

#: Largest request accepted: a 1280x720 RGB + float64 depth + float64 thermal frame is
#: about 12 MB.
MAX_REQUEST = 64 * 2**20
_LEN = struct.Struct(">Q")


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            raise ConnectionError("connection closed mid-message")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def send_message(sock: socket.socket, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    sock.sendall(_LEN.pack(len(data)) + data)


def recv_message(sock: socket.socket, limit: int = MAX_REQUEST) -> dict[str, np.ndarray]:
    """One length-prefixed ``.npz``.

    Raises:
        InputError: longer than ``limit``, or not an ``.npz`` of plain arrays.
    """
    (n,) = _LEN.unpack(_recv_exact(sock, _LEN.size))
    if n > limit:
        raise InputError(f"message of {n} bytes is over the {limit}-byte limit")
    data = _recv_exact(sock, n)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:  # refuse a zip bomb before inflating it
            inflated = sum(info.file_size for info in zf.infolist())
        if inflated > 4 * limit:
            raise InputError(f"request inflates to {inflated} bytes, over {4 * limit}")
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(one_line(f"request is not an .npz of plain arrays: {type(exc).__name__}: {exc}")) from None



def encode_meta(d: dict) -> np.ndarray:
    """A JSON object as the uint8 ``meta`` array of a reply."""
    return np.frombuffer(json.dumps(d).encode(), dtype=np.uint8)


def decode_meta(a: np.ndarray) -> dict:
    """The JSON object of a reply's ``meta`` array."""
    return json.loads(bytes(a).decode())
