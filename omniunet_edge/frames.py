"""Reading frames from files: one frame (PNG/JPG, BASEPROD CSV, NPY), a ground-truth mask,
and a folder in the labelled BASEPROD layout (:class:`LabelledSet`).

Core, not evaluation: the exporter calibrates INT8 on a labelled folder, the evaluation
scores one, and the CLIs read single frames; all of them read files the same way here.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .contract import TerrainClass
from .errors import InputError, one_line
from .files import FileRefused, read_regular

#: No frame file (PNG/JPG/TIFF, CSV or NPY) is larger than this: a 1280x720 float64 CSV is
#: about 10 MB, the same frame as NPY 7.4 MB.
MAX_FRAME_BYTES = 256 << 20
#: A decoded frame (or an NPY array) holds at most this many values (16384 x 16384 / 4)...
MAX_FRAME_VALUES = 1 << 26
#: ... and is at most this many pixels a side (the calibration's image size bound).
MAX_FRAME_SIDE = 16384
#: A split file (image ids, one a line) is at most this large.
MAX_SPLIT_BYTES = 16 << 20
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
#: NPY dtypes a frame may have (bool, ints, floats, complex; the Segmenter judges which fit).
NPY_KINDS = "buifc"


def read_bytes(path: Path, what: str, cap: int = MAX_FRAME_BYTES) -> bytes:
    """The contents of the regular file ``path``, at most ``cap`` bytes, without blocking on
    a FIFO or reading a device (:func:`omniunet_edge.files.read_regular`).

    Raises:
        InputError: missing, not a regular file, empty, larger than ``cap`` or unreadable;
            ``what`` ("depth file", "mask") names it in the message.
    """
    try:
        return read_regular(path, cap)
    except FileRefused as exc:
        raise InputError(one_line(f"{what} {path} {exc.reason}")) from None


def _check_size(path: Path, kind: str, shape: tuple[int, ...], what: str) -> None:
    if any(n > MAX_FRAME_SIDE for n in shape[:2]) or int(np.prod(shape, dtype=object)) > MAX_FRAME_VALUES:
        raise InputError(one_line(f"{kind} {what} {path} is {'x'.join(map(str, shape))}; a frame is at most"
                                  f" {MAX_FRAME_SIDE} pixels a side and {MAX_FRAME_VALUES} values"))


def _read_npy(path: Path, kind: str, data: bytes) -> NDArray:
    """An NPY array, its header read and checked (dtype, size, length) before the data."""
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"NPY format version {version[0]}.{version[1]} is not read here")
    except (ValueError, OSError, SyntaxError, TypeError, OverflowError, MemoryError, RecursionError) as exc:
        raise InputError(one_line(f"cannot read {kind} file {path}: not a valid NPY file: {exc}", 300)) from None
    if any(n < 0 for n in shape):
        raise InputError(f"cannot read {kind} file {path}: its header declares the shape {shape}")
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None or dtype.kind not in NPY_KINDS:
        raise InputError(f"{kind} file {path} holds dtype {dtype}; a frame holds numbers (no objects or records)")
    _check_size(path, kind, tuple(shape), "file")
    need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    have = len(data) - f.tell()
    if have != need:
        raise InputError(f"{kind} file {path} is {'truncated' if have < need else 'longer than its header says'}:"
                         f" its header declares {'x'.join(map(str, shape)) or 'a scalar'} {dtype} ({need} bytes),"
                         f" the file holds {have}")
    arr = np.frombuffer(data, dtype=dtype, count=int(np.prod(shape, dtype=np.int64)), offset=f.tell())
    return arr.reshape(shape, order="F" if fortran else "C").copy()


def _read_csv(path: Path, kind: str, data: bytes) -> NDArray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": refused below
            arr = np.loadtxt(io.BytesIO(data), delimiter=",", dtype=np.float64, ndmin=2)
    except (ValueError, OSError, UnicodeDecodeError, OverflowError) as exc:
        raise InputError(one_line(f"cannot read {kind} file {path}: {exc}", 300)) from None
    if arr.size == 0:
        raise InputError(f"{kind} file {path} holds no values")
    _check_size(path, kind, arr.shape, "file")
    return arr


def _image_shape(data: bytes) -> tuple[int, int] | None:
    """(height, width) from a PNG, JPEG or TIFF header, without decoding; None where the
    header cannot be read."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = int.from_bytes(data[i + 2:i + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if i + 9 > len(data):
                    return None
                return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
            if length < 2:
                return None
            i += 2 + length
        return None
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        order = "little" if data[:2] == b"II" else "big"
        try:
            ifd = int.from_bytes(data[4:8], order)
            n = int.from_bytes(data[ifd:ifd + 2], order)
            dims = {}
            for k in range(n):
                e = ifd + 2 + 12 * k
                tag, typ = int.from_bytes(data[e:e + 2], order), int.from_bytes(data[e + 2:e + 4], order)
                if tag in (256, 257):
                    dims[tag] = int.from_bytes(data[e + 8:e + (10 if typ == 3 else 12)], order)
            return (dims[257], dims[256]) if len(dims) == 2 else None
        except (KeyError, IndexError, ValueError):
            return None
    return None


