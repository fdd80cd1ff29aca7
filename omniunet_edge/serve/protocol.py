"""The wire protocol of ``omniunet-serve``: length-prefixed ``.npz`` messages.

* request: 8-byte big-endian length, then an ``.npz`` with ``rgb`` and optionally
  ``depth``, ``thermal``, ``deadline_ms`` and ``registered`` (raw frames unless set);
* reply: 8-byte big-endian length, then an ``.npz`` with ``labels``, ``confidence`` and
  ``meta`` (a JSON string as uint8: modalities, flags, timings, late), or only ``meta``
  holding ``{"error": reason, "kind": ...}`` when the frame was refused or not served.
  ``kind`` is ``"input"`` (the frame or message was refused: the client raises
  :class:`~omniunet_edge.errors.InputError`), ``"busy"`` (also ``"busy": true``: try again
  shortly), ``"timeout"``, ``"stopping"`` or ``"internal"`` (the client raises
  :class:`~omniunet_edge.errors.ServiceError`). A reply without ``kind`` is ``"input"``.

Decoding is fail-closed and bounded before anything is allocated (:func:`decode_npz`):
the message length against ``max_request``; the zip's end record (member count and central
directory size) before :mod:`zipfile` parses it; only stored or deflated, unencrypted
members; the inflated size of all members; then each ``.npy`` header (read with
:func:`numpy.lib.format.read_magic` / ``read_array_header_*``) for its dtype (plain bool,
integer or float only: no objects, no structured or string dtypes) and its declared size.
Arrays are never unpickled.

Over 300 lines because decoding a hostile ``.npz`` safely (zip records and ``.npy``
headers checked before any allocation) is one job and is kept in one place.
"""

from __future__ import annotations

import io
import json
import math
import socket
import struct
import threading
import zipfile

import numpy as np

from ..errors import InputError, one_line

#: Largest request accepted: a 1280x720 RGB + float64 depth + float64 thermal frame is
#: about 12 MB.
MAX_REQUEST = 64 * 2**20
#: Largest total of array bytes a request may declare (sum over its members, decoded).
MAX_DECODED = 64 * 2**20
#: Most members an ``.npz`` may hold.
MAX_MEMBERS = 8
#: The members a request may carry; any other member is ignored unread.
REQUEST_FIELDS = ("rgb", "depth", "thermal", "deadline_ms", "registered")
#: dtype kinds a member may have: bool, signed and unsigned integers, floats.
PLAIN_KINDS = "biuf"

_LEN = struct.Struct(">Q")
_EOCD = struct.Struct("<4s4H2LH")        # end of central directory record
_EOCD64_LOCATOR = struct.Struct("<4sLQL")
_EOCD64 = struct.Struct("<4sQ2H2L4Q")
_MAX_CENTRAL_DIRECTORY = 64 * 1024      # bytes; np.savez writes ~80 a member
_MAX_NDIM = 8
_NPY_HEADER_SLACK = 4096                # bytes an .npy header may add to its data


def _refuse(reason: str) -> InputError:
    return InputError(one_line(f"request is not an .npz of plain arrays: {reason}"))


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            raise ConnectionError("connection closed mid-message")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def encode_npz(arrays: dict[str, np.ndarray]) -> bytes:
    """The ``.npz`` bytes of a message (no length prefix).

    Raises:
        InputError: an array the protocol cannot carry (object dtype, not an array).
    """
    clean = {}
    for name, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.hasobject or a.dtype.kind not in PLAIN_KINDS:
            raise InputError(f"{name!r} has dtype {a.dtype}; the service takes bool, integer or float arrays")
        clean[name] = a
    buf = io.BytesIO()
    np.savez(buf, **clean)
    return buf.getvalue()


def length_prefix(n: int) -> bytes:
    """The 8-byte big-endian length that precedes a message of ``n`` bytes."""
    return _LEN.pack(n)


def read_length(header: bytes) -> int:
    """The message length in an 8-byte prefix."""
    return _LEN.unpack(header)[0]


