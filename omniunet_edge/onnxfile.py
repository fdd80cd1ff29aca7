"""What the runtime reads from an ONNX file without a session and without the ``onnx``
package (the runtime install on a Jetson has neither torch nor onnx): the metadata
(``metadata_props``: before a TensorRT session exists, and in ``omniunet-check``) and the
main graph's node names and op types (``omniunet-check``). A minimal protobuf wire-format
reader: the top-level fields are walked in the file by their lengths, so reading the
metadata skips over the weights without reading them.

Field numbers from onnx.proto3: ModelProto.graph = 7, ModelProto.opset_import = 8,
ModelProto.metadata_props = 14; OperatorSetIdProto domain = 1, version = 2;
GraphProto.node = 1; NodeProto.name = 3, NodeProto.op_type = 4; StringStringEntryProto
key = 1, value = 2. What ran here: both readers on real exports, checked against the onnx
package's own parse (tests/check/test_assignment.py, tests/runtime/test_engines.py).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from .files import FileRefused, open_regular

_MODEL_GRAPH, _MODEL_OPSET, _MODEL_METADATA = 7, 8, 14
_OPSET_DOMAIN, _OPSET_VERSION = 1, 2
_GRAPH_NODE = 1
_NODE_NAME, _NODE_OP = 3, 4
_ENTRY_KEY, _ENTRY_VALUE = 1, 2


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _file_varint(f: BinaryIO) -> int:
    data = b""
    while True:
        b = f.read(1)
        if not b:
            raise ValueError("truncated varint")
        data += b
        if not b[0] & 0x80 or len(data) > 10:
            return _varint(memoryview(data), 0)[0]


def _top_level(f: BinaryIO, wanted: int) -> Iterator[bytes]:
    """The length-delimited top-level fields numbered ``wanted`` of the message in ``f``,
    each read whole; every other field is skipped by seeking past it."""
    size = os.fstat(f.fileno()).st_size
    while f.tell() < size:
        key = _file_varint(f)
        number, wire = key >> 3, key & 7
        if wire == 0:
            _file_varint(f)
        elif wire in (1, 5):
            f.seek(8 if wire == 1 else 4, os.SEEK_CUR)
        elif wire == 2:
            n = _file_varint(f)
            if f.tell() + n > size:
                raise ValueError("truncated field")
            if number == wanted:
                yield f.read(n)
            else:
                f.seek(n, os.SEEK_CUR)
        else:
            raise ValueError(f"wire type {wire} is not in protobuf 3")
        if f.tell() > size:
            raise ValueError("truncated field")


def _fields(buf: memoryview):
    """(field number, wire type, value) of one protobuf message; length-delimited values as
    memoryviews (no copy), the others as ints (fixed-width ones as 0: never needed here)."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = 0, pos + 8
        elif wire == 2:
            size, pos = _varint(buf, pos)
            if pos + size > len(buf):
                raise ValueError("truncated field")
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 5:
            value, pos = 0, pos + 4
        else:
            raise ValueError(f"wire type {wire} is not in protobuf 3")
        if pos > len(buf):
            raise ValueError("truncated field")
        yield number, wire, value


def _open(path: str | Path) -> BinaryIO:
    """``path`` opened for reading once it is known to be a regular file: opened with
    ``O_NONBLOCK`` and checked with ``fstat`` first (:func:`omniunet_edge.files.open_regular`),
    so a FIFO or a device is refused at once instead of blocking the reader.

    Raises:
        OSError: missing, unreadable, or not a regular file.
    """
    try:
        fd, _st = open_regular(path)
    except FileRefused as exc:
        raise OSError(f"{path} {exc.reason}") from None
    return os.fdopen(fd, "rb")


def _text(value: memoryview) -> str:
    return bytes(value).decode("utf-8", "replace")


def graph_op_types(path: str | Path) -> dict[str, str]:
    """Node name -> op type of the main graph (nodes without a name are left out).

    Raises:
        OSError: the file cannot be read, or is no regular file (a FIFO is never opened
            blocking).
        ValueError: it is not a protobuf message.
    """
    out: dict[str, str] = {}
    with _open(path) as f:
        graphs = [memoryview(g) for g in _top_level(f, _MODEL_GRAPH)]
    for graph in graphs:
        for gnum, gwire, node in _fields(graph):
            if gnum != _GRAPH_NODE or gwire != 2:
                continue
            name = op = ""
            for nnum, nwire, value in _fields(node):
                if nwire == 2 and nnum == _NODE_NAME:
                    name = _text(value)
                elif nwire == 2 and nnum == _NODE_OP:
                    op = _text(value)
            if name:
                out[name] = op
    return out


def metadata(path: str | Path) -> dict[str, str]:
    """The model's ``metadata_props`` as a dict.

    Raises:
        OSError: the file cannot be read, or is no regular file (a FIFO is never opened
            blocking).
        ValueError: it is not a protobuf message.
    """
    out: dict[str, str] = {}
    with _open(path) as f:
        entries = list(_top_level(f, _MODEL_METADATA))
    for entry in entries:
        key = value = ""
        for enum, ewire, v in _fields(memoryview(entry)):
            if ewire == 2 and enum == _ENTRY_KEY:
                key = _text(v)
            elif ewire == 2 and enum == _ENTRY_VALUE:
                value = _text(v)
        out[key] = value
    return out


