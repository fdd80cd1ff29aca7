"""Camera calibration of the RGB-D + thermal head, and its JSON file format.

The default is the published MaRTA rig (pipeline.md): a RealSense D435i whose RGB is
aligned to depth by the camera (1280x720) and an Optris PI-640i (640x480), with a pure
translation between them, cropped to columns 200..1099 after registration.

A rig file fails closed: every value is checked when a :class:`Calibration` is built, from
a file (:meth:`Calibration.load`), a dict (:meth:`Calibration.from_dict`) or in code, and
anything outside the rules below raises a one-line :class:`CalibrationError` naming the
field. The rules:

* **Types.** Focal lengths, principal points, rotation and translation entries are numbers
  (int or float, never bool or a string); image sizes and crop columns are integers (a float
  such as ``28.9`` or even ``28.0`` is refused, never truncated).
* **Bounds.** Every number is finite. Focal lengths ``FOCAL_PX`` (1..1e5 px); principal
  point within ``PRINCIPAL_MARGIN`` image sizes of the image (``-W <= cx <= 2W``,
  ``-H <= cy <= 2H``); image sizes ``IMAGE_SIZE`` (1..16384 px a side);
  ``|translation| <= MAX_TRANSLATION_M`` (10 m); crop ``0 <= start < end <= depth width``.
* **Rotation.** 3x3, orthonormal within ``ROTATION_TOLERANCE`` (``R R^T = I``) and a proper
  rotation (``det R = +1``): a reflection would register thermal mirrored.
* **File.** A JSON object with exactly the fields :meth:`Calibration.to_dict` writes
  (``rotation`` may be left out: identity); an unknown or repeated field is refused, as is
  an unknown field of ``depth``/``thermal``. The path must name a regular file (a FIFO,
  device or directory is refused before anything is read) of at most ``MAX_FILE_BYTES``.

Over 300 lines because the rig's file format, its physical bounds and their validation
belong together: one owner for what a valid rig is.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .errors import CalibrationError, one_line
from .files import FileRefused, read_regular, write_atomic

#: Focal lengths, in pixels: a 1 px focal length is already a > 170 degree lens on any sensor.
FOCAL_PX = (1.0, 1e5)
#: Image sizes, pixels a side.
IMAGE_SIZE = (1, 16384)
#: The principal point may lie this many image sizes outside the image (generous on purpose).
PRINCIPAL_MARGIN = 1.0
#: The two cameras of one rig are at most this far apart, in metres.
MAX_TRANSLATION_M = 10.0
#: ``|R R^T - I|`` per entry.
ROTATION_TOLERANCE = 1e-6
#: A rig file is a few hundred bytes; anything larger than this is not one.
MAX_FILE_BYTES = 1 << 20

INTRINSIC_FIELDS = ("fx", "fy", "cx", "cy", "width", "height")
FILE_FIELDS = ("depth", "thermal", "rotation", "translation_m", "crop_columns")


def _is_number(v: object) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and type(v).__name__ != "bool_"


def _is_integer(v: object) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool) and type(v).__name__ != "bool_"


def _show(v: object, limit: int = 60) -> str:
    """A short repr of a value for a message."""
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _number(name: str, v: object) -> float:
    """``v`` as a finite float, or a CalibrationError naming ``name``."""
    if not _is_number(v):
        raise CalibrationError(one_line(f"{name} must be a finite number, got {_show(v)} ({type(v).__name__})"))
    try:
        f = float(v)
    except (OverflowError, ValueError):  # an int too large for a float
        f = math.inf
    if not math.isfinite(f):
        raise CalibrationError(one_line(f"{name} must be a finite number, got {_show(v)}"))
    return f


def _integer(name: str, v: object, what: str) -> int:
    if not _is_integer(v):
        raise CalibrationError(one_line(f"{name} must be an integer ({what}), got {_show(v)} ({type(v).__name__})"))
    return int(v)


def _sequence(v: object) -> bool:
    return isinstance(v, Sequence) and not isinstance(v, (str, bytes)) or hasattr(v, "__array__")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one camera, in pixels, and its image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def validate(self, name: str) -> Intrinsics:
        """This camera with its values as plain floats and ints, checked against the module's
        rules; ``name`` ("depth", "thermal") prefixes the field in the message.

        Raises:
            CalibrationError: a value of the wrong type or outside its bounds.
        """
        vals = {k: _number(f"{name}.{k}", getattr(self, k)) for k in ("fx", "fy", "cx", "cy")}
        lo, hi = FOCAL_PX
        for k in ("fx", "fy"):
            if not lo <= vals[k] <= hi:
                raise CalibrationError(
                    f"{name} focal lengths must be positive and within {lo:g}..{hi:g} px, got {name}.{k}={_show(getattr(self, k))}")
        smin, smax = IMAGE_SIZE
        sizes = {}
        for k in ("width", "height"):
            v = getattr(self, k)
            if not _is_integer(v) or not smin <= v <= smax:
                raise CalibrationError(one_line(
                    f"{name} size must be positive integers within {smin}..{smax} px, got {name}.{k}={_show(v)}"))
            sizes[k] = int(v)
        for k, size in (("cx", sizes["width"]), ("cy", sizes["height"])):
            m = PRINCIPAL_MARGIN * size
            if not -m <= vals[k] <= size + m:
                raise CalibrationError(
                    f"{name}.{k} must lie within {-m:g}..{size + m:g} px (the image, {size} px, give or take"
                    f" {PRINCIPAL_MARGIN:g} image), got {_show(getattr(self, k))}")
        return Intrinsics(**vals, **sizes)


IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@dataclass(frozen=True)
class Calibration:
    """Depth (= aligned RGB) and thermal cameras, thermal-from-depth extrinsics, and the crop.

    A point ``p`` in the depth camera frame (metres) is ``R @ p + t`` in the thermal frame.
    After registration every stream is cropped to ``frame[:, crop[0]:crop[1]]``.

    Built from anything, it checks and normalises its values (plain floats and ints,
    tuples), see the module's rules.

    Raises:
        CalibrationError: a value breaks a rule; the message names the field.
    """

    depth: Intrinsics = field(default_factory=lambda: Intrinsics(912.04, 910.34, 660.71, 369.75, 1280, 720))
    thermal: Intrinsics = field(default_factory=lambda: Intrinsics(555.0, 560.0, 315.0, 240.0, 640, 480))
    rotation: tuple[tuple[float, float, float], ...] = IDENTITY
    translation: tuple[float, float, float] = (-0.029, -0.0472, 0.0180)
    crop: tuple[int, int] = (200, 1100)

    def __post_init__(self) -> None:
        for name in ("depth", "thermal"):
            cam = getattr(self, name)
            if not isinstance(cam, Intrinsics):
                raise CalibrationError(f"{name} must be an Intrinsics, got {type(cam).__name__}")
            object.__setattr__(self, name, cam.validate(name))
        object.__setattr__(self, "rotation", _rotation(self.rotation))
        object.__setattr__(self, "translation", _translation(self.translation))
        crop = self.crop
        if not _sequence(crop) or len(crop) != 2:
            raise CalibrationError(one_line(f"crop columns (crop_columns) must be 2 integers (start, end), got {_show(crop)}"))
        c0, c1 = (_integer(f"crop_columns[{i}]", v, "a pixel column") for i, v in enumerate(crop))
        if not (0 <= c0 < c1 <= self.depth.width):
            raise CalibrationError(f"crop columns must satisfy 0 <= start < end <= {self.depth.width}"
                                   f" (the depth width), got ({c0}, {c1})")
        object.__setattr__(self, "crop", (c0, c1))

    @property
    def output_size(self) -> tuple[int, int]:
        """(H, W) of the registered, cropped frames: the model's input size."""
        return self.depth.height, self.crop[1] - self.crop[0]

    @property
    def has_rotation(self) -> bool:
        return self.rotation != IDENTITY

    def to_dict(self) -> dict:
        return {
            "depth": asdict(self.depth),
            "thermal": asdict(self.thermal),
            "rotation": [list(row) for row in self.rotation],
            "translation_m": list(self.translation),
            "crop_columns": list(self.crop),
        }

    @classmethod
    def from_dict(cls, d: Mapping) -> Calibration:
        """A calibration from the JSON object :meth:`to_dict` writes, checked strictly.

        Raises:
            CalibrationError: a missing, unknown or mistyped field ("malformed calibration:
                ..."), or a value outside its bounds.
        """
        try:
            return _from_dict(cls, d)
        except _Malformed as exc:
            raise CalibrationError(f"malformed calibration: {exc}") from None

    def save(self, path: str | Path) -> None:
        """Write the calibration as JSON (atomically: a temporary file renamed over ``path``).

        Raises:
            CalibrationError: the file cannot be written there.
        """
        try:
            write_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")
        except FileRefused as exc:
            raise CalibrationError(one_line(f"calibration {path} {exc.reason}")) from None

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration JSON file written by :meth:`save` (or by hand).

        Raises:
            CalibrationError: not a regular file, larger than ``MAX_FILE_BYTES``,
                unreadable, not JSON, or values that break the module's rules.
        """
        text = _read_text(Path(path))
        try:
            d = json.loads(text, object_pairs_hook=_unique_keys)
        except _Malformed as exc:
            raise CalibrationError(one_line(f"malformed calibration {path}: {exc}")) from None
        except (ValueError, RecursionError) as exc:
            raise CalibrationError(one_line(f"cannot read calibration {path}: {type(exc).__name__}: {exc}")) from None
        if not isinstance(d, dict):
            raise CalibrationError(f"calibration {path} must hold a JSON object, got {type(d).__name__}")
        try:
            return _from_dict(cls, d)
        except _Malformed as exc:
            raise CalibrationError(one_line(f"malformed calibration {path}: {exc}")) from None
        except CalibrationError as exc:
            raise CalibrationError(one_line(f"calibration {path}: {exc}")) from None


class _Malformed(Exception):
    """A field missing, unknown, repeated or of the wrong kind (not raised to callers)."""


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise _Malformed(f"field {_show(k)} appears twice")
        out[k] = v
    return out


def _read_text(path: Path) -> str:
    """The text of a regular file of at most MAX_FILE_BYTES, without blocking on a FIFO or
    reading a device (:func:`omniunet_edge.files.read_regular`)."""
    try:
        data = read_regular(path, MAX_FILE_BYTES, allow_empty=True)
        return data.decode("utf-8")
    except FileRefused as exc:
        raise CalibrationError(one_line(f"cannot read calibration {path}: it {exc.reason}")) from None
    except UnicodeDecodeError as exc:
        raise CalibrationError(one_line(f"cannot read calibration {path}: {exc}")) from None


def _from_dict(cls, d: object) -> Calibration:
    if not isinstance(d, Mapping):
        raise _Malformed(f"a calibration is a JSON object, got {type(d).__name__}")
    unknown = [k for k in d if k not in FILE_FIELDS]
    if unknown:
        raise _Malformed(one_line(f"unknown field {_show(unknown[0])} (a rig file has {', '.join(FILE_FIELDS)})"))
    for k in ("depth", "thermal", "translation_m", "crop_columns"):
        if k not in d:
            raise _Malformed(f"missing field {k!r}")
    cams = {}
    for name in ("depth", "thermal"):
        cam = d[name]
        if not isinstance(cam, Mapping):
            raise _Malformed(one_line(f"{name} must be an object with {', '.join(INTRINSIC_FIELDS)},"
                                      f" got {type(cam).__name__}"))
        for k in INTRINSIC_FIELDS:
            if k not in cam:
                raise _Malformed(f"missing field {k!r} in {name}")
        extra = [k for k in cam if k not in INTRINSIC_FIELDS]
        if extra:
            raise _Malformed(one_line(f"unknown field {_show(extra[0])} in {name} (it has {', '.join(INTRINSIC_FIELDS)})"))
        cams[name] = Intrinsics(**{k: cam[k] for k in INTRINSIC_FIELDS})
    rotation = d.get("rotation", IDENTITY)
    if not isinstance(rotation, (list, tuple)) or len(rotation) != 3 or any(
            not isinstance(row, (list, tuple)) or len(row) != 3 for row in rotation):
        raise _Malformed(one_line(f"rotation must be a 3x3 list of lists, got {_show(rotation)}"))
    for k, n in (("translation_m", 3), ("crop_columns", 2)):
        if not isinstance(d[k], (list, tuple)) or len(d[k]) != n:
            raise _Malformed(one_line(f"{k} must be a list of {n} {'numbers' if n == 3 else 'integers'},"
                                      f" got {_show(d[k])}"))
    return cls(depth=cams["depth"], thermal=cams["thermal"], rotation=rotation,
               translation=d["translation_m"], crop=d["crop_columns"])


def _rotation(r: object) -> tuple[tuple[float, float, float], ...]:
    if not _sequence(r) or len(r) != 3 or any(not _sequence(row) or len(row) != 3 for row in r):
        raise CalibrationError(one_line(f"rotation must be 3x3, got {_show(r)}"))
    m = tuple(tuple(_number(f"rotation[{i}][{j}]", r[i][j]) for j in range(3)) for i in range(3))
    # Orthonormal within the tolerance: R R^T = I.
    for i in range(3):
        for j in range(3):
            dot = sum(m[i][k] * m[j][k] for k in range(3))
            if abs(dot - (1.0 if i == j else 0.0)) > ROTATION_TOLERANCE:
                raise CalibrationError(f"rotation is not orthonormal (row {i} . row {j} = {dot:.6g};"
                                       f" tolerance {ROTATION_TOLERANCE:g})")
    det = (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
           - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
           + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))
    if det < 0:
        raise CalibrationError(f"rotation is a reflection (det = {det:.6g}); a rig rotation has det +1")
    return m


def _translation(t: object) -> tuple[float, float, float]:
    if not _sequence(t) or len(t) != 3:
        raise CalibrationError(one_line(f"translation (translation_m) must be 3 finite numbers (metres), got {_show(t)}"))
    vals = []
    for i, v in enumerate(t):
        try:
            vals.append(_number(f"translation[{i}]", v))
        except CalibrationError:
            raise CalibrationError(one_line(f"translation must be 3 finite numbers (metres), got"
                                            f" translation_m[{i}] = {_show(v)}")) from None
    if math.hypot(*vals) > MAX_TRANSLATION_M:
        raise CalibrationError(f"translation must be at most {MAX_TRANSLATION_M:g} m long (the cameras of one rig),"
                               f" got {tuple(vals)!r}")
    return tuple(vals)  # type: ignore[return-value]


MARTA = Calibration()
