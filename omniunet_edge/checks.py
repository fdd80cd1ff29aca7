"""Input checks: every frame and argument is checked here before any stage touches it.

A frame of the wrong type, shape or dtype is refused with :class:`InputError` whose message
says what was expected and what arrived. A frame of the right form whose values are wrong
(NaN/inf, values no sensor of the rig can produce, a stuck constant frame) is not refused:
:func:`sensor_faults` counts it into flags, on the whole sensor frame before registration
and crop, so a fault is flagged even where it falls outside the part the network sees.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import contract
from .errors import InputError
from .flags import FRAME_CONSTANT, FRAME_IMPLAUSIBLE, FRAME_NONFINITE, INVALID, flag

#: Values a working sensor can report. Depth: metres, never negative; the RealSense z16
#: format ends at 65.535 m. Thermal: Celsius; the Optris PI 640i's widest measuring range
#: is -20..900 C, widened here so that only impossible values count.
PLAUSIBLE = {"depth": (0.0, 100.0), "thermal": (-100.0, 1000.0)}
#: Sensors a driver may flag invalid (``invalid=``).
OPTIONAL_SENSORS = ("depth", "thermal")


def describe(x: object) -> str:
    """What arrived, for an error message: shape and dtype of an array, else its type."""
    if isinstance(x, np.ndarray):
        return f"{x.shape} {x.dtype}"
    return type(x).__name__


def check_rgb(rgb: object, size: tuple[int, int]) -> None:
    """An (H, W, 3) uint8 colour frame of ``size``."""
    if rgb is None:
        raise InputError("an RGB frame is required (the network cannot run without it)")
    if not isinstance(rgb, np.ndarray) or rgb.shape != (*size, 3) or rgb.dtype != np.uint8:
        raise InputError(f"RGB frame must be {(*size, 3)} uint8, got {describe(rgb)}")


def check_frame(name: str, frame: object, size: tuple[int, int], floats_only: bool = False) -> None:
    """A one-channel float (or, unless ``floats_only``, uint16) frame of ``size``."""
    kinds = "float" if floats_only else "float or uint16"
    if not isinstance(frame, np.ndarray):
        raise InputError(f"{name} frame must be a {size} {kinds} array, got {describe(frame)}")
    ok_dtype = np.issubdtype(frame.dtype, np.floating) or (not floats_only and frame.dtype == np.uint16)
    if frame.shape != size or not ok_dtype:
        raise InputError(f"{name} frame must be {size} {kinds}, got {describe(frame)}")


def check_deadline(deadline_ms: float | None) -> float | None:
    """A positive number of milliseconds (``math.inf``: none), or None."""
    if deadline_ms is None:
        return None
    if isinstance(deadline_ms, bool) or not isinstance(deadline_ms, (int, float)) or not deadline_ms > 0:
        raise InputError(f"deadline_ms must be a positive number of milliseconds or None, got {deadline_ms!r}")
    return float(deadline_ms)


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
    """Faults of one whole sensor frame (``name`` "depth" in metres or "thermal" in Celsius):
    NaN/inf pixel count, count of finite pixels outside :data:`PLAUSIBLE`, and a constant
    frame. Empty when the frame is healthy; two passes over it in that case."""
    lo_ok, hi_ok = PLAUSIBLE[name]
    with np.errstate(invalid="ignore"):
        lo, hi = frame.min(), frame.max()  # NaN propagates into both
    if np.isfinite(lo) and np.isfinite(hi) and lo_ok <= lo and hi <= hi_ok:
        return {flag(FRAME_CONSTANT, name): 1} if lo == hi else {}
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
    n_out = int(np.count_nonzero((values < lo_ok) | (values > hi_ok)))
    if n_out:
        out[flag(FRAME_IMPLAUSIBLE, name)] = n_out
    if values.min() == values.max():
        out[flag(FRAME_CONSTANT, name)] = 1
    return out


@dataclass(frozen=True)
class TensorInput:
    """A checked, already normalised network input (``Segmenter.segment_tensor``)."""

    image: NDArray[np.float32]  # (1, 5, H, W), C-contiguous
    modalities: NDArray[np.float32]  # (3,)


def check_tensor(image: object, modalities: object, size: tuple[int, int],
                 model_modalities: tuple[str, ...]) -> TensorInput:
    """A (1, 5, H, W) float32 finite image and 3 finite modality weights with RGB > 0;
    ``modalities`` None means every sensor the model has."""
    expect = (1, len(contract.CHANNELS), *size)
    if not isinstance(image, np.ndarray) or image.shape != expect or image.dtype != np.float32:
        raise InputError(f"image must be {expect} float32, got {describe(image)}")
    if not np.all(np.isfinite(image)):
        raise InputError("image holds NaN or inf")
    if modalities is None:
        modalities = np.array([1.0 if m in model_modalities else 0.0 for m in contract.MODALITIES], np.float32)
    try:
        weights = np.asarray(modalities, dtype=np.float32)
    except (TypeError, ValueError):
        raise InputError(f"modalities must be 3 finite weights with RGB > 0, got {describe(modalities)}") from None
    if weights.shape != (len(contract.MODALITIES),) or not np.all(np.isfinite(weights)) or weights[0] <= 0:
        raise InputError(f"modalities must be 3 finite weights with RGB > 0, got {weights!r}")
    return TensorInput(np.ascontiguousarray(image), weights)
