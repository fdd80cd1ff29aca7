"""Frames offered at sensor rate: what the rover sees, as Isaac ROS benchmarks report it.

A camera does not wait for the network. :func:`run_rate` offers frames at a fixed rate for
a fixed time, to a Segmenter in this process or to ``omniunet-serve`` through its socket,
and measures what comes out:

* offered, processed and missed frames: the input slot holds one frame (a depth-1
  sensor-data queue), so a frame that arrives while the previous one still waits replaces
  it, and the replaced one is missed;
* achieved output rate; latency (offer to result) p50/p90/p99/max; late frames (latency
  above one period: the result came after the next frame was due);
* jitter: standard deviation and maximum of the interval between outputs;
* CPU utilisation of this process (all cores = 100 %) and its peak RSS (VmHWM; through the
  service this is the client's, the service's own is in its logs).

The record (schema ``omniunet-bench-rate/1``, :class:`RateRecord`) goes under
``benchmarks/results/rate/``, and :mod:`.table` renders its row.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from omniunet_edge.memory import peak_rss_mb as _peak_rss_mb

from .host import Host
from .profiles import BenchError

RATE_SCHEMA = "omniunet-bench-rate/1"
RATE_RESULTS = Path(__file__).resolve().parent.parent / "results" / "rate"


@dataclass(frozen=True)
class RateRecord:
    """One run at a fixed offered rate (milliseconds and hertz)."""

    created: str
    command: tuple[str, ...]
    host: Host
    model: str
    size: tuple[int, int]
    precision: str
    path: str  # "in-process" or "service PATH"
    providers: tuple[str, ...]
    rate_hz: float
    duration_s: float
    offered: int
    processed: int
    missed: int
    late: int
    failed: int
    achieved_hz: float
    latency_p50_ms: float | None
    latency_p90_ms: float | None
    latency_p99_ms: float | None
    latency_max_ms: float | None
    jitter_std_ms: float | None
    jitter_max_ms: float | None
    cpu_percent: float
    peak_rss_mb: float
    schema: str = RATE_SCHEMA

    @property
    def holds_rate(self) -> bool:
        """Every offered frame processed, none late."""
        return self.missed == 0 and self.late == 0 and self.failed == 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["command"], d["size"], d["providers"] = list(self.command), list(self.size), list(self.providers)
        return {"schema": d.pop("schema"), **d}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2) + "\n"

    @classmethod
    def from_dict(cls, d: dict) -> RateRecord:
        if d.get("schema") != RATE_SCHEMA:
            raise ValueError(f"record schema {d.get('schema')!r}, expected {RATE_SCHEMA!r}")
        d = dict(d)
        d["host"] = Host(**d["host"])
        d["command"], d["size"], d["providers"] = tuple(d["command"]), tuple(d["size"]), tuple(d["providers"])
        return cls(**d)

    def line(self) -> str:
        def ms(v):
            return "-" if v is None else f"{v:.0f}"

        verdict = "holds the rate" if self.holds_rate else "does NOT hold the rate"
        return (f"{self.rate_hz:g} Hz for {self.duration_s:g} s ({self.path}, {self.providers[0]}): {verdict};"
                f" offered {self.offered}, processed {self.processed}, missed {self.missed}, late {self.late},"
                f" failed {self.failed}; achieved {self.achieved_hz:.2f} Hz; latency p50 {ms(self.latency_p50_ms)}"
                f" p90 {ms(self.latency_p90_ms)} p99 {ms(self.latency_p99_ms)} max {ms(self.latency_max_ms)} ms;"
                f" jitter std {ms(self.jitter_std_ms)} max {ms(self.jitter_max_ms)} ms; CPU {self.cpu_percent:.0f} %;"
                f" peak RSS {self.peak_rss_mb:.0f} MB")


def offer_at_rate(process: Callable[[int], None], rate_hz: float, duration_s: float,
                  clock: Callable[[], float] = time.perf_counter) -> dict:
    """Offer frame k at ``k / rate_hz`` for ``duration_s``; ``process(k)`` handles one.

    Returns offered and missed counts, and per processed frame (k, offered_at, done_at,
    ok). The producer never waits for the consumer."""
    if not (rate_hz > 0 and np.isfinite(rate_hz)) or not (duration_s > 0 and np.isfinite(duration_s)):
        raise BenchError(f"--rate and --duration must be positive, got {rate_hz!r} Hz for {duration_s!r} s")
    period = 1.0 / rate_hz
    n = max(1, int(duration_s * rate_hz))
    slot: list[tuple[int, float]] = []
    cond = threading.Condition()
    state = {"missed": 0, "done": False}
    results: list[tuple[int, float, float, bool]] = []

    def consumer() -> None:
        while True:
            with cond:
                while not slot and not state["done"]:
                    cond.wait()
                if not slot:
                    return
                k, t_offer = slot.pop()
            ok = True
            try:
                process(k)
            except Exception:  # a failed frame is counted, the run goes on
                ok = False
            results.append((k, t_offer, clock(), ok))

    worker = threading.Thread(target=consumer, name="omniunet-rate", daemon=True)
    worker.start()
    t0 = clock()
    for k in range(n):
        due = t0 + k * period
        delay = due - clock()
        if delay > 0:
            time.sleep(delay)
        with cond:
            if slot:  # the previous frame never started: replaced, missed
                slot.pop()
                state["missed"] += 1
            slot.append((k, clock()))
            cond.notify()
    with cond:
        state["done"] = True
        cond.notify()
    worker.join()
    return {"offered": n, "missed": state["missed"], "results": results, "period_s": period,
            "wall_s": clock() - t0}


def summarize_rate(run: dict) -> dict:
    """Achieved rate, latency, late frames and jitter of :func:`offer_at_rate`'s output."""
    done = [r for r in run["results"] if r[3]]
    lat = np.array([(d - o) * 1e3 for _, o, d, _ in done])
    outs = np.sort(np.array([d for _, _, d, _ in done]))
    gaps = np.diff(outs) * 1e3
    pct = np.percentile(lat, [50, 90, 99]) if lat.size else [None] * 3
    return {
        "offered": run["offered"], "processed": len(done), "missed": run["missed"],
        "failed": len(run["results"]) - len(done),
        "late": int(np.count_nonzero(lat > run["period_s"] * 1e3)),
        "achieved_hz": len(done) / run["wall_s"] if run["wall_s"] > 0 else 0.0,
        "latency_p50_ms": None if not lat.size else float(pct[0]),
        "latency_p90_ms": None if not lat.size else float(pct[1]),
        "latency_p99_ms": None if not lat.size else float(pct[2]),
        "latency_max_ms": float(lat.max()) if lat.size else None,
        "jitter_std_ms": float(gaps.std()) if gaps.size else None,
        "jitter_max_ms": float(np.abs(gaps - run["period_s"] * 1e3).max()) if gaps.size else None,
    }


