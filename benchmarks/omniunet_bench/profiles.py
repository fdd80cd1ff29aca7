"""Device profiles: peak figures from NVIDIA's published specifications (data files in
``profiles/``), and the host CPU's own peak, measured when it runs. A device the paper timed
(the Orin Nano, the RTX 2070) takes its name, how it is recognised and the paper's figure
from the runtime's :func:`omniunet_edge.check.host.paper_devices` (``omniunet_edge/data/paper.json``),
their one owner; its file here holds only the hardware."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from omniunet_edge.check.host import paper_devices

PROFILE_NAMES = ("orin", "rtx2070", "cpu")
#: The name of the mode whose peaks are measured on the host as the benchmark runs (the cpu
#: profile's): a peak measured on a busy machine, or by another library than the one timed,
#: is below the true one, so a roofline from it is a projection, never a bound.
MEASURED_MODE = "measured"


class BenchError(Exception):
    """The benchmark cannot run as asked (profile, host or model mismatch)."""


@dataclass(frozen=True)
class Mode:
    name: str
    fp32_tflops: float | None
    memory_gbs: float | None
    fp16_tensor_tflops: float | None = None
    int8_tops: float | None = None
    gpu_clock_mhz: float | None = None

    @property
    def peak_measured(self) -> bool:
        """Whether the peaks were measured here (:data:`MEASURED_MODE`), not published ones."""
        return self.name == MEASURED_MODE

    def has_peak(self, precision: str) -> bool:
        """Whether this mode has a peak of its own for ``precision`` (fp32 always counts)."""
        return {"fp16": self.fp16_tensor_tflops, "int8": self.int8_tops}.get(precision, self.fp32_tflops) is not None

    def peak_tflops(self, precision: str) -> float | None:
        """Peak of the matrix units at ``precision`` (fp32 where nothing faster is known)."""
        if precision == "fp16" and self.fp16_tensor_tflops:
            return self.fp16_tensor_tflops
        if precision == "int8" and self.int8_tops:
            return self.int8_tops
        return self.fp32_tflops


@dataclass(frozen=True)
class Profile:
    name: str
    title: str
    kind: str
    paper_ms: float | None
    paper_note: str
    modes: dict[str, Mode]
    default_mode: str
    match: dict[str, list[str]] = field(default_factory=dict)
    sources: tuple[str, ...] = ()

    def mode(self, name: str | None = None) -> Mode:
        key = name or self.default_mode
        if key not in self.modes:
            raise BenchError(f"profile {self.name} has modes {sorted(self.modes)}, not {key!r}")
        return self.modes[key]


def load_profile(name: str) -> Profile:
    """The profile data file ``profiles/<name>.json``, with the paper's entry for the device
    where the paper timed it."""
    if name not in PROFILE_NAMES:
        raise BenchError(f"unknown device profile {name!r}; known: {', '.join(PROFILE_NAMES)}")
    hardware = json.loads(resources.files(__package__).joinpath("profiles", f"{name}.json").read_text())
    paper = paper_devices().get(name, {})
    twice = sorted(set(paper) & set(hardware))
    assert not twice, f"profiles/{name}.json repeats the paper's {twice}"  # one owner each
    d = {**paper, **hardware}
    modes = {
        k: Mode(
            name=k,
            fp32_tflops=v.get("fp32_tflops"),
            memory_gbs=v.get("memory_gbs"),
            fp16_tensor_tflops=v.get("fp16_tensor_tflops"),
            int8_tops=v.get("int8_tops"),
            gpu_clock_mhz=v.get("gpu_clock_mhz"),
        )
        for k, v in d["modes"].items()
    }
    return Profile(
        name=d["name"], title=d["title"], kind=d["kind"], paper_ms=d["paper_ms"], paper_note=d["paper_note"],
        modes=modes, default_mode=d["default_mode"], match=d.get("match", {}), sources=tuple(d["sources"]),
    )


def measure_cpu_mode(size: int = 2048, copy_mb: int = 256, repeats: int = 5) -> Mode:
    """The host's float32 matmul peak and copy bandwidth (best of ``repeats``)."""
    a = np.random.default_rng(0).random((size, size), dtype=np.float32)
    b = a.T.copy()
    a @ b
    best = min(_timed(lambda: a @ b) for _ in range(repeats))
    src = np.ones(copy_mb * (1 << 20) // 4, dtype=np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    copy = min(_timed(lambda: np.copyto(dst, src)) for _ in range(repeats))
    return Mode(
        name=MEASURED_MODE,
        fp32_tflops=2 * size**3 / best / 1e12,
        memory_gbs=2 * src.nbytes / copy / 1e9,  # read + write
    )


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0
