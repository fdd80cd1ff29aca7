"""One frame of the model under test against the CPU FP32 reference, as figures: label
agreement (overall and per class of the reference's labels), max |dlogit|, confidence drift
and non-finite outputs. Pure numpy; everything here ran here (tests/check/test_compare.py).

A non-finite value is never turned into a figure: max |dlogit| and the drift are over the
pixels where both graphs are finite (None where there are none), and the non-finite values
are counted separately, so the JSON report stays strict JSON.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class FrameFigures:
    """The comparison of one frame. ``class_pixels[c]``: reference pixels of class ``c``;
    ``class_agreed[c]``: of those, the ones the model under test also labels ``c``."""

    source: str  # "sample" (the built-in synthetic scenes) or "frames" (--frames)
    id: str
    agreement: float
    class_pixels: list[int]
    class_agreed: list[int]
    max_dlogit: float | None
    conf_drift_mean: float | None
    conf_drift_max: float | None
    nonfinite: dict[str, int] = field(default_factory=dict)  # model under test: output -> count
    reference_nonfinite: dict[str, int] = field(default_factory=dict)
    contract_fault: str | None = None  # ModelSession.output_fault's reason on this frame
    infer_ms: float | None = None  # the production path's run of this frame

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FrameFigures:
        return cls(**d)


def _finite_max(x: NDArray) -> float | None:
    return float(np.max(x)) if x.size else None


def compare_frame(source: str, frame_id: str, n_classes: int, *, ref_labels: NDArray, ref_conf: NDArray,
                  ref_logits: NDArray, labels: NDArray, conf: NDArray, logits: NDArray | None) -> FrameFigures:
    """Figures of one frame. Labels (1, H, W) uint8, confidence (1, H, W) float32, logits
    (1, C, h, w) float32 (None where the model under test gave none)."""
    ref_l = np.asarray(ref_labels).reshape(-1)
    lab = np.asarray(labels).reshape(-1)
    same = ref_l == lab
    agreement = float(np.mean(same)) if ref_l.size else 1.0
    # Labels >= n_classes (a contract fault) are counted in no class.
    in_range = ref_l < n_classes
    pixels = np.bincount(ref_l[in_range], minlength=n_classes)[:n_classes]
    agreed = np.bincount(ref_l[in_range & same], minlength=n_classes)[:n_classes]

    rc, c = np.asarray(ref_conf, np.float64), np.asarray(conf, np.float64)
    ok = np.isfinite(rc) & np.isfinite(c)
    drift = np.abs(rc[ok] - c[ok])
    nonfinite = {"confidence": int(np.count_nonzero(~np.isfinite(conf)))}
    ref_nonfinite = {"confidence": int(np.count_nonzero(~np.isfinite(ref_conf))),
                     "logits": int(np.count_nonzero(~np.isfinite(ref_logits)))}
    max_dlogit = None
    if logits is not None:
        rg, g = np.asarray(ref_logits, np.float64), np.asarray(logits, np.float64)
        nonfinite["logits"] = int(np.count_nonzero(~np.isfinite(g)))
        if rg.shape == g.shape:
            both = np.isfinite(rg) & np.isfinite(g)
            max_dlogit = _finite_max(np.abs(rg[both] - g[both]))
    return FrameFigures(
        source=source, id=frame_id, agreement=agreement,
        class_pixels=[int(v) for v in pixels], class_agreed=[int(v) for v in agreed],
        max_dlogit=max_dlogit,
        conf_drift_mean=float(np.mean(drift)) if drift.size else None,
        conf_drift_max=_finite_max(drift),
        nonfinite=nonfinite, reference_nonfinite=ref_nonfinite,
    )


def _values(frames: list[FrameFigures], attr: str) -> list[float]:
    return [v for f in frames if (v := getattr(f, attr)) is not None]


def summarise(frames: list[FrameFigures], class_names: list[str]) -> dict:
    """The figures over frames: agreement mean (of the per-frame agreements, as the export
    gate computes it) and worst, per source; per-class agreement pooled over every frame;
    max |dlogit|; confidence drift mean (of the per-frame means) and max; non-finite totals."""
    def agreement(fs: list[FrameFigures]) -> dict:
        a = [f.agreement for f in fs]
        return {"frames": len(fs), "mean": float(np.mean(a)) if a else None, "worst": float(np.min(a)) if a else None}

    n = len(class_names)
    pixels = np.zeros(n, np.int64)
    agreed = np.zeros(n, np.int64)
    for f in frames:
        pixels += np.asarray(f.class_pixels[:n], np.int64)
        agreed += np.asarray(f.class_agreed[:n], np.int64)
    per_class = {name: {"reference_pixels": int(pixels[i]), "agreed": int(agreed[i]),
                        "agreement": float(agreed[i] / pixels[i]) if pixels[i] else None}
                 for i, name in enumerate(class_names)}
    nonfinite: dict[str, int] = {}
    ref_nonfinite: dict[str, int] = {}
    for f in frames:
        for k, v in f.nonfinite.items():
            nonfinite[k] = nonfinite.get(k, 0) + v
        for k, v in f.reference_nonfinite.items():
            ref_nonfinite[k] = ref_nonfinite.get(k, 0) + v
    dl, dm, dx = _values(frames, "max_dlogit"), _values(frames, "conf_drift_mean"), _values(frames, "conf_drift_max")
    return {
        "agreement": agreement(frames),
        "agreement_by_source": {s: agreement([f for f in frames if f.source == s])
                                for s in sorted({f.source for f in frames})},
        "per_class": per_class,
        "max_dlogit": max(dl) if dl else None,
        "conf_drift_mean": float(np.mean(dm)) if dm else None,
        "conf_drift_max": max(dx) if dx else None,
        "nonfinite": nonfinite,
        "reference_nonfinite": ref_nonfinite,
        "nonfinite_frames": sum(1 for f in frames if any(f.nonfinite.values())),
        "contract_fault_frames": sum(1 for f in frames if f.contract_fault),
    }


def percentile(values: list[float], q: float) -> float | None:
    """The ``q``-th percentile (numpy's linear interpolation); None for no values."""
    return float(np.percentile(np.asarray(values, np.float64), q)) if values else None
