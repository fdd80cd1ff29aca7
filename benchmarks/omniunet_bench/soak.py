"""Soak: thousands of frames through one ``Segmenter``, with RSS sampled and latency drift.

The stream is what a rover sends over hours: mostly full frames of a few scenes, with the
thermal or depth camera dropping out, frames the driver marks invalid, and now and then a
frame the runtime must refuse. A leak in any of these paths shows as RSS growth; a slow
build-up (a growing cache, fragmentation) as latency drift.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from omniunet_edge.cache import small_model_path
from omniunet_edge.calibration import Calibration
from omniunet_edge.errors import InputError
from omniunet_edge.sample import SMALL_ARCHITECTURE, SMALL_RIG, synthetic_scene
from omniunet_edge.segmenter import Segmenter

#: Every REJECT_EVERY-th frame is malformed (the runtime must refuse it).
REJECT_EVERY = 50
#: The soak's bounds: RSS growth from the reference frame to the end (percent), and p99
#: latency of the last window over the first (after warm-up).
MAX_RSS_GROWTH_PCT = 5.0
MAX_P99_DRIFT = 1.5


def current_rss_mb() -> float:
    """Resident set size of this process now (Linux /proc), else its peak so far."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def soak_stream(calibration: Calibration, scenes: int = 4) -> Iterator[tuple[str, tuple, dict]]:
    """Endless (kind, frames, kwargs) for ``Segmenter.segment``; kind says what the frame is."""
    base = [synthetic_scene(calibration, seed=s) for s in range(scenes)]
    i = 0
    while True:
        s = base[i % scenes]
        if i % REJECT_EVERY == REJECT_EVERY - 1:
            yield "malformed", (s.rgb[1:], s.depth, s.thermal), {}
        elif i % 20 == 5:
            yield "no_thermal", (s.rgb, s.depth, None), {}
        elif i % 20 == 10:
            yield "no_depth", (s.rgb, None, s.thermal), {}
        elif i % 20 == 15:
            yield "thermal_invalid", (s.rgb, s.depth, s.thermal), {"invalid": ("thermal",)}
        else:
            yield "full", (s.rgb, s.depth, s.thermal), {}
        i += 1


@dataclass
class SoakReport:
    frames: int
    warmup: int
    segmented: int = 0
    rejected: int = 0
    seconds: float = 0.0
    #: (frame index, RSS MB) samples.
    rss_mb: list[tuple[int, float]] = field(default_factory=list)
    #: Wall time of each segmented call, ms, in order.
    latency_ms: list[float] = field(default_factory=list)

    def rss_at(self, frame: int) -> float:
        """The first RSS sample taken at or after ``frame``."""
        for i, mb in self.rss_mb:
            if i >= frame:
                return mb
        return self.rss_mb[-1][1]

    @property
    def reference_frame(self) -> int:
        """Growth is measured from here: frame 1,000, or a tenth of a shorter run."""
        return min(1000, self.frames // 10)

    @property
    def rss_growth_pct(self) -> float:
        ref = self.rss_at(self.reference_frame)
        return 100.0 * (self.rss_mb[-1][1] - ref) / ref

    @property
    def window(self) -> int:
        """Frames in each latency window: 1,000, or fewer for a short run."""
        return max(1, min(1000, (len(self.latency_ms) - self.warmup) // 2))

    def p99_first_last(self) -> tuple[float, float]:
        """p99 latency of the first window after warm-up and of the last window."""
        lat = np.asarray(self.latency_ms)
        first = lat[self.warmup:self.warmup + self.window]
        last = lat[-self.window:]
        return float(np.percentile(first, 99)), float(np.percentile(last, 99))

    def summary(self) -> dict:
        p99_first, p99_last = self.p99_first_last()
        return {
            "frames": self.frames, "segmented": self.segmented, "rejected": self.rejected,
            "seconds": round(self.seconds, 1),
            "rss_reference_frame": self.reference_frame,
            "rss_at_reference_mb": round(self.rss_at(self.reference_frame), 1),
            "rss_end_mb": round(self.rss_mb[-1][1], 1),
            "rss_growth_pct": round(self.rss_growth_pct, 3),
            "latency_window_frames": self.window,
            "p99_first_ms": round(p99_first, 3), "p99_last_ms": round(p99_last, 3),
            "p99_drift": round(p99_last / p99_first, 3),
            "latency_mean_ms": round(float(np.mean(self.latency_ms)), 3),
        }

    def verdict(self, max_rss_growth_pct: float = MAX_RSS_GROWTH_PCT,
                max_p99_drift: float = MAX_P99_DRIFT) -> tuple[bool, str]:
        """Whether the run held its bounds, and one line that says so with the figures."""
        s = self.summary()
        checks = [
            (s["rss_growth_pct"] <= max_rss_growth_pct,
             f"RSS {s['rss_growth_pct']:+.2f} % (frame {s['rss_reference_frame']} to the end)"
             f" {'<=' if s['rss_growth_pct'] <= max_rss_growth_pct else '>'} {max_rss_growth_pct:g} %"),
            (s["p99_drift"] <= max_p99_drift,
             f"p99 drift {s['p99_drift']:.2f}x {'<=' if s['p99_drift'] <= max_p99_drift else '>'} {max_p99_drift:g}x"),
        ]
        ok = all(c for c, _ in checks)
        return ok, f"{'PASS' if ok else 'FAIL'}: " + ", ".join(text for _, text in checks)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["summary"] = self.summary()
        return d


def run_soak(
    seg: Segmenter,
    frames: int = 10_000,
    *,
    warmup: int = 100,
    sample_every: int = 100,
    segment: Callable | None = None,
    progress: Callable[[int], None] | None = None,
) -> SoakReport:
    """Push ``frames`` frames of :func:`soak_stream` through ``seg`` (or through ``segment``,
    a stand-in with ``seg.segment``'s signature) and sample RSS every ``sample_every``.

    Raises:
        AssertionError: a malformed frame was accepted or a good one refused (the soak is a
            check as well as a measurement).
    """
    if seg.calibration is None:
        raise InputError("the soak feeds raw frames: the Segmenter needs a calibration")
    call = segment or seg.segment
    report = SoakReport(frames=frames, warmup=warmup)
    stream = soak_stream(seg.calibration)
    t_start = time.perf_counter()
    for i in range(frames):
        kind, args, kwargs = next(stream)
        t0 = time.perf_counter()
        try:
            call(*args, **kwargs)
        except InputError:
            assert kind == "malformed", f"frame {i} ({kind}) was refused"
            report.rejected += 1
        else:
            assert kind != "malformed", f"frame {i} (malformed) was accepted"
            report.latency_ms.append((time.perf_counter() - t0) * 1e3)
            report.segmented += 1
        if i % sample_every == 0 or i == frames - 1:
            report.rss_mb.append((i, current_rss_mb()))
        if progress is not None:
            progress(i)
    report.seconds = time.perf_counter() - t_start
    return report


def small_model(path: Path | None = None) -> Path:
    """The reduced architecture (SMALL_ARCHITECTURE), untrained, at the SMALL_RIG size;
    exported once to ``path`` (default: its place in the model cache)."""
    h, w = SMALL_RIG.output_size
    path = path or small_model_path(h, w)
    if not path.is_file():
        from omniunet_export.exporter import export_onnx
        from omniunet_export.model import OmniUnetConfig

        export_onnx(None, path, height=h, width=w, untrained=True,
                    untrained_config=OmniUnetConfig(**SMALL_ARCHITECTURE), verify=False)
    return path