def run_rate(seg, rate_hz: float, duration_s: float, host: Host, argv: list[str], *,
             service: Path | None = None, scenes: int = 4) -> RateRecord:
    """Offer synthetic raw frames of ``seg``'s rig at ``rate_hz`` for ``duration_s``, to
    ``seg`` itself or, with ``service``, to the ``omniunet-serve`` at that socket (``seg``
    then only supplies the rig and the model's description)."""
    from omniunet_edge.sample import synthetic_scene

    if seg.calibration is None:
        raise BenchError(f"--rate offers raw frames: a {seg.size[0]}x{seg.size[1]} model needs --calibration FILE")
    frames = [synthetic_scene(seg.calibration, seed=i) for i in range(scenes)]
    if service is None:
        seg.warmup()

        def process(k: int) -> None:
            f = frames[k % scenes]
            seg.segment(f.rgb, f.depth, f.thermal)
        where = "in-process"
    else:
        from omniunet_edge.serve.client import request

        def process(k: int) -> None:
            f = frames[k % scenes]
            request(service, f.rgb, f.depth, f.thermal)
        process(0)  # the service is warm, the connection path too
        where = f"service {service}"
    cpu0, t0 = os.times(), time.perf_counter()
    run = offer_at_rate(process, rate_hz, duration_s)
    cpu1, wall = os.times(), time.perf_counter() - t0
    used = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    return RateRecord(
        created=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        command=("omniunet-bench", *argv), host=host, model=str(seg.model_path), size=tuple(seg.size),
        precision=seg.info.precision, path=where, providers=tuple(seg.providers), rate_hz=float(rate_hz),
        duration_s=float(duration_s), cpu_percent=100.0 * used / wall / (os.cpu_count() or 1),
        peak_rss_mb=_peak_rss_mb(), **summarize_rate(run),
    )


def write_rate_record(record: RateRecord, folder: Path = RATE_RESULTS) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    stamp = record.created.replace(":", "").replace("-", "")[:15]
    path = folder / f"{stamp}_{record.rate_hz:g}Hz_{record.size[0]}x{record.size[1]}.json"
    path.write_text(record.to_json())
    return path
