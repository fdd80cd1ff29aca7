"""Sensor health over a stream: a stuck camera, a thermal offset drifting away from the
scene, a depth stream gone to zeros, each flagged within at most :data:`WINDOW` frames.

One frame cannot show these faults: a stuck camera's frame is a good frame, the same as the
last one. :class:`StreamHealth` (owned by the :class:`~omniunet_edge.segmenter.Segmenter`,
fed every frame :meth:`~omniunet_edge.segmenter.Segmenter.segment` and ``segment_registered``
check, before registration) keeps a few statistics of the last frames and adds its flags
(names in :mod:`flags`; the value is the frames the condition has held) to the frame's.

The rules, on every :data:`STRIDE`-th pixel of every :data:`STRIDE`-th row of the checked
frames (4 ms a frame at best at the RealSense's 1280x720 on a loaded 2-core x86 host, 0.4 ms
on the test rig's 160x72; in the ``register`` stage's time):

* **stuck** (``{m}_stuck``, per sensor: rgb, depth, thermal). A real camera's consecutive
  frames are never bit-identical, even of a still scene: sensor noise (RealSense colour and
  depth, the Optris' NETD of 0.04-0.08 K against its 0.1 K or 0.01 K quantum) changes most
  pixels every frame. A frame *repeats* the sensor's previous one where fewer than
  :data:`REPEAT_CHANGED_FRACTION` of its values changed by more than :data:`REPEAT_TOLERANCE`
  (exact repeats, and near-exact ones: a flickering hot pixel, an overlay). Only a frame that
  carries information (:func:`evidence.sensor_state` "varies") counts: a constant or empty
  frame has its own per-frame flag. The sensor is stuck from the :data:`STUCK_REPEATS`-th
  repeat in a row, i.e. on the ``STUCK_REPEATS + 1``-th identical frame (the 5th); the
  synchroniser of the node and of the replays uses each message once, so a healthy stream
  never repeats a frame that often.
* **depth lost** (``depth_lost``). Depth arrived, but with under
  :data:`evidence.MIN_VALID_FRACTION` of its pixels valid (zero or NaN: "invalid"), in
  :data:`DEPTH_LOST_FRAMES` frames in a row (flagged on the 3rd). One empty frame is
  already flagged per frame; this says the stream is gone.
* **thermal drift** (``thermal_drift``). While the rover and the scene hold still, the
  thermal frame's median cannot move by degrees within a few frames (solar heating of the
  ground is a fraction of a kelvin a minute). The frame's scene is its RGB and depth on an
  :data:`CELLS` x :data:`CELLS` grid of cell means; two frames show the same scene where the
  grey levels' cells differ by at most :data:`SAME_SCENE_RGB` on average and the depth cells
  (valid in both) by at most :data:`SAME_SCENE_DEPTH` m (noise averages out in a cell; a
  rover that moves, a cloud or an exposure change breaks it). Thermal drifts where its median
  (finite, non-zero values) differs by at least :data:`DRIFT_C` degrees from that of a frame
  at most ``WINDOW - 1`` frames earlier that shows the same scene; RGB, depth and thermal
  must all carry information in both. A drift of 0.6 K a frame is flagged on the 5th frame,
  one of 0.23 K a frame (2 K over 9 frames) on the 10th; a slower one never (it is no faster
  than the sun can warm the ground over ten frames of a slow replay); a sudden offset of 2 K
  or more on the frame it comes. The flag says the offset is moving *now*: once it stops, the frames
  of the new offset fill the window and the flag clears (an offset that holds is left to
  the frame's out-of-distribution score). A moving rover's thermal changes with the terrain,
  so the rule needs still frames.

A stream is the order in which frames are checked. A Segmenter that serves unrelated frames
(a labelled set, a service shared by several rigs) can forget the stream with
:meth:`~omniunet_edge.segmenter.Segmenter.reset_stream` or be built with ``stream=False``;
frames from different rigs interleaved only hide faults (they never repeat each other and
never show the same scene), they do not raise false flags. The replays start a fresh stream
per input.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .evidence import SENSORS, sensor_state
from .flags import DEPTH_LOST, STUCK, THERMAL_DRIFT, flag

#: The most frames any rule needs to flag its fault; the drift rule compares within it.
WINDOW = 10
#: The rules read one pixel in this many along each axis.
STRIDE = 4
#: A frame repeats the last one where under this fraction of its values changed ...
REPEAT_CHANGED_FRACTION = 0.01
#: ... by more than this, in the sensor's unit (8-bit levels, metres, degrees Celsius): below
#: one quantum of the drivers' output (1 level; z16's 1 mm; the Optris' 0.01 K).
REPEAT_TOLERANCE = {"rgb": 0.0, "depth": 0.0005, "thermal": 0.005}
#: Repeats in a row that make a sensor stuck (flagged on the frame after them all: the 5th
#: identical frame).
STUCK_REPEATS = 4
#: Frames in a row with depth "invalid" (evidence.sensor_state) that make the stream lost.
DEPTH_LOST_FRAMES = 3
#: Cells per side of the grid a frame's scene is compared on.
CELLS = 8
#: Two frames show the same scene where their cells differ by at most these on average: grey
#: levels (RGB 8-bit) and metres (depth, cells with at least half their pixels valid).
SAME_SCENE_RGB = 3.0
SAME_SCENE_DEPTH = 0.03
#: The thermal median's move, degrees Celsius, that is a drift while the scene holds still.
DRIFT_C = 2.0


def _cells(values: NDArray, valid: NDArray) -> NDArray | None:
    """Mean of the valid values per cell of a :data:`CELLS` x :data:`CELLS` grid (NaN where
    under half a cell is valid); None for a frame too small to cut."""
    h, w = valid.shape
    ch, cw = h // CELLS, w // CELLS
    if ch == 0 or cw == 0:
        return None
    v = valid[: ch * CELLS, : cw * CELLS].reshape(CELLS, ch, CELLS, cw)
    x = np.where(v, values[: ch * CELLS, : cw * CELLS].reshape(CELLS, ch, CELLS, cw), 0.0)
    n = v.sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n >= 0.5 * ch * cw, x.sum(axis=(1, 3)) / n, np.nan)


@dataclass(frozen=True)
class _Scene:
    """What the drift rule keeps of one frame: its RGB and depth cells, thermal median."""

    index: int
    rgb: NDArray
    depth: NDArray
    thermal_median: float

    def same_scene(self, other: _Scene) -> bool:
        if float(np.abs(self.rgb - other.rgb).mean()) > SAME_SCENE_RGB:
            return False
        both = np.isfinite(self.depth) & np.isfinite(other.depth)
        if both.sum() < 0.5 * both.size:
            return False
        return float(np.abs(self.depth - other.depth)[both].mean()) <= SAME_SCENE_DEPTH


def _repeats(name: str, a: NDArray, b: NDArray | None) -> bool:
    """Whether frame ``a`` repeats ``b`` (the sensor's previous frame), module docstring."""
    if b is None or a.shape != b.shape:
        return False
    if name == "rgb":
        changed = int(np.count_nonzero(a != b))
    else:
        with np.errstate(invalid="ignore"):
            same = (np.abs(a - b) <= REPEAT_TOLERANCE[name]) | (np.isnan(a) & np.isnan(b))
        changed = int(a.size - np.count_nonzero(same))
    return changed < REPEAT_CHANGED_FRACTION * a.size


def _scene(index: int, frames: dict[str, NDArray | None], states: dict[str, str]) -> _Scene | None:
    """The drift rule's record of a frame, or None where RGB, depth or thermal carries no
    information (nothing to compare)."""
    if any(states[m] != "varies" for m in SENSORS):
        return None
    rgb, depth, thermal = frames["rgb"], frames["depth"], frames["thermal"]
    grey = np.asarray(rgb, np.float32).mean(axis=-1)
    d = np.asarray(depth, np.float64)
    with np.errstate(invalid="ignore"):
        rgb_cells = _cells(grey, np.ones(grey.shape, bool))
        depth_cells = _cells(d, np.isfinite(d) & (d > 0))
    t = np.asarray(thermal, np.float64)
    t = t[np.isfinite(t) & (t != 0)]
    if rgb_cells is None or depth_cells is None or t.size == 0:
        return None
    return _Scene(index, rgb_cells, depth_cells, float(np.median(t)))


class StreamHealth:
    """The stream rules of the module docstring over the frames :meth:`observe` is given.
    Thread-safe: the frame's statistics are computed outside the lock, the stream's state is
    updated under it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        """Forget every frame seen: the next frame starts a new stream."""
        with self._lock:
            self._frames = 0
            self._last: dict[str, NDArray | None] = {m: None for m in SENSORS}
            self._repeats = {m: 0 for m in SENSORS}
            self._depth_lost = 0
            self._scenes: deque[_Scene] = deque(maxlen=WINDOW - 1)

    def observe(self, rgb: NDArray, depth: NDArray | None, thermal: NDArray | None) -> dict[str, int]:
        """Add one frame (checked: RGB uint8, depth in metres, thermal in Celsius, missing
        pixels NaN; None for a sensor that did not arrive or was dropped as invalid) and
        return the stream's flags on it (empty where the stream is healthy)."""
        frames = {m: None if a is None else np.array(np.asarray(a)[::STRIDE, ::STRIDE])  # copies: a
                  for m, a in zip(SENSORS, (rgb, depth, thermal))}                   # buffer reused stays its own
        states = {m: sensor_state(m, frames[m]) for m in SENSORS}
        with self._lock:
            self._frames += 1
            scene = _scene(self._frames, frames, states)
            out: dict[str, int] = {}
            for m in SENSORS:
                a = frames[m] if states[m] == "varies" else None
                self._repeats[m] = self._repeats[m] + 1 if a is not None and _repeats(m, a, self._last[m]) else 0
                self._last[m] = a
                if self._repeats[m] >= STUCK_REPEATS:
                    out[flag(STUCK, m)] = self._repeats[m] + 1
            self._depth_lost = self._depth_lost + 1 if states["depth"] == "invalid" else 0
            if self._depth_lost >= DEPTH_LOST_FRAMES:
                out[DEPTH_LOST] = self._depth_lost
            if scene is not None:
                drift = [scene.index - s.index + 1 for s in self._scenes
                         if scene.index - s.index < WINDOW and scene.same_scene(s)
                         and abs(scene.thermal_median - s.thermal_median) >= DRIFT_C]
                if drift:
                    out[THERMAL_DRIFT] = max(drift)
                self._scenes.append(scene)
            return out
