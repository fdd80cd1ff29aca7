"""Whether evidence carries information: the frames a gate or a verdict stands on, and the
maps a model makes on them. The one owner of what "carries information" means, for the
export's reduced-precision gate (``--int8-frames``), ``omniunet-check --frames`` and the
check's ``trained`` criterion.

Agreement measured on frames that carry nothing (identical frames, a black image, a sensor
that is NaN or constant in every frame) is no evidence: the INT8 gate certified 99.96 % on
twelve identical blank frames, and 99.91 % with thermal NaN throughout, a sensor it never
exercised. So a gate first measures its frames: how many are distinct, and in how many each
sensor the model reads varies over valid pixels; none of them, or fewer than two distinct
frames, is a refusal, never a pass.

A map carries no information where the softmax is near uniform, the confidence never varies,
or one label covers every pixel of every frame: what a checkpoint that learned nothing (its
initialisation, trained 0 steps) gives, whatever its metadata says.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

SENSORS = ("rgb", "depth", "thermal")
#: A sensor varies in a frame where at least this fraction of its pixels is valid (finite;
#: depth also > 0) ...
MIN_VALID_FRACTION = 0.1
#: ... and the valid values' standard deviation is at least this, in the sensor's unit (RGB:
#: 8-bit levels over all channels; depth: metres; thermal: degrees Celsius).
MIN_STD = {"rgb": 1.0, "depth": 0.01, "thermal": 0.05}
#: Two frames are the same frame where no sensor's mean absolute difference (over pixels valid
#: in both, on a 1-in-4 grid) exceeds this, in the same units.
SAME_FRAME_DIFF = {"rgb": 0.5, "depth": 0.001, "thermal": 0.01}
#: A gate needs at least this many distinct frames.
MIN_DISTINCT_FRAMES = 2
#: A softmax is near uniform where the mean confidence (the top class's probability) is below
#: this many times 1 / the class count (a fresh initialisation of the published architecture:
#: 0.150 with 8 classes, 1.2x).
NEAR_UNIFORM = 1.5
#: Confidence that never varies: a standard deviation over all pixels of all frames below this
#: (the same initialisation: 0.002; a rule-weight export: 0.19).
MIN_CONFIDENCE_STD = 0.01


def _valid(name: str, a: NDArray) -> NDArray:
    v = np.asarray(a, np.float64)
    ok = np.isfinite(v)
    if name == "depth":
        ok &= v > 0
    if v.ndim == 3:
        ok = ok.all(axis=-1)
    return ok


def sensor_state(name: str, frame: NDArray | None) -> str:
    """``"varies"``, or why the sensor carries nothing in this frame: ``"missing"`` (no
    frame), ``"invalid"`` (under :data:`MIN_VALID_FRACTION` of the pixels valid: NaN, or no
    depth), ``"constant"`` (the valid values vary by less than :data:`MIN_STD`)."""
    if frame is None:
        return "missing"
    a = np.asarray(frame)
    if a.size == 0:
        return "missing"
    ok = _valid(name, a)
    if ok.mean() < MIN_VALID_FRACTION:
        return "invalid"
    values = np.asarray(a, np.float64)[ok]
    return "varies" if float(values.std()) >= MIN_STD[name] else "constant"


def _same(a: Mapping[str, NDArray | None], b: Mapping[str, NDArray | None], sensors: Sequence[str]) -> bool:
    for name in sensors:
        x, y = a.get(name), b.get(name)
        if (x is None) != (y is None):
            return False
        if x is None:
            continue
        x, y = np.asarray(x)[::4, ::4], np.asarray(y)[::4, ::4]
        if x.shape != y.shape:
            return False
        ok = _valid(name, x) & _valid(name, y)
        if (_valid(name, x) != _valid(name, y)).mean() > 0.01:
            return False
        if ok.any():
            d = np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))[ok]
            if float(d.mean()) > SAME_FRAME_DIFF[name]:
                return False
    return True


@dataclass(frozen=True)
class FrameEvidence:
    """What a set of frames carries: ``frames`` in all, ``distinct`` of them different from
    each other, and per sensor the number of frames in which it ``varied`` and, of the others,
    why not (``{"thermal": {"invalid": 12}}``)."""

    frames: int
    distinct: int
    varied: dict[str, int]
    not_varied: dict[str, dict[str, int]] = field(default_factory=dict)

    def summary(self) -> str:
        """One line: ``12 frames, 1 distinct; rgb varied in 12, depth in 12, thermal in 0
        (invalid: NaN or no depth, in 12)``."""
        parts = []
        for i, (name, n) in enumerate(self.varied.items()):
            why = self.not_varied.get(name, {})
            text = f"{name} varied in {n}" if i == 0 else f"{name} in {n}"
            if why:
                text += " (" + ", ".join(f"{_REASONS[k]} in {v}" for k, v in sorted(why.items())) + ")"
            parts.append(text)
        return f"{self.frames} frames, {self.distinct} distinct; " + ", ".join(parts)

    def refusal(self, sensors: Sequence[str] | None = None) -> str | None:
        """Why these frames are no evidence for a model that reads ``sensors`` (default every
        sensor measured): fewer than :data:`MIN_DISTINCT_FRAMES` distinct frames, or one of
        those sensors varied in none; None where they are evidence."""
        dead = [name for name, n in self.varied.items() if n == 0 and (sensors is None or name in sensors)]
        if self.distinct < MIN_DISTINCT_FRAMES or dead:
            what = []
            if self.distinct < MIN_DISTINCT_FRAMES:
                what.append(f"{self.distinct} distinct frame{'s' if self.distinct != 1 else ''}"
                            f" (at least {MIN_DISTINCT_FRAMES} needed)")
            if dead:
                what.append(f"{' and '.join(dead)} never varied")
            return f"the frames carry no evidence: {'; '.join(what)} ({self.summary()})"
        return None

    def to_dict(self) -> dict:
        return {"frames": self.frames, "distinct": self.distinct, "varied": dict(self.varied),
                "not_varied": {k: dict(v) for k, v in self.not_varied.items()}}


_REASONS = {"missing": "missing", "invalid": "invalid: NaN or no depth", "constant": "constant"}


def thinned(rgb: NDArray | None, depth: NDArray | None, thermal: NDArray | None) -> dict[str, NDArray | None]:
    """One frame as :func:`frame_evidence` takes it, on every other pixel (a quarter of the
    memory of a folder of frames held for the measurement)."""
    return {k: None if a is None else np.ascontiguousarray(np.asarray(a)[::2, ::2])
            for k, a in (("rgb", rgb), ("depth", depth), ("thermal", thermal))}


def frame_evidence(frames: Sequence[Mapping[str, NDArray | None]], sensors: Sequence[str] = SENSORS
                   ) -> FrameEvidence:
    """Measure ``frames`` (each ``{"rgb": ..., "depth": ..., "thermal": ...}``, a sensor None
    where missing; registered or raw alike) for the ``sensors`` the model reads."""
    varied = {name: 0 for name in sensors}
    not_varied: dict[str, dict[str, int]] = {}
    for f in frames:
        for name in sensors:
            state = sensor_state(name, f.get(name))
            if state == "varies":
                varied[name] += 1
            else:
                why = not_varied.setdefault(name, {})
                why[state] = why.get(state, 0) + 1
    distinct: list[Mapping[str, NDArray | None]] = []
    for f in frames:
        if not any(_same(f, d, sensors) for d in distinct):
            distinct.append(f)
    return FrameEvidence(len(frames), len(distinct), varied, not_varied)


def map_information(label_counts: Sequence[int], confidence_mean: float | None,
                    confidence_std: float | None) -> str | None:
    """Why maps carry no information (over all pixels of all frames: the model's label
    histogram, its finite confidence's mean and standard deviation), or None where they carry
    some, or where nothing can be said: no label in range, no finite confidence (the check's
    ``finite`` and ``contract`` criteria name those)."""
    counts = np.asarray(label_counts, np.int64)
    n_classes, total = len(counts), int(counts.sum())
    if total == 0 or confidence_mean is None or confidence_std is None:
        return None
    if confidence_mean < NEAR_UNIFORM / n_classes:
        return (f"the softmax is near uniform (mean confidence {confidence_mean:.3f}, uniform over {n_classes}"
                f" classes is {1 / n_classes:.3f})")
    if confidence_std < MIN_CONFIDENCE_STD:
        return f"the confidence never varies (standard deviation {confidence_std:.4f})"
    if int(counts.max()) == total:
        return f"one label ({int(counts.argmax())}) on every pixel"
    return None