def _read_image(path: Path | str, what: str, data: bytes) -> NDArray:
    """Decode PNG/JPEG/TIFF bytes (header size checked first); colour stays BGR(A)."""
    shape = _image_shape(data)
    if shape is None:
        raise InputError(f"cannot decode {what} {path}: not a PNG, JPEG or TIFF image (or its header is damaged)")
    _check_size(path, what.split()[0], shape, "image")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"cannot decode {what} {path} (truncated or corrupt?)")
    return img


def decode_image(data: bytes, what: str) -> NDArray:
    """PNG/JPEG/TIFF bytes held in memory (a ROS CompressedImage), decoded as a file is in
    :func:`read_frame`: the size read from the header and bounded before decoding. Colour
    stays BGR(A), as OpenCV decodes it.

    Raises:
        InputError: not one of those formats, a damaged header, too large, or undecodable.
    """
    if len(data) > MAX_FRAME_BYTES:
        raise InputError(f"{what} holds {len(data)} bytes; a frame is at most {MAX_FRAME_BYTES}")
    return _read_image("(message data)", what, data)


def read_frame(path: Path, kind: str) -> NDArray:
    """Read one frame: PNG/JPG (colour as RGB; 16-bit PNG depth stays uint16), CSV
    (comma-separated, the BASEPROD ``<id>d.csv``/``<id>t.csv``) or NPY.

    Fails closed: the file must be a regular file of at most ``MAX_FRAME_BYTES`` (a FIFO or
    device is refused without blocking); an NPY header is read first, and object or record
    dtypes, sizes over ``MAX_FRAME_VALUES``/``MAX_FRAME_SIDE`` and truncated data are
    refused before any array is made; an image's size is read from its header before it is
    decoded.

    Raises:
        InputError: missing, unreadable, corrupt, empty, too large or unsupported file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    data = read_bytes(path, f"{kind} file")  # first: a missing file or a folder is said as such
    if suffix not in (".npy", ".csv", *IMAGE_SUFFIXES):
        raise InputError(f"{kind} file {path}: unsupported format {suffix or '(none)'}; use PNG, JPG, CSV or NPY")
    if suffix == ".npy":
        return _read_npy(path, kind, data)
    if suffix == ".csv":
        return _read_csv(path, kind, data)
    img = _read_image(path, f"{kind} image", data)
    if img.ndim == 3:
        if kind != "rgb":
            raise InputError(f"{kind} image {path} has {img.shape[2]} channels; expected one")
        if img.shape[2] not in (3, 4):
            raise InputError(f"RGB image {path} has {img.shape[2]} channels; expected 3")
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    if kind == "rgb":
        raise InputError(f"RGB image {path} has one channel; expected 3")
    return img


def read_mask(path: Path, classes: tuple[TerrainClass, ...]) -> NDArray[np.uint8]:
    """A ground-truth mask: a one-channel PNG of class indices (BASEPROD ``<id>_mask.png``),
    or a colour PNG in the class table's colours (RUGD-style), turned into indices.

    Raises:
        InputError: unreadable (as for :func:`read_frame`), an index beyond the table, or a
            colour not in the table.
    """
    path = Path(path)
    img = _read_image(path, "mask image", read_bytes(path, "mask file"))
    if img.ndim == 2:
        if int(img.max(initial=0)) >= len(classes):
            raise InputError(f"mask {path} holds class {int(img.max())}; the model has {len(classes)} classes")
        return img.astype(np.uint8)
    if img.shape[2] not in (3, 4):
        raise InputError(f"mask {path} has {img.shape[2]} channels; expected 1 (class indices) or 3 (class colours)")
    if img.dtype != np.uint8:
        raise InputError(f"colour mask {path} is {img.dtype}; class colours are 8-bit")
    rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    code = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    table = np.array([(r << 16) | (g << 8) | b for r, g, b in (c.color for c in classes)], np.int32)
    order = np.argsort(table, kind="stable")
    pos = np.clip(np.searchsorted(table[order], code), 0, len(table) - 1)
    found = table[order][pos] == code
    if not found.all():
        bad = rgb[~found][0]
        raise InputError(f"mask {path} has colour {tuple(int(v) for v in bad)} at {int((~found).sum())} pixels,"
                         " which is not in the model's class table")
    return order[pos].astype(np.uint8)


def _present(path: Path) -> bool:
    return path.exists() or path.is_symlink()


@dataclass(frozen=True)
class LabelledSet:
    """``imgs/<id>.png``, ``depths/<id>d.csv``, ``thermals/<id>t.csv``, ``masks/<id>_mask.png``,
    already registered and cropped to the model size."""

    root: Path

    def rgb(self, i: str) -> Path:
        return self.root / "imgs" / f"{i}.png"

    def depth(self, i: str) -> Path:
        return self.root / "depths" / f"{i}d.csv"

    def thermal(self, i: str) -> Path:
        return self.root / "thermals" / f"{i}t.csv"

    def mask(self, i: str) -> Path:
        return self.root / "masks" / f"{i}_mask.png"

    def frames(self, i: str, modalities: Iterable[str] = ("rgb", "depth", "thermal")):
        """(rgb, depth, thermal) of image ``i`` as read from its files; a sensor left out of
        ``modalities``, or whose file is missing, is None.

        Raises:
            InputError: a file is unreadable.
        """
        use = set(modalities)
        rgb = read_frame(self.rgb(i), "rgb")
        # A path that exists but is no regular file (a folder, a FIFO, a dangling link) is
        # read, and so refused, rather than taken for a missing file.
        depth = read_frame(self.depth(i), "depth") if "depth" in use and _present(self.depth(i)) else None
        thermal = read_frame(self.thermal(i), "thermal") if "thermal" in use and _present(self.thermal(i)) else None
        return rgb, depth, thermal

    def missing_folders(self, modalities: Iterable[str]) -> list[str]:
        """The folders (``depths/``, ``thermals/``) of the sensors in ``modalities`` that the
        set does not have."""
        folders = {"depth": "depths", "thermal": "thermals"}
        return [f"{folders[m]}/" for m in ("depth", "thermal")
                if m in set(modalities) and not (self.root / folders[m]).is_dir()]

    def ids(self, split: Path | None = None) -> list[str]:
        """Every image id (sorted), or those listed in ``split`` (one a line; ``#`` comments)."""
        if not self.root.exists():
            raise InputError(f"data folder {self.root} does not exist")
        if not self.root.is_dir():
            raise InputError(f"data folder {self.root} is not a folder")
        if not (self.root / "imgs").is_dir():
            raise InputError(f"{self.root} is not in the labelled BASEPROD layout: no imgs/ folder")
        if split is None:
            ids = sorted(p.stem for p in (self.root / "imgs").glob("*.png"))
        else:
            data = read_bytes(Path(split), "split file", MAX_SPLIT_BYTES)
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise InputError(one_line(f"split file {split} is not text: {exc}")) from None
            ids = [line.split("#")[0].strip() for line in text.splitlines()]
            ids = [i for i in ids if i]
            odd = [i for i in ids if "/" in i or "\\" in i or i.startswith(".") or "\x00" in i]
            if odd:
                raise InputError(one_line(f"split {split} lists {odd[0]!r}, which is not an image id (a file name"
                                          " without folders)", 300))
            missing = [i for i in ids if not self.rgb(i).is_file()]
            if missing:
                raise InputError(f"split {split} lists {len(missing)} ids without an image, e.g. {missing[:3]}")
        if not ids:
            raise InputError(f"no images in {self.root / 'imgs'}" + (f" for split {split}" if split else ""))
        return ids
