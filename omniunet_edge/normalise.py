"""Registered frames -> the network's (1, 5, H, W) input, exactly as published, made safe.

Published (pipeline.md): RGB uint8 / 255 in R, G, B order; depth clamped to [0, 10] m and
thermal to [0, 50] C, each then min-max scaled over the whole image. Where the published
code divides by zero (a constant image) or propagates NaN, this module instead:

* counts NaN/inf (and ``numpy.ma`` masked) pixels as missing, leaves them out of min and
  max, and gives them 0;
* turns a constant or all-missing depth/thermal image into a zero channel and switches that
  modality off;

and says so in the flags. A frame without NaN/inf and not constant is normalised exactly as
published (float64 arithmetic, one rounding to float32 at the end).

Whole-sensor-frame faults, before registration and crop, are :mod:`checks`' part.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .contract import MODALITIES, Normalisation
from .flags import ABSENT, CONSTANT, NONFINITE, RGB_CONSTANT, UNUSED_BY_MODEL, flag


@dataclass
class Normalised:
    """The network's inputs and what had to be done to make them."""

    image: NDArray[np.float32]  # (1, 5, H, W)
    modalities: NDArray[np.float32]  # (3,)
    flags: dict[str, int] = field(default_factory=dict)

    @property
    def used(self) -> tuple[str, ...]:
        return tuple(m for m, w in zip(MODALITIES, self.modalities) if w > 0)


def minmax_channel(
    frame: NDArray, clamp: tuple[float, float], name: str, flags: dict[str, int]
) -> NDArray[np.float32] | None:
    """Clamp, then min-max over the finite pixels. None when nothing is left to scale
    (constant or all missing); NaN/inf pixels become 0 and are counted in ``flags``. A
    ``numpy.ma`` masked pixel counts as NaN (the Segmenter's checks have already turned masks
    into NaN; this covers direct callers); other ndarray subclasses are read as plain arrays."""
    if isinstance(frame, np.ma.MaskedArray):
        frame = frame.astype(np.float64).filled(np.nan)
    x = np.asarray(frame).astype(np.float64, copy=False)
    finite = np.isfinite(x)
    n_bad = int(x.size - np.count_nonzero(finite))
    if n_bad:
        flags[flag(NONFINITE, name)] = n_bad
        x = np.where(finite, x, clamp[0])
    x = np.clip(x, clamp[0], clamp[1])
    if n_bad == x.size:
        return None
    lo = float(x[finite].min()) if n_bad else float(x.min())
    hi = float(x[finite].max()) if n_bad else float(x.max())
    if hi == lo:
        flags[flag(CONSTANT, name)] = 1
        return None
    out = (x - lo) / (hi - lo)
    if n_bad:
        out[~finite] = 0.0
    return out.astype(np.float32)


def normalise(
    rgb: NDArray[np.uint8],
    depth_m: NDArray | None,
    thermal_c: NDArray | None,
    *,
    model_modalities: tuple[str, ...] = MODALITIES,
    norm: Normalisation | None = None,
    bgr: bool = False,
) -> Normalised:
    """Registered, cropped frames -> network input.

    Args:
        rgb: (H, W, 3) uint8, RGB (BGR with ``bgr=True``).
        depth_m: (H, W) float depth in metres, or None when the sensor is missing.
        thermal_c: (H, W) float temperature in Celsius, or None when missing.
        model_modalities: sensors the model has tokenizers for; others are switched off.
        norm: normalisation constants (the model's metadata); default the published ones.
        bgr: the RGB frame is in OpenCV's B, G, R order.

    Shapes and dtypes are the caller's to check (see ``Segmenter``).
    """
    norm = norm or Normalisation()
    h, w = rgb.shape[:2]
    image = np.zeros((1, 5, h, w), dtype=np.float32)
    flags: dict[str, int] = {}
    src = rgb[..., ::-1] if bgr else rgb
    image[0, 0:3] = np.moveaxis(src, -1, 0) / np.float32(norm.rgb_scale)
    if rgb.size and int(rgb.min()) == int(rgb.max()):
        flags[RGB_CONSTANT] = 1
    weights = np.zeros(3, dtype=np.float32)
    weights[0] = 1.0
    for i, (name, frame, clamp) in enumerate(
        (("depth", depth_m, norm.depth_clamp), ("thermal", thermal_c, norm.thermal_clamp)), start=1
    ):
        if frame is None:
            flags[flag(ABSENT, name)] = 1
            continue
        if name not in model_modalities:
            flags[flag(UNUSED_BY_MODEL, name)] = 1
            continue
        channel = minmax_channel(frame, clamp, name, flags)
        if channel is not None:
            image[0, 2 + i] = channel
            weights[i] = 1.0
    return Normalised(image, weights, flags)
