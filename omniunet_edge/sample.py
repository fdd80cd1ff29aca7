"""A small SYNTHETIC RGB-D-T scene, generated in code, for trying the pipeline without data.

Not real sensor data. A ground plane seen from a rover mast: compact soil with a patch of
loose sand that is warmer (lower thermal inertia, afternoon sun), a few rocks that stand out
of the plane and are cooler, and a bush that is green and cool. The frames come out raw, as
the cameras would give them: RGB and depth on the 1280x720 RealSense grid, thermal on the
640x480 Optris grid (made by projecting the scene through the calibration).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from .calibration import MARTA, Calibration, Intrinsics
from .registration import Registrar

SYNTHETIC_NOTE = "synthetic sample scene (generated in code, not sensor data)"

#: The MaRTA rig scaled down 8x (depth grid 160x72, thermal 80x60), cropped to 72x104: the
#: rig of the tests, the soak run and other quick checks.
SMALL_RIG = Calibration(
    depth=Intrinsics(114.005, 113.7925, 82.58875, 46.21875, 160, 72),
    thermal=Intrinsics(69.375, 70.0, 39.375, 30.0, 80, 60),
    translation=(-0.029, -0.0472, 0.0180),
    crop=(28, 132),
)
#: A reduced OmniUnet for quick checks: the published structure (five stages, windows,
#: skips), 16 channels wide and two blocks deep. Hyper-parameters as in OmniUnetConfig.
SMALL_ARCHITECTURE = {"embed_dim": 16, "depths": (2, 2, 2, 2, 2), "num_heads": (1, 2, 2, 4, 4)}


def rig_for(size: tuple[int, int]) -> Calibration | None:
    """The built-in rig (MaRTA, or the small one) whose crop gives frames of ``size``, if any."""
    return next((c for c in (MARTA, SMALL_RIG) if c.output_size == tuple(size)), None)


def rig_for_model(model_path) -> Calibration | None:
    """The built-in rig of an exported model's input size, read from its metadata without
    loading it (so a tool picks the rig before it builds the one session it needs). None
    where no built-in rig fits, or the file is not an export this can read: the Segmenter
    that loads it then says precisely what is wrong."""
    from .contract import ModelInfo
    from .engines import read_metadata
    from .errors import ModelError

    try:
        info = ModelInfo.from_metadata(read_metadata(model_path))
    except ModelError:
        return None
    return rig_for((info.height, info.width))


@dataclass(frozen=True)
class SampleFrames:
    rgb: NDArray[np.uint8]  # (H_d, W_d, 3) RGB
    depth: NDArray[np.float32]  # (H_d, W_d) metres, 0 = no depth
    thermal: NDArray[np.float32]  # (H_t, W_t) Celsius
    #: (H_d, W_d) class index per depth-grid pixel (:data:`SCENE_CLASSES`); crop it as the
    #: frames are (``Registrar.crop``) to label a registered frame.
    labels: NDArray[np.uint8] | None = None
    note: str = SYNTHETIC_NOTE


#: Classes of the synthetic scene's regions (indices of ``contract.BASEPROD_CLASSES``).
SCENE_CLASSES = {"sky": 0, "soil": 1, "sand": 4, "rock": 6, "bush": 7}


def _layout(rng: np.random.Generator | None) -> tuple[tuple, list[tuple], tuple, float]:
    """(sand, rocks, bush, pitch in degrees): ellipses as (cx, cy, rx, ry) in frame fractions.
    None: the one fixed scene; a generator: a layout drawn from it."""
    if rng is None:
        return (0.62, 0.78, 0.22, 0.12), [(0.3, 0.7, 0.06, 0.08), (0.45, 0.6, 0.035, 0.04),
                                          (0.8, 0.58, 0.03, 0.035)], (0.4, 0.55, 0.05, 0.09), 25.0
    u = rng.uniform
    sand = (u(0.15, 0.85), u(0.55, 0.9), u(0.08, 0.3), u(0.05, 0.15))
    rocks = [(u(0.05, 0.95), u(0.5, 0.95), u(0.02, 0.08), u(0.025, 0.09)) for _ in range(rng.integers(1, 6))]
    bush = (u(0.1, 0.9), u(0.45, 0.8), u(0.03, 0.08), u(0.05, 0.12))
    return sand, rocks, bush, u(18.0, 32.0)


def synthetic_scene(calibration: Calibration = MARTA, seed: int = 0, *, vary: bool = False) -> SampleFrames:
    """Raw RGB, depth and thermal frames of the synthetic scene for ``calibration``, and its
    class map (:data:`SCENE_CLASSES`). ``vary``: the regions' places and sizes and the camera's
    pitch drawn from ``seed`` too (a different scene per seed, for training); by default only
    the sensor noise changes with the seed."""
    rng = np.random.default_rng(seed)
    sand_e, rocks_e, bush_e, pitch_deg = _layout(np.random.default_rng([seed, 1]) if vary else None)
    d = calibration.depth
    h, w = d.height, d.width
    rows = np.arange(h, dtype=np.float64)[:, None]
    cols = np.arange(w, dtype=np.float64)[None, :]
    # Ground plane: a camera 1.2 m high, pitched down 25 degrees.
    cam_h, pitch = 1.2, np.deg2rad(pitch_deg)
    ray_y = (rows - d.cy) / d.fy
    down = np.sin(pitch) + np.cos(pitch) * ray_y  # downward component of the ray per unit z
    depth = np.where(down > 0.02, cam_h / np.maximum(down, 1e-6) * np.cos(pitch) * 1.0, 0.0) * np.ones_like(cols)
    depth = np.clip(depth, 0.0, 12.0)
    sky = depth <= 0.0
    yy, xx = rows / h, cols / w

    rgb = np.empty((h, w, 3), dtype=np.float64)
    temp = np.full((h, w), 18.0)  # compact soil, Celsius
    rgb[:] = (150, 120, 85)
    labels = np.full((h, w), SCENE_CLASSES["soil"], np.uint8)

    def ellipse(cx, cy, rx, ry):
        return ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1.0

    sand = ellipse(*sand_e)
    rgb[sand] = (205, 170, 110)
    temp[sand] = 31.0  # loose sand heats faster than compact soil
    labels[sand] = SCENE_CLASSES["sand"]
    for e in rocks_e:
        rock = ellipse(*e)
        rgb[rock] = (110, 108, 104)
        depth = np.where(rock, depth * 0.93, depth)  # rocks stand out of the plane
        temp[rock] = 12.0
        labels[rock] = SCENE_CLASSES["rock"]
    bush = ellipse(*bush_e)
    rgb[bush] = (70, 120, 40)
    depth = np.where(bush, depth * 0.9, depth)
    temp[bush] = 9.0
    labels[bush] = SCENE_CLASSES["bush"]
    rgb[sky] = (170, 190, 215)
    temp[sky] = 0.0
    labels[sky] = SCENE_CLASSES["sky"]
    rgb += rng.normal(0, 6, rgb.shape)
    temp += rng.normal(0, 0.3, temp.shape)
    depth = np.where(sky, 0.0, depth + rng.normal(0, 0.005, depth.shape))

    # Thermal frame: splat the scene's temperature into the thermal camera, fill the holes.
    th = calibration.thermal
    thermal = np.zeros((th.height, th.width), dtype=np.float32)
    hit = np.zeros((th.height, th.width), dtype=np.uint8)
    full = Calibration(calibration.depth, calibration.thermal, calibration.rotation, calibration.translation, (0, w))
    u, v, valid = Registrar(full).project(depth)
    iu, iv = u[valid].astype(np.intp), v[valid].astype(np.intp)
    thermal[iv, iu] = temp[valid]
    hit[iv, iu] = 1
    filled = cv2.dilate(thermal, np.ones((5, 5), np.uint8))
    thermal = np.where(hit > 0, thermal, filled)
    thermal = np.where(thermal == 0, np.float32(5.0), thermal)  # sky background
    return SampleFrames(
        rgb=np.clip(rgb, 0, 255).astype(np.uint8),
        depth=depth.astype(np.float32),
        thermal=thermal.astype(np.float32),
        labels=labels,
    )
