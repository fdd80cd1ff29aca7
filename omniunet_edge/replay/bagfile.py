"""The files of a ROS 2 bag replay, checked before ``rosbags`` touches them, and one message
decoded without trusting it.

* :func:`check_bag_path`: the input is a bag folder (``metadata.yaml`` and its storage
  files) or one ``.mcap``/``.db3`` file; every file of it is a regular file, found with
  ``stat`` (never opened: a FIFO as ``metadata.yaml`` would block the reader for ever).
* :func:`check_output_bag`: the output bag is new, outside the input, and can be made.
* :func:`decode`: one message's CDR bytes to a message, or the reason it cannot be (a
  truncated payload, a length field of 4 GB): the one place both replay passes decode, so
  they count the same messages (:mod:`.bag` pairs sets by each sensor's arrival ordinal).
* :class:`Stream`: a reader's messages, where damage at the storage level (a truncated or
  garbled sqlite3/MCAP file, raised by the reader's own loop) ends the stream with its reason
  instead of a library traceback.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..errors import InputError, one_line
from ..files import FileRefused, check_output_place, entry_problem, within

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
#: Storage file suffix -> rosbag2 storage plugin.
STORAGE_SUFFIXES = {".db3": "sqlite3", ".mcap": "mcap"}
#: Files of a bag folder that rosbags opens (checked to be regular files first).
BAG_FILE_SUFFIXES = (*STORAGE_SUFFIXES, ".yaml", ".zstd")
#: Message types each sensor's topic may have: colour also compressed (jpeg/png, decoded
#: with OpenCV); depth and thermal raw only (compressedDepth is not decoded).
SENSOR_TYPES = {"rgb": (IMAGE, COMPRESSED_IMAGE), "depth": (IMAGE,), "thermal": (IMAGE,)}


def decode_errors() -> tuple[type[BaseException], ...]:
    """What ``deserialize_cdr`` raises on damaged bytes: rosbags' own ``SerdeError`` and the
    plain errors a short or garbled buffer gives (pinned in tests/replay/test_bag_damage.py).
    ``MemoryError``: a length field of 4 GB in a message that is not that long."""
    from rosbags.serde import SerdeError

    return (SerdeError, struct.error, IndexError, ValueError, OverflowError, MemoryError)


def decode(ts, msgtype: str, raw: bytes, errors: tuple[type[BaseException], ...]) -> tuple[object | None, str | None]:
    """(message, None), or (None, why) for bytes that do not decode as ``msgtype`` or whose
    header stamp is no time."""
    try:
        msg = ts.deserialize_cdr(raw, msgtype)
        stamp = msg.header.stamp
        if not (0 <= int(stamp.nanosec) < 1_000_000_000):
            return None, f"header stamp has {int(stamp.nanosec)} nanoseconds"
    except errors as exc:
        return None, one_line(f"cannot decode {len(raw)} bytes as {msgtype}: {type(exc).__name__}: {exc}", 300)
    return msg, None


class Stream:
    """The messages of ``reader`` on ``connections``, at most ``limit`` of them; an error the
    reader's loop raises ends the stream and is kept in ``error`` (with ``count``, the
    messages yielded before it)."""

    def __init__(self, reader, connections: Iterable, limit: int | None = None) -> None:
        self._it = reader.messages(connections=list(connections))
        self.limit = limit
        self.count = 0
        self.error: str | None = None

    def __iter__(self) -> Iterator[tuple[object, int, bytes]]:
        while self.limit is None or self.count < self.limit:
            try:
                item = next(self._it)
            except StopIteration:
                return
            except Exception as exc:  # apsw, the MCAP reader, zstd: each raises its own types
                self.error = one_line(f"{type(exc).__name__}: {exc}", 300)
                return
            self.count += 1
            yield item


def check_bag_path(path: Path) -> tuple[Path, str]:
    """The path to give ``rosbags`` for the input ``path`` and the storage plugin it uses.

    ``path`` is a bag folder (with ``metadata.yaml``; without one, a folder holding a single
    ``.mcap``/``.db3`` file is read through that file) or such a file itself. Every file
    rosbags will open is checked with ``stat`` to be a regular file first.

    Raises:
        InputError: missing, a dangling link, a FIFO or another special file, or no bag.
    """
    path = Path(path)
    problem = entry_problem(path)
    if problem == "does not exist":
        raise InputError(f"bag {path} does not exist")
    if path.is_dir():
        entries = sorted(os.listdir(path))
        for name in entries:
            if os.path.splitext(name)[1].lower() in BAG_FILE_SUFFIXES:
                bad = entry_problem(path / name)
                if bad is not None:
                    raise InputError(f"bag {path}: {name} {bad}")
        stores = [n for n in entries if os.path.splitext(n)[1].lower() in STORAGE_SUFFIXES]
        if "metadata.yaml" in entries:
            storage = "mcap" if any(n.lower().endswith(".mcap") for n in stores) else "sqlite3"
            return path, storage
        if len(stores) == 1:
            return path / stores[0], STORAGE_SUFFIXES[os.path.splitext(stores[0])[1].lower()]
        raise InputError(f"bag {path} has no metadata.yaml" + (f" and {len(stores)} storage files" if stores else
                         " and no .mcap or .db3 file") + ": not a rosbag2 folder")
    if problem is not None:
        raise InputError(f"bag {path} {problem}")
    suffix = path.suffix.lower()
    if suffix in STORAGE_SUFFIXES:
        return path, STORAGE_SUFFIXES[suffix]
    if path.name == "metadata.yaml":
        raise InputError(f"bag {path}: give the bag folder, {path.parent}, not its metadata file")
    raise InputError(f"bag {path} is a {suffix or 'suffix-less'} file: give a rosbag2 folder or its .mcap/.db3 file")


def input_root(in_bag: Path) -> Path:
    """What a run must not write into: the bag folder (also when its storage file was given)."""
    in_bag = Path(in_bag)
    if in_bag.is_file() and (in_bag.parent / "metadata.yaml").exists():
        return in_bag.parent
    return in_bag


def check_output_bag(path: Path, in_bag: Path | None = None) -> None:
    """Refuse an output bag before anything is read: it exists (a dangling link included;
    rosbag2 writes a new folder), lies in the input bag, or cannot be made there.

    Raises:
        InputError: one line naming the output and why.
    """
    path = Path(path)
    if os.path.islink(path) and not path.exists():
        raise InputError(f"output bag {path} {entry_problem(path)} (to {os.readlink(path)}); rosbag2 writes"
                         " a new folder: remove the link or name another")
    if path.exists():
        raise InputError(f"output bag {path} exists already; rosbag2 writes a new folder")
    if in_bag is not None and os.path.lexists(in_bag) and within(path, input_root(in_bag)):
        raise InputError(f"output bag {path} is inside the input bag {input_root(in_bag)}: choose a folder outside it")
    try:
        check_output_place(path, "bag")
    except FileRefused as exc:
        raise InputError(f"output bag {path} {exc.reason}") from None