def opsets(path: str | Path) -> dict[str, int]:
    """Operator-set domain -> version the model is stamped with (``opset_import``; the
    default domain as ``""``).

    Raises:
        OSError, ValueError: as :func:`metadata`.
    """
    out: dict[str, int] = {}
    with _open(path) as f:
        entries = list(_top_level(f, _MODEL_OPSET))
    for entry in entries:
        domain, version = "", 0
        for onum, owire, v in _fields(memoryview(entry)):
            if owire == 2 and onum == _OPSET_DOMAIN:
                domain = _text(v)
            elif owire == 0 and onum == _OPSET_VERSION:
                version = v
        out["" if domain == "ai.onnx" else domain] = version
    return out


#: The kinds of :func:`foreign_format` that a PyTorch checkpoint is (torch.save writes a zip;
#: older ones a pickle).
CHECKPOINT_KINDS = ("a zip archive", "a Python pickle")
#: The first bytes of files that are often given as a model by mistake, and what they are.
_NOT_ONNX = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"II*\x00", "a TIFF image"),
    (b"MM\x00*", "a TIFF image"),
    (b"PK\x03\x04", CHECKPOINT_KINDS[0]),
    (b"\x80\x02", CHECKPOINT_KINDS[1]),
    (b"\x80\x03", CHECKPOINT_KINDS[1]),
    (b"\x80\x04", CHECKPOINT_KINDS[1]),
    (b"\x80\x05", CHECKPOINT_KINDS[1]),
    (b"\x1f\x8b", "a gzip file"),
    (b"\x89HDF", "an HDF5 file (a Keras model?)"),
    (b"\x93NUMPY", "a NumPy array file"),
    (b"#ROSBAG", "a ROS 1 bag"),
    (b"SQLite format 3\x00", "an SQLite database (a ROS 2 bag's .db3?)"),
    (b"\x89MCAP", "an MCAP file (a ROS 2 bag)"),
    (b"{", "a JSON file"),
)


def foreign_format(path: str | Path) -> str | None:
    """What the file is by its first bytes, where it is a kind of file that is no ONNX model
    ("a PNG image"); None otherwise (an ONNX file, or one this cannot name). An ONNX model's
    first bytes are a protobuf field key (ir_version), which none of these signatures is.

    Raises:
        OSError: as :func:`metadata`.
    """
    with _open(path) as f:
        head = f.read(16)
    return next((what for magic, what in _NOT_ONNX if head.startswith(magic)), None)


def is_qdq(path: str | Path) -> bool:
    """Whether the file is a QDQ (INT8) graph: it has DequantizeLinear nodes. The one rule
    for "runs as INT8" (:func:`omniunet_edge.providers.disabled_optimizers`), whatever the
    metadata says (a graph from ``lower_precision`` still carries its FP32 metadata).

    Raises:
        OSError, ValueError: as :func:`graph_op_types`.
    """
    return "DequantizeLinear" in graph_op_types(path).values()


def _key_bytes(number: int, wire: int) -> bytes:
    return _varint_bytes(number << 3 | wire)


def _varint_bytes(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _metadata_entry(key: str, value: str) -> bytes:
    body = b"".join(_key_bytes(num, 2) + _varint_bytes(len(v)) + v
                    for num, v in ((_ENTRY_KEY, key.encode()), (_ENTRY_VALUE, value.encode())))
    return _key_bytes(_MODEL_METADATA, 2) + _varint_bytes(len(body)) + body


def with_metadata(src: str | Path, out: BinaryIO, entries: dict[str, str]) -> None:
    """Write into ``out`` the model ``src`` with its ``metadata_props`` entries ``entries``
    set: every top-level field copied byte for byte (the graph and its weights untouched),
    an existing entry of one of those keys left out, the new entries appended (a protobuf
    repeated field may be split across the message). Only for self-contained files: the
    exports are.

    Raises:
        OSError, ValueError: as :func:`metadata`.
    """
    with _open(src) as f:
        size = os.fstat(f.fileno()).st_size
        while f.tell() < size:
            start = f.tell()
            key = _file_varint(f)
            number, wire = key >> 3, key & 7
            if wire == 0:
                _file_varint(f)
                end = f.tell()
            elif wire in (1, 5):
                end = f.tell() + (8 if wire == 1 else 4)
            elif wire == 2:
                n = _file_varint(f)
                end = f.tell() + n
            else:
                raise ValueError(f"wire type {wire} is not in protobuf 3")
            if end > size:
                raise ValueError("truncated field")
            f.seek(start)
            raw = f.read(end - start)
            if number == _MODEL_METADATA and wire == 2:
                body = memoryview(raw)[len(raw) - n:]
                name = next((_text(v) for enum, ewire, v in _fields(body) if ewire == 2 and enum == _ENTRY_KEY), "")
                if name in entries:
                    continue
            out.write(raw)
    for k, v in entries.items():
        out.write(_metadata_entry(k, v))