def send_message(sock: socket.socket, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    sock.sendall(_LEN.pack(len(data)))
    sock.sendall(data)


def recv_message(sock: socket.socket, limit: int = MAX_REQUEST, *, max_decoded: int | None = None,
                 names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """One length-prefixed ``.npz`` from a blocking socket.

    Args:
        limit: the most bytes the message may have on the wire.
        max_decoded: the most array bytes its members may declare (default ``4 * limit``).
        names: decode only these members (default all).

    Raises:
        InputError: longer than ``limit``, or not an ``.npz`` of plain arrays within the limits.
        ConnectionError: the peer closed the connection mid-message.
    """
    n = read_length(_recv_exact(sock, _LEN.size))
    if n > limit:
        raise InputError(f"message of {n} bytes is over the {limit}-byte limit")
    data = _recv_exact(sock, n)
    return decode_npz(data, max_decoded=4 * limit if max_decoded is None else max_decoded, names=names)


class _ViewFile:
    """A read-only, seekable file over a buffer (bytes, bytearray, mmap), without copying it."""

    def __init__(self, buffer) -> None:
        self._view = memoryview(buffer).cast("B")
        self._pos = 0

    def read(self, n: int = -1) -> bytes:
        end = len(self._view) if n is None or n < 0 else min(len(self._view), self._pos + n)
        out = bytes(self._view[self._pos:end])
        self._pos = max(self._pos, end)
        return out

    def seek(self, offset: int, whence: int = 0) -> int:
        if whence == 0 and offset < 0:
            raise ValueError(f"negative seek position {offset}")
        base = {0: 0, 1: self._pos, 2: len(self._view)}[whence]
        self._pos = max(0, base + offset)  # as io.BytesIO does
        return self._pos

    def tell(self) -> int:
        return self._pos

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        self._view.release()


def _central_directory(view: memoryview) -> tuple[int, int]:
    """(members, central directory bytes) from the zip's end record, read the way
    :mod:`zipfile` finds it (the last record; zip64 where its fields say so)."""
    size = len(view)
    if size < _EOCD.size:
        raise _refuse(f"{size} bytes is too short for a zip")
    start = size - _EOCD.size
    if bytes(view[start:start + 4]) != b"PK\x05\x06" or bytes(view[-2:]) != b"\0\0":
        tail = bytes(view[max(0, size - _EOCD.size - 65535):])
        at = tail.rfind(b"PK\x05\x06")
        if at < 0 or at + _EOCD.size > len(tail):
            raise _refuse("no zip end record")
        start = size - len(tail) + at
    rec = _EOCD.unpack(bytes(view[start:start + _EOCD.size]))
    entries, cd_size = rec[4], rec[5]
    loc = start - _EOCD64_LOCATOR.size
    if loc >= 0 and bytes(view[loc:loc + 4]) == b"PK\x06\x07":
        rec64_at = loc - _EOCD64.size
        if rec64_at >= 0 and bytes(view[rec64_at:rec64_at + 4]) == b"PK\x06\x06":
            rec64 = _EOCD64.unpack(bytes(view[rec64_at:rec64_at + _EOCD64.size]))
            entries, cd_size = rec64[7], rec64[8]
    return entries, cd_size


#: numpy parses an .npy header with ``ast.literal_eval``, and CPython 3.11's AST constructor
#: keeps one recursion counter for the interpreter: two threads parsing at once (clients
#: sending from several threads, the service's connections) can raise a spurious
#: ``SystemError: AST constructor recursion depth mismatch`` (CPython gh-106905; seen once in
#: this suite under load, a well-formed reply refused). One header at a time, and the data read
#: after it here, not by ``read_array`` (which would parse the header again, unlocked).
_HEADER_LOCK = threading.Lock()


def _npy_header(f, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        with _HEADER_LOCK:
            if version == (1, 0):
                shape, fortran, dtype = fmt.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, dtype = fmt.read_array_header_2_0(f)
            else:
                shape = None
        if shape is None:
            raise _refuse(f"member {name!r} is .npy format {version[0]}.{version[1]}; 1.0 and 2.0 are read")
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises several types
        raise _refuse(f"member {name!r} has no valid .npy header: {type(exc).__name__}: {exc}") from None
    return shape, fortran, dtype


def decode_npz(buffer, *, max_decoded: int = MAX_DECODED, max_members: int = MAX_MEMBERS,
               names: tuple[str, ...] | None = None, before_read=None) -> dict[str, np.ndarray]:
    """The arrays of one ``.npz`` message, every limit checked before anything is allocated.

    Args:
        buffer: the message (bytes, bytearray, mmap or memoryview); not copied.
        max_decoded: the most bytes all decoded members may declare together.
        max_members: the most members the zip may hold.
        names: decode only these members (``"rgb"`` for ``rgb.npy``); others are skipped
            unread. Default: all.
        before_read: called with the bytes the members declare, after every check and
            before any array is allocated (to reserve memory); what it raises propagates.

    Raises:
        InputError: not a zip, too many members, compressed other than by deflate,
            encrypted, inflating past the limit, an ``.npy`` header that does not parse, a
            dtype other than plain bool/int/float, or a declared size past the limit.
    """
    view = memoryview(buffer).cast("B")
    f = _ViewFile(view)
    callback_error: list[BaseException] = []
    try:
        entries, cd_size = _central_directory(view)
        if entries > max_members:
            raise _refuse(f"zip holds {entries} members, over {max_members}")
        if cd_size > _MAX_CENTRAL_DIRECTORY:
            raise _refuse(f"zip central directory of {cd_size} bytes, over {_MAX_CENTRAL_DIRECTORY}")
        try:
            zf = zipfile.ZipFile(f)
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - zipfile raises many types for a bad zip
            raise _refuse(f"{type(exc).__name__}: {exc}") from None
        with zf:
            infos = zf.infolist()
            if len(infos) > max_members:
                raise _refuse(f"zip holds {len(infos)} members, over {max_members}")
            inflated = sum(info.file_size for info in infos)
            if inflated > max_decoded + _NPY_HEADER_SLACK * len(infos):
                raise InputError(f"request inflates to {inflated} bytes, over {max_decoded}")
            wanted: dict[str, zipfile.ZipInfo] = {}
            for info in infos:
                key = info.filename.removesuffix(".npy")
                if key in wanted:
                    raise _refuse(f"member {key!r} appears twice")
                if names is not None and key not in names:
                    continue
                if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                    raise _refuse(f"member {key!r} uses zip compression method {info.compress_type};"
                                  " only stored and deflated are read")
                if info.flag_bits & 0x1:
                    raise _refuse(f"member {key!r} is encrypted")
                wanted[key] = info
            declared_total = 0
            headers = {}
            for key, info in wanted.items():
                with zf.open(info) as member:
                    shape, fortran, dtype = _npy_header(member, key)
                    data_at = member.tell()
                if dtype.hasobject or dtype.kind not in PLAIN_KINDS or dtype.fields is not None:
                    raise _refuse(f"member {key!r} has dtype {dtype}; only bool, integer and float arrays are read")
                if len(shape) > _MAX_NDIM:
                    raise _refuse(f"member {key!r} has {len(shape)} dimensions, over {_MAX_NDIM}")
                declared = math.prod(shape) * dtype.itemsize
                if declared > max_decoded:
                    raise InputError(f"member {key!r} declares {dtype} {tuple(shape)} = {declared} bytes,"
                                     f" over the {max_decoded}-byte limit")
                declared_total += declared
                headers[key] = (shape, fortran, dtype, data_at)
            if declared_total > max_decoded:
                raise InputError(f"request declares {declared_total} bytes of arrays, over the {max_decoded}-byte limit")
            if before_read is not None:
                try:
                    before_read(declared_total)
                except BaseException as exc:
                    callback_error.append(exc)
                    raise
            out = {}
            for key, info in wanted.items():
                try:
                    with zf.open(info) as member:
                        # The data after the header parsed above, as numpy's read_array reads it
                        # (read_array would parse the header again, outside the lock).
                        shape, fortran, dtype, data_at = headers[key]
                        member.read(data_at)
                        size = math.prod(shape) * dtype.itemsize
                        data = member.read(size)
                        if len(data) != size:
                            raise ValueError(f"EOF: reading array data, expected {size} bytes got {len(data)}")
                        array = np.frombuffer(data, dtype=dtype)
                        out[key] = array.reshape(shape[::-1]).T if fortran else array.reshape(shape)
                except InputError:
                    raise
                except Exception as exc:  # noqa: BLE001 - truncated data, bad CRC, zlib errors
                    raise _refuse(f"member {key!r}: {type(exc).__name__}: {exc}") from None
            return out
    except InputError:
        raise
    except Exception as exc:  # anything else a hostile zip provokes is a refusal too
        if callback_error and exc is callback_error[0]:
            raise
        raise _refuse(f"{type(exc).__name__}: {exc}") from None
    finally:
        f.close()
        view.release()


def encode_meta(d: dict) -> np.ndarray:
    """A JSON object as the uint8 ``meta`` array of a reply."""
    return np.frombuffer(json.dumps(d).encode(), dtype=np.uint8)


def decode_meta(a: np.ndarray) -> dict:
    """The JSON object of a reply's ``meta`` array."""
    return json.loads(bytes(a).decode())


def error_reply(reason: str, kind: str = "input") -> dict[str, np.ndarray]:
    """A reply holding only ``meta`` = ``{"error": reason, "kind": kind}`` (and
    ``"busy": true`` for ``kind="busy"``)."""
    meta: dict = {"error": one_line(reason), "kind": kind}
    if kind == "busy":
        meta["busy"] = True
    return {"meta": encode_meta(meta)}
