"""The two sides of a run, each in its own worker process.

Separate processes keep ONNX Runtime's and PyTorch's thread pools from competing for the
same cores inside one interpreter (measured here: torch eager after ORT in one process took
1.84-1.93 s instead of 1.43 s). The parent drives them one step at a time (A B A B ...), and
waits ``settle_s`` after each step so spinning worker threads of one side have gone idle
before the other side's clock starts. ``--control`` runs the baseline against itself to show
the protocol favours neither side (ratio about 1.0).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omniunet_edge.memory import peak_rss_mb
from omniunet_edge.providers import physical_cores

from .peers import peer_worker
from .profiles import BenchError
from .worker_loop import serve

log = logging.getLogger(__name__)


def ours_worker(conn, model_path: str, device: str, pipeline: bool, rig: dict | None = None) -> None:
    """Ours: a Segmenter's session (``device``: ``"auto"``, what a user gets), run bare, and the whole pipeline
    (on the synthetic scene of ``rig``, a ``Calibration.to_dict()``; default the built-in
    rig of the model's size)."""
    try:
        import numpy as np

        from omniunet_edge.calibration import Calibration
        from omniunet_edge.sample import synthetic_scene
        from omniunet_edge.segmenter import Segmenter
        from omniunet_edge.session import OWN_PROCESS_FLUSH_DENORMALS
        from omniunet_export.reference import rule_input  # torch-free

        t0 = time.perf_counter()
        seg = Segmenter(model_path, device=device, calibration=Calibration.from_dict(rig) if rig else None,
                        flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        session_s = time.perf_counter() - t0
        h, w = seg.size
        frames = None
        if seg.calibration is not None:
            frames = synthetic_scene(seg.calibration)
            norm = seg.prepare(frames.rgb, frames.depth, frames.thermal)
            image, modalities = norm.image, norm.modalities
        elif pipeline:  # the parent checks this first; kept for a direct caller
            raise RuntimeError(f"--pipeline needs a calibration for the {h}x{w} model")
        else:
            image, modalities = rule_input(h, w), np.ones(3, np.float32)
        session = seg.session
        conn.send(("ok", {"session_s": session_s}))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return

    def run() -> float:
        t = time.perf_counter()
        session.run(image, modalities)  # outputs land in host memory: the GPU work is finished
        return (time.perf_counter() - t) * 1e3

    def run_pipeline() -> dict:
        r = seg.segment(frames.rgb, frames.depth, frames.thermal)
        return {"total_ms": r.timings["total"], "stages": r.timings}

    def info() -> dict:
        sel = session.selection or {}
        return {"providers": seg.providers, "node_assignment": seg.node_assignment(), "peak_rss_mb": peak_rss_mb(),
                "model": seg.info.to_metadata(), "size": [h, w], "engine": session.name,
                "precision": getattr(session, "precision", seg.info.precision), "reason": sel.get("reason"),
                "recorded_frames": sel.get("recorded_frames")}

    def labels():
        return session.run(image, modalities)[0]

    serve(conn, {"run": run, "pipeline": run_pipeline, "info": info, "input": lambda: (image, modalities),
                  "labels": labels})


def torch_worker(conn, model_path: str, checkpoint: str | None, extra_modality: str | None, device: str) -> None:
    """The baseline: the exact PyTorch model of omniunet_export, eager float32."""
    try:
        import onnxruntime as ort
        import torch

        from omniunet_edge.contract import ModelInfo
        from omniunet_export.checkpoint import load_checkpoint
        from omniunet_export.exporter import config_from_metadata, untrained_model
        from omniunet_export.reference import rule_input

        meta = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
        info = ModelInfo.from_metadata(meta)
        torch.set_num_threads(physical_cores())
        if checkpoint:
            model = load_checkpoint(checkpoint, extra_modality=extra_modality).model
        else:
            model = untrained_model(config_from_metadata(info))
        dev = torch.device(device)
        model = model.to(dev).eval()
        x = torch.from_numpy(rule_input(info.height, info.width)).to(dev)
        sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
        conn.send(("ok", {"torch": torch.__version__, "device": str(dev)}))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return

    def run() -> float:
        with torch.inference_mode():
            sync()
            t = time.perf_counter()
            model(x)
            sync()  # the paper's timing lacks this; without it CUDA time is not measured
            return (time.perf_counter() - t) * 1e3

    def info_() -> dict:
        gpu = torch.cuda.max_memory_allocated() / 2**20 if dev.type == "cuda" else None
        return {"peak_rss_mb": peak_rss_mb(), "gpu_peak_mb": gpu, "device": str(dev)}

    serve(conn, {"run": run, "info": info_})


@dataclass
class Worker:
    """A worker process and the parent's end of its pipe."""

    name: str
    process: mp.Process
    conn: Any
    ready: dict

    @classmethod
    def start(cls, name: str, target, *args) -> Worker:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=target, args=(child, *args), daemon=True, name=f"omniunet-bench-{name}")
        proc.start()
        status, payload = parent.recv()
        if status == "refused":
            proc.join(5)
            raise PeerRefused(payload)
        if status != "ok":
            proc.join(5)
            raise WorkerError(f"{name} worker failed to start: {_last_line(payload)}")
        return cls(name, proc, parent, payload)

    def call(self, cmd: str):
        self.conn.send(cmd)
        status, payload = self.conn.recv()
        if status != "ok":
            raise WorkerError(f"{self.name} worker failed on {cmd!r}: {_last_line(payload)}")
        return payload

    def stop(self) -> None:
        try:
            self.call("quit")
        except (EOFError, OSError, WorkerError):
            pass
        self.process.join(10)
        if self.process.is_alive():
            self.process.kill()


class WorkerError(BenchError):
    """A worker process failed; the message is the last line of its traceback (the full
    traceback is logged at DEBUG)."""


class PeerRefused(WorkerError):
    """A peer refused to run this model here (the runtime's own gate, a precision the CPU
    lacks): its one-line reason. The run goes on without it."""


def _last_line(tb: str) -> str:
    log.debug("worker traceback:\n%s", tb)
    lines = [line for line in str(tb).strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else "no reason given"


def start_ours(model: Path, device: str, pipeline: bool, rig: dict | None = None) -> Worker:
    return Worker.start("ours", ours_worker, str(model), device, pipeline, rig)


def start_peer(model: Path, name: str, image, modalities) -> Worker:
    return Worker.start(name, peer_worker, str(model), name, image, modalities, physical_cores())


def start_torch(model: Path, checkpoint: Path | None, extra_modality: str | None, device: str, name: str = "torch") -> Worker:
    return Worker.start(name, torch_worker, str(model), str(checkpoint) if checkpoint else None, extra_modality, device)
