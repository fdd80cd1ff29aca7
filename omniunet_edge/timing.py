"""Stage timing of one frame, and the rolling statistics of a Segmenter.

:class:`StageTimer` replaces stage times handed around as positional floats: each stage
calls :meth:`StageTimer.mark` when it ends, and the timer knows which stage took how long.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np

#: The stages of one frame, in order, and the whole.
STAGES = ("register", "normalise", "infer", "postprocess", "total")


class StageTimer:
    """Milliseconds per stage of one frame, from construction to the last :meth:`mark`."""

    def __init__(self) -> None:
        self._start = self._last = time.perf_counter()
        self._ms: dict[str, float] = {}

    def mark(self, stage: str) -> None:
        """``stage`` ends now: it took the time since the previous mark (or the start)."""
        if stage not in STAGES or stage == "total":
            raise ValueError(f"unknown stage {stage!r}; stages are {STAGES[:-1]}")
        now = time.perf_counter()
        self._ms[stage] = (now - self._last) * 1e3
        self._last = now

    def timings(self) -> dict[str, float]:
        """Every stage (0 for one never marked) and ``total``, the start to the last mark."""
        out = {s: self._ms.get(s, 0.0) for s in STAGES[:-1]}
        out["total"] = (self._last - self._start) * 1e3
        return out


class RollingStats:
    """Per-stage latency over the last ``window`` frames and frame counts since the start;
    thread-safe."""

    def __init__(self, window: int) -> None:
        self._lock = threading.Lock()
        self._times = {s: deque(maxlen=window) for s in STAGES}
        self.count = 0
        self.with_deadline = 0
        self.late = 0
        self.rejected = 0

    def add(self, timings: dict[str, float], *, deadline: bool, late: bool) -> None:
        with self._lock:
            self.count += 1
            self.with_deadline += deadline
            self.late += late
            for s in STAGES:
                self._times[s].append(timings.get(s, 0.0))

    def reject(self) -> None:
        with self._lock:
            self.rejected += 1

    def summary(self) -> dict[str, dict[str, float]]:
        with self._lock:
            out: dict[str, dict[str, float]] = {
                "frames": {"segmented": float(self.count), "with_deadline": float(self.with_deadline),
                           "late": float(self.late), "rejected": float(self.rejected)},
            }
            for s, values in self._times.items():
                a = np.asarray(values, dtype=np.float64)
                if a.size == 0:
                    continue
                p50, p90, p99 = np.percentile(a, [50, 90, 99])
                out[s] = {"count": float(a.size), "mean": float(a.mean()), "p50": float(p50),
                          "p90": float(p90), "p99": float(p99), "max": float(a.max())}
            return out
