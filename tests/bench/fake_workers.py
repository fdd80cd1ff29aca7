"""Deterministic stand-ins for the benchmark's worker processes, so :func:`bench.run_benchmark`
runs in-process and gives the same record every time (all but ``created``).

:func:`fake_run` takes the ``bench`` module to patch (the current one in the tests; the
pre-refactor one when the golden records under ``data/golden/run_*`` were made) and a
``setattr`` (``monkeypatch.setattr`` in the tests); :func:`install` only patches. The model is ``data/tiny.onnx`` (a
MatMul and an Add), run from ``data/`` so its recorded path is ``tiny.onnx``.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from omniunet_bench.profiles import Mode

DATA = Path(__file__).parent / "data"
CREATED = "2026-01-01T00:00:00+00:00"
VERSIONS = {"python": "3.11.7", "numpy": "2.4.6", "onnxruntime": "1.32.0", "omniunet_edge": "0.1.0",
            "omniunet_bench": "0.1.0", "platform": "Linux-test", "torch": None}
STAGES = ("register", "normalise", "infer", "postprocess")


class FakeWorker:
    def __init__(self, name: str, base_ms: float, step_ms: float, info: dict):
        self.name, self.info = name, info
        self.ready = {"session_s": 0.75}
        self._ms = (base_ms + step_ms * (i % 7) for i in itertools.count())
        self.stopped = False

    def call(self, cmd: str):
        if cmd == "run":
            return next(self._ms)
        if cmd == "pipeline":
            t = next(self._ms)
            stages = dict(zip(STAGES, (t * 0.01, t * 0.02, t * 0.9, t * 0.003)))
            stages["total"] = sum(stages.values())
            return {"total_ms": stages["total"], "stages": stages}
        if cmd == "info":
            return self.info
        if cmd == "input":
            return None, None
        if cmd == "labels":  # ours and the ONNX Runtime CPU row agree: a fake's map
            return np.zeros((1, 720, 900), np.uint8)
        raise AssertionError(cmd)

    def stop(self) -> None:
        self.stopped = True


# name -> (profile, precision, Options keyword arguments, host keyword arguments)
CASES = {
    "cpu_all_sides": ("cpu", "fp32", {"baseline": "torch", "control": True, "pipeline": True, "reference_row": True},
                      {}),
    "orin_mismatch_baseline_gpu": ("orin", "fp16", {"baseline": "torch", "mode": "25W", "allow_mismatch": True},
                                   {"gpu_name": "NVIDIA H100 80GB HBM3"}),
    "rtx2070_ours_pipeline": ("rtx2070", "fp32", {"pipeline": True}, {"gpu_name": "NVIDIA GeForce RTX 2070"}),
    "cpu_int8_ours_only": ("cpu", "int8", {}, {}),
}


def install(bench, case: str, setattr=setattr):
    """Patch ``bench`` for ``CASES[case]``: fake workers, fixed clock, CPU peak and versions."""
    profile_name, precision, _, _ = CASES[case]
    gpu = profile_name != "cpu"
    clock = itertools.count(10.0, 1.25)
    setattr(bench.time, "perf_counter", lambda: next(clock))
    setattr(bench, "measure_cpu_mode", lambda: Mode("measured", fp32_tflops=0.25, memory_gbs=20.0))
    setattr(bench, "_versions", lambda: dict(VERSIONS))
    setattr(bench, "torch_device", lambda profile: "cuda" if gpu else "cpu")
    setattr(bench, "_model_info", lambda path: SimpleNamespace(
        precision=precision, height=720, width=900, untrained=True, modalities=("rgb", "depth", "thermal")))
    providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if gpu else ["CPUExecutionProvider"]
    setattr(bench, "start_ours", lambda model, device, pipeline, rig=None: FakeWorker(
        "ours", 100.0, 3.5, {"providers": providers, "node_assignment": {p: 2 for p in providers},
                             "peak_rss_mb": 512.5}))
    def start_peer(model, name, image, modalities):
        w = FakeWorker(name, 90.0, 2.5, {"peak_rss_mb": 300.5})
        w.ready = {"version": "via onnxruntime 1.32.0", "precision": "fp32", "compile_s": 0.5}
        return w

    setattr(bench, "start_peer", start_peer)
    setattr(bench, "start_torch", lambda model, ckpt, extra_modality, device, name="torch": FakeWorker(
        name, 150.0 if name == "torch" else 152.0, 4.25,
        {"peak_rss_mb": 700.25, "gpu_peak_mb": 300.5 if gpu else None, "device": device}))


def fake_run(bench, case: str, setattr=setattr):
    """Run ``bench.run_benchmark`` on fake workers for ``CASES[case]``; returns its record."""
    from omniunet_bench.host import Host
    from omniunet_bench.profiles import load_profile

    profile_name, precision, extra, host_kw = CASES[case]
    install(bench, case, setattr)
    opts = bench.Options(model=Path("tiny.onnx"), precision=precision, iterations=5, warmup=2, settle_s=0.0, **extra)
    host = Host("Test CPU", 4, **host_kw)
    cwd = os.getcwd()
    os.chdir(DATA)
    try:
        return bench.run_benchmark(load_profile(profile_name), host, opts, ["--device", profile_name])
    finally:
        os.chdir(cwd)
