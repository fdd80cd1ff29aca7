"""Statistics of a timing series and the ratio of interleaved pairs."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def summarize(ms: Sequence[float]) -> dict[str, float]:
    """N, mean (the paper's statistic), p50, p90, p99, min, max, std (population) and FPS."""
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        raise ValueError("no timings to summarize")
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    mean = float(a.mean())
    return {
        "n": int(a.size), "mean_ms": mean, "p50_ms": float(p50), "p90_ms": float(p90), "p99_ms": float(p99),
        "min_ms": float(a.min()), "max_ms": float(a.max()), "std_ms": float(a.std()), "fps": 1000.0 / mean,
    }


def pair_ratio(ours: Sequence[float], baseline: Sequence[float]) -> float:
    """Median of per-pair ratios ours[i] / baseline[i] of an interleaved A B A B run."""
    if len(ours) != len(baseline) or not ours:
        raise ValueError(f"need equal, non-empty series, got {len(ours)} and {len(baseline)}")
    return float(np.median(np.asarray(ours, np.float64) / np.asarray(baseline, np.float64)))
