"""Input checks: every frame, argument and setting is checked here before any stage
touches it, and the network's own output before anyone uses it.

A frame of the wrong type, shape or dtype is refused with :class:`InputError` whose message
says what was expected and what arrived. A frame of the right form whose values are wrong
(NaN/inf, values no sensor of the rig can produce, a stuck constant frame, statistics of
another unit) is not refused: :func:`sensor_faults` counts it into flags, on the whole sensor
frame before registration and crop, so a fault is flagged even where it falls outside the
part the network sees.

What counts as a frame (:func:`check_rgb`, :func:`check_frame`): a :class:`numpy.ndarray`
or a subclass of one. Subclasses are converted to plain arrays here, so no later stage sees
``np.matrix`` arithmetic or a mask: a ``numpy.ma`` masked depth or thermal pixel counts as
missing, exactly as NaN does (counted in ``{m}_frame_nonfinite_pixels``, then in
``{m}_nonfinite_pixels`` and left out of min-max; a fully masked frame is an all-missing one,
so its modality is switched off). A masked RGB pixel is refused: the network has no
"missing colour", and a guessed fill would be a silently wrong input. Array-likes that are
not arrays (lists, tuples, memoryviews, other libraries' tensors) are refused: converting
them would guess at their dtype and memory layout. Frames of any byte order are accepted and
converted to native order (the same values, so the same map bit for bit).

Unit heuristics (:func:`unit_faults`; they flag, they never change the frame). A frame's
statistics can say it came in another unit than the API's (Celsius, metres):

* ``thermal_likely_kelvin``: among the finite pixels that are not exactly 0 (the registered
  layout's out-of-view value), the median is within :data:`KELVIN_MEDIAN` (200..400) and at
  most 1 % are <= :data:`KELVIN_FLOOR` (150): a scene that warm in Celsius (half of it at
  200..400 C) is not terrain, while 200..400 K is every planetary surface from Mars at night
  to a hot desert. Kelvin frames pass the plausibility range (-100..1000 C), and clamped to
  the published [0, 50] C they saturate, so that without the flag the thermal channel
  silently becomes the depth-hole mask.
* ``depth_likely_millimetres``: the median of the valid (finite, > 0) depth, in metres after
  ``depth_scale``, exceeds :data:`MILLIMETRE_MEDIAN` (100 m): the RealSense range ends at
  65.535 m, so most of a frame beyond 100 m is a frame in millimetres.

Both only run when the frame's maximum could satisfy them (>= 200 for thermal, > 100 m for
depth), so a normal frame pays nothing for them.

One fault, one flag (:func:`sensor_faults`, :func:`switched_off`). A whole-frame fault gives
one flag, named for the sensor whose frame has it; what follows from it is not flagged again
under another name. Three faults make a whole frame unusable, and for them the sensor is
switched off before registration (:func:`switched_off`), the same way for depth and thermal:

* every pixel missing (``{m}_frame_nonfinite_pixels`` equal to the frame's pixel count);
* a constant frame (``{m}_frame_constant``: a stuck sensor, or depth all holes), whose
  values are no scene: thermal registered onto it would be a fiction too;
* a unit fault (``thermal_likely_kelvin``, ``depth_likely_millimetres``). Decided once for
  both sensors: switched off, not kept. Kept, either frame clamps to a saturated channel
  (Kelvin thermal to 50 C wherever it is in view, so the channel becomes the out-of-view
  mask; millimetre depth to 10 m except its holes, so it becomes the hole mask or, without
  holes, a constant), which is no information that looks like some; the network is trained
  with a sensor missing, which is the published fallback. The frame is never rescaled (the
  flag's guess may be wrong). A millimetre frame's values above :data:`PLAUSIBLE` are that
  one fault, so no ``depth_frame_implausible_pixels`` comes with the unit flag.

A sensor switched off this way carries that one flag: no ``{m}_absent`` (it arrived), no
``{m}_constant`` or ``{m}_nonfinite_pixels`` from the crop. Thermal is registered through
depth, so a depth frame switched off (or absent) leaves thermal unregistrable: flagged
``thermal_unregistrable_without_depth`` (thermal's own state, the one flag it gets), never
``thermal_constant``, which would blame the thermal camera.

Long because it is every check of every input in one place (forms, settings,
whole-frame faults, unit heuristics, the output contract), so no stage trusts what it gets.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import contract
from .errors import InputError
from .flags import (
    DEPTH_LIKELY_MILLIMETRES,
    FRAME_CONSTANT,
    FRAME_IMPLAUSIBLE,
    FRAME_NONFINITE,
    INVALID,
    THERMAL_LIKELY_KELVIN,
    flag,
)

#: Values a working sensor can report. Depth: metres, never negative; the RealSense z16
#: format ends at 65.535 m. Thermal: Celsius; the Optris PI 640i's widest measuring range
#: is -20..900 C, widened here so that only impossible values count.
PLAUSIBLE = {"depth": (0.0, 100.0), "thermal": (-100.0, 1000.0)}
#: Sensors a driver may flag invalid (``invalid=``).
OPTIONAL_SENSORS = ("depth", "thermal")
#: Thermal frame likely in Kelvin: median of the finite non-zero pixels in this range ...
KELVIN_MEDIAN = (200.0, 400.0)
#: ... and at most KELVIN_LOW_FRACTION of them at or below this (the "minimum", robust to a
#: few dead pixels).
KELVIN_FLOOR = 150.0
KELVIN_LOW_FRACTION = 0.01
#: Depth frame likely in millimetres: median of the valid (finite, > 0) depth above this, metres.
MILLIMETRE_MEDIAN = 100.0
#: Most CPU intra-op threads a Segmenter may ask for.
MAX_THREADS = 1024


def describe(x: object) -> str:
    """What arrived, for an error message: shape and dtype of an array (and its class where
    it is a subclass), else its type."""
    if isinstance(x, np.ndarray):
        kind = "" if type(x) is np.ndarray else f" {type(x).__name__}"
        return f"{x.shape} {x.dtype}{kind}"
    return type(x).__name__


def _native(x: np.ndarray) -> np.ndarray:
    """The same values in native byte order (a copy only where the order differs)."""
    return x if x.dtype.isnative else x.astype(x.dtype.newbyteorder("="))


def _plain(x: np.ndarray) -> tuple[np.ndarray, NDArray[np.bool_] | None]:
    """A plain native ndarray with the values of ``x``, and its mask where ``x`` is a masked
    array with at least one masked element (else None)."""
    mask = None
    if isinstance(x, np.ma.MaskedArray):
        m = np.ma.getmask(x)
        if m is not np.ma.nomask and m.any():
            mask = np.asarray(m, dtype=bool)
        x = np.ma.getdata(x)
    if type(x) is not np.ndarray:
        x = np.asarray(x).view(np.ndarray)
    return _native(x), mask


def check_rgb(rgb: object, size: tuple[int, int]) -> NDArray[np.uint8]:
    """An (H, W, 3) uint8 colour frame of ``size``, as a plain ndarray. A masked array is
    accepted only when nothing in it is masked."""
    if rgb is None:
        raise InputError("an RGB frame is required (the network cannot run without it)")
    if not isinstance(rgb, np.ndarray) or rgb.shape != (*size, 3) or rgb.dtype != np.uint8:
        raise InputError(f"RGB frame must be {(*size, 3)} uint8, got {describe(rgb)}")
    plain, mask = _plain(rgb)
    if mask is not None:
        raise InputError(
            f"RGB frame is a masked array with {int(np.count_nonzero(mask))} masked values: the network has no"
            " missing-colour value; fill them (rgb.filled(...)) or pass a plain array"
        )
    return plain


#: Thermal images in a 16-bit encoding: Celsius = raw * scale + offset. The default is the
#: Optris libirimager 16-bit format, T = (raw - 1000) / 10; check your driver's. The runtime
#: takes Celsius floats only; the ROS wing and the bag replay convert with this.
OPTRIS_16BIT = (0.1, -100.0)


def check_frame(
    name: str, frame: object, size: tuple[int, int], floats_only: bool = False
) -> tuple[NDArray, NDArray[np.bool_] | None]:
    """A one-channel float (or, unless ``floats_only``, uint16 of either byte order) frame of
    ``size``: (plain native ndarray, mask of its masked pixels or None)."""
    kinds = "float" if floats_only else "float or uint16"
    if not isinstance(frame, np.ndarray):
        raise InputError(f"{name} frame must be a {size} {kinds} array, got {describe(frame)}")
    dt = frame.dtype
    ok_dtype = dt.kind == "f" or (not floats_only and dt.kind == "u" and dt.itemsize == 2)
    if frame.shape != size or not ok_dtype:
        hint = ""
        if floats_only and dt.kind in "ui":  # a raw camera image where Celsius was expected
            scale, offset = OPTRIS_16BIT
            hint = (f"; it holds Celsius: convert a raw integer image first (Optris 16-bit: raw * {scale:g}"
                    f" {'-' if offset < 0 else '+'} {abs(offset):g}; check your driver's)")
        raise InputError(f"{name} frame must be {size} {kinds}, got {describe(frame)}{hint}")
    return _plain(frame)


def with_missing(frame: NDArray, mask: NDArray[np.bool_] | None) -> NDArray:
    """``frame`` with its masked pixels NaN (a new float array), or ``frame`` itself where
    nothing is masked. ``frame`` must be float."""
    return frame if mask is None else np.where(mask, np.nan, frame)


def _is_number(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def check_deadline(deadline_ms: float | None) -> float | None:
    """A positive number of milliseconds (``math.inf``: none), or None."""
    if deadline_ms is None:
        return None
    if not _is_number(deadline_ms) or not deadline_ms > 0:
        raise InputError(f"deadline_ms must be a positive number of milliseconds or None, got {deadline_ms!r}")
    return float(deadline_ms)


# -- settings (Segmenter and ModelSession constructors) ------------------------------------


def check_positive_number(name: str, value: object) -> float:
    """A finite number > 0 (not a bool or a string)."""
    if not _is_number(value) or not (math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def check_count(name: str, value: object, *, minimum: int = 1, maximum: int | None = None,
                optional: bool = False) -> int | None:
    """An integer >= ``minimum`` (at most ``maximum``); None where ``optional``."""
    if value is None and optional:
        return None
    ok = isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
    if not ok or value < minimum or (maximum is not None and value > maximum):
        bound = f"{minimum}..{maximum}" if maximum is not None else f">= {minimum}"
        none = " or None" if optional else ""
        raise InputError(f"{name} must be an integer {bound}{none}, got {value!r}")
    return int(value)


def check_flag(name: str, value: object) -> bool:
    """A bool (True/False, numpy's too); not a string or a number."""
    if not isinstance(value, (bool, np.bool_)):
        raise InputError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_choice(name: str, value: object, choices: Collection[str]) -> str:
    """One of ``choices`` (strings)."""
    if not isinstance(value, str) or value not in choices:
        raise InputError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def check_instance(name: str, value: object, cls: type, optional: bool = True):
    """An instance of ``cls`` (or None where ``optional``)."""
    if (value is None and optional) or isinstance(value, cls):
        return value
    raise InputError(f"{name} must be a {cls.__name__}{' or None' if optional else ''}, got {type(value).__name__}")


def drop_invalid(depth, thermal, invalid: Collection[str] | str | None):
    """Drop the frames the driver flagged invalid: (depth, thermal, flags)."""
    if invalid is None:
        invalid = ()
    elif isinstance(invalid, str):
        invalid = (invalid,)
    try:
        invalid = set(invalid)
    except TypeError:
        raise InputError(f"invalid= must be a collection of sensor names, got {type(invalid).__name__}") from None
    unknown = invalid - set(OPTIONAL_SENSORS)
    if unknown:
        raise InputError(f"invalid= names sensors 'depth' or 'thermal', got {sorted(map(repr, unknown))}")
    out: dict[str, int] = {}
    if "depth" in invalid and depth is not None:
        depth, out[flag(INVALID, "depth")] = None, 1
    if "thermal" in invalid and thermal is not None:
        thermal, out[flag(INVALID, "thermal")] = None, 1
    return depth, thermal, out


def sensor_faults(name: str, frame: NDArray) -> dict[str, int]:
    """Faults of one whole sensor frame (``name`` "depth" in metres or "thermal" in Celsius;
    masked pixels already NaN): NaN/inf pixel count, count of finite pixels outside
    :data:`PLAUSIBLE`, a constant frame, and the unit heuristics (:func:`unit_faults`), one
    flag per fault: an all-missing frame gives its NaN/inf count alone, a unit fault no
    out-of-range count beside it. Empty when the frame is healthy; two passes over it in that
    case (a third, and a median, only when its maximum could be another unit's)."""
    lo_ok, hi_ok = PLAUSIBLE[name]
    with np.errstate(invalid="ignore"):
        lo, hi = frame.min(), frame.max()  # NaN propagates into both
    if np.isfinite(lo) and np.isfinite(hi) and lo_ok <= lo and hi <= hi_ok:
        if lo == hi:
            return {flag(FRAME_CONSTANT, name): 1}
        return unit_faults(name, frame, float(hi))
    out: dict[str, int] = {}
    finite = np.isfinite(frame)
    n_bad = int(frame.size - np.count_nonzero(finite))
    if n_bad:
        out[flag(FRAME_NONFINITE, name)] = n_bad
        if n_bad == frame.size:
            return out
        values = frame[finite]
    else:
        values = frame
    vmin, vmax = values.min(), values.max()
    if vmin == vmax:
        out[flag(FRAME_CONSTANT, name)] = 1
        return out
    unit = unit_faults(name, values, float(vmax))
    if unit:  # its out-of-range values are the unit fault, not a second one
        out.update(unit)
        return out
    n_out = int(np.count_nonzero((values < lo_ok) | (values > hi_ok)))
    if n_out:
        out[flag(FRAME_IMPLAUSIBLE, name)] = n_out
    return out


#: The unit fault each sensor can have (:func:`unit_faults`).
UNIT_FAULTS = {"thermal": THERMAL_LIKELY_KELVIN, "depth": DEPTH_LIKELY_MILLIMETRES}


def switched_off(name: str, faults: dict[str, int], n_pixels: int) -> str | None:
    """The flag of ``faults`` (:func:`sensor_faults` of one whole frame of ``n_pixels``)
    that makes the frame unusable, so that the sensor is switched off before registration
    (module docstring, "One fault, one flag"): a unit fault, a constant frame, or every pixel
    missing; None when the frame is used."""
    for unusable in (UNIT_FAULTS[name], flag(FRAME_CONSTANT, name)):
        if unusable in faults:
            return unusable
    missing = flag(FRAME_NONFINITE, name)
    return missing if faults.get(missing, 0) >= n_pixels else None


def unit_faults(name: str, values: NDArray, hi: float) -> dict[str, int]:
    """The unit heuristics of the module docstring on the finite ``values`` of one frame
    (``hi``: their maximum): ``{thermal_likely_kelvin: 1}``, ``{depth_likely_millimetres: 1}``
    or empty. Costs nothing unless ``hi`` could satisfy them."""
    if name == "thermal" and hi >= KELVIN_MEDIAN[0]:
        v = values[values != 0]  # 0: out of view in the registered layout
        if v.size and KELVIN_MEDIAN[0] <= float(np.median(v)) <= KELVIN_MEDIAN[1] \
                and np.count_nonzero(v <= KELVIN_FLOOR) <= KELVIN_LOW_FRACTION * v.size:
            return {THERMAL_LIKELY_KELVIN: 1}
    elif name == "depth" and hi > MILLIMETRE_MEDIAN:
        v = values[values > 0]  # 0: no depth (RealSense holes)
        if v.size and float(np.median(v)) > MILLIMETRE_MEDIAN:
            return {DEPTH_LIKELY_MILLIMETRES: 1}
    return {}


@dataclass(frozen=True)
class TensorInput:
    """A checked, already normalised network input (``Segmenter.segment_tensor``)."""

    image: NDArray[np.float32]  # (1, 5, H, W), C-contiguous
    modalities: NDArray[np.float32]  # (3,)


def check_tensor(image: object, modalities: object, size: tuple[int, int],
                 model_modalities: tuple[str, ...]) -> TensorInput:
    """A (1, 5, H, W) float32 image (any byte order; a masked array only with nothing masked)
    with every value in the contract's normalised range [0, 1], and 3 modality weights in
    [0, 1] with RGB > 0 (the published code uses 0 and 1: a sensor's tokens off or on);
    ``modalities`` None means every sensor the model has.

    Values outside [0, 1] are refused: no normalised frame has them, and the network's output
    on them is undefined (3e38 gives NaN confidence everywhere)."""
    expect = (1, len(contract.CHANNELS), *size)
    if (not isinstance(image, np.ndarray) or image.shape != expect
            or image.dtype.kind != "f" or image.dtype.itemsize != 4):
        raise InputError(f"image must be {expect} float32, got {describe(image)}")
    image, mask = _plain(image)
    if mask is not None:
        raise InputError(f"image is a masked array with {int(np.count_nonzero(mask))} masked values;"
                         " the network has no missing value: pass a plain array")
    lo, hi = image.min(), image.max()  # NaN propagates into both
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError("image holds NaN or inf")
    if lo < 0 or hi > 1:
        raise InputError(f"image values must be in [0, 1] (the contract's normalised range), got [{lo:.6g}, {hi:.6g}]")
    if modalities is None:
        modalities = np.array([1.0 if m in model_modalities else 0.0 for m in contract.MODALITIES], np.float32)
    want = "modalities must be 3 weights in [0, 1] with RGB > 0 (1: sensor on, 0: off)"
    if isinstance(modalities, (str, bytes)) or (isinstance(modalities, np.ndarray) and modalities.dtype.kind not in "biuf"):
        raise InputError(f"{want}, got {describe(modalities)}")
    # The shape before any copy: a broadcast view of 2^44 elements is a few bytes until copied.
    if isinstance(modalities, np.ndarray) and modalities.shape != (len(contract.MODALITIES),):
        raise InputError(f"{want}, got {describe(modalities)}")
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            weights = np.array(np.ma.getdata(modalities), dtype=np.float32)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{want}, got {describe(modalities)}") from None
    if (weights.shape != (len(contract.MODALITIES),) or not np.all(np.isfinite(weights))
            or not (weights[0] > 0 and np.all((weights >= 0) & (weights <= 1)))):
        raise InputError(f"{want}, got {np.array2string(weights, separator=', ')}")
    return TensorInput(np.ascontiguousarray(image), weights)


# -- the network's output -------------------------------------------------------------------


@dataclass(frozen=True)
class OutputFault:
    """What was wrong with one output of the network: the bad pixel count and why."""

    pixels: int
    reason: str


def output_fault(labels: object, confidence: object, n_classes: int, shape: tuple[int, ...]) -> OutputFault | None:
    """Check the network's ``labels`` and ``confidence`` against the contract: arrays of
    ``shape``, uint8 labels below ``n_classes``, float32 confidence finite and in [0, 1].
    None when they hold; else the number of bad pixels (every pixel for a wrong shape or
    dtype) and a one-line reason.

    The good case costs three reductions (labels max, confidence min and max; NaN propagates
    into both) and no temporaries; only a bad output is looked at pixel by pixel."""
    n_pixels = math.prod(shape[-2:])
    for what, x, dtype in (("labels", labels, np.uint8), ("confidence", confidence, np.float32)):
        if not isinstance(x, np.ndarray) or x.shape != tuple(shape) or x.dtype != dtype:
            return OutputFault(n_pixels, f"{what} output is {describe(x)}, the contract says {tuple(shape)} {np.dtype(dtype)}")
    top = int(labels.max())
    lo, hi = confidence.min(), confidence.max()
    if top < n_classes and lo >= 0 and hi <= 1:  # NaN fails both comparisons
        return None
    bad = labels >= n_classes
    reasons = []
    if top >= n_classes:
        reasons.append(f"{int(np.count_nonzero(bad))} labels >= the class count {n_classes} (up to {top})")
    with np.errstate(invalid="ignore"):
        bad_conf = ~((confidence >= 0) & (confidence <= 1))
    if bad_conf.any():
        n_nan = int(np.count_nonzero(np.isnan(confidence)))
        n_inf = int(np.count_nonzero(np.isinf(confidence)))
        n_range = int(np.count_nonzero(bad_conf)) - n_nan - n_inf
        parts = [f"{n} {what}" for n, what in ((n_nan, "NaN"), (n_inf, "inf"), (n_range, "outside [0, 1]")) if n]
        reasons.append("confidence " + ", ".join(parts))
        bad |= bad_conf
    return OutputFault(int(np.count_nonzero(bad)), "; ".join(reasons))
