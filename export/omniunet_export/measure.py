"""Measuring graphs on the export host: labels against the FP32 graph's, latency, node times.

Every figure here comes from ONNX Runtime's CPU provider on the machine that runs it, and where
OpenVINO is installed also from OpenVINO's CPU plugin (:class:`OpenVINOSession`: the runtime's
OpenVINO backend, which ``device="auto"`` picks where it is faster, compiled with the same
properties), so it is bound to that machine's INT8 kernels (:func:`host_kernels` names them:
with or without VNNI, AMX, ARM dot product). The device's ``omniunet-check`` against the FP32
export is the verdict that counts; these are the export's first check.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Collection, Sequence
from pathlib import Path

import numpy as np
import onnx

from omniunet_edge import contract

#: (image (1, 5, H, W), modalities (3,)): one network input.
Frame = tuple[np.ndarray, np.ndarray]
PROVIDER = "CPUExecutionProvider"
LATENCY_RUNS = 3


def session(model: Path | str | onnx.ModelProto):
    """A CPU session of a file or of an in-memory graph (serialised, as NNCF's examples do),
    opened as the runtime opens it: a QDQ graph without the optimisers
    :func:`omniunet_edge.providers.disabled_optimizers` names, so the gate's figures are the
    runtime's."""
    import onnxruntime as ort

    from omniunet_edge.providers import disabled_optimizers

    so = ort.SessionOptions()
    so.log_severity_level = 3
    source = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(source, so, providers=[PROVIDER], disabled_optimizers=disabled_optimizers(is_qdq(model)))


class OpenVINOSession:
    """A graph file compiled by OpenVINO for its CPU by the runtime's own compile path
    (:func:`omniunet_edge.backends.openvino.compile_model` of its ``openvino_plan``: f32, no
    model cache, the process's one ``Core``), with the ``run(names, feeds)`` of an ONNX
    Runtime session. The file must carry the contract metadata (an export, or NNCF's graph
    of one, which keeps it)."""

    def __init__(self, path: Path | str) -> None:
        from omniunet_edge.backends.openvino import compile_model, openvino_plan
        from omniunet_edge.providers import OpenVINOConfig

        self._compiled, _ = compile_model(openvino_plan(Path(path), OpenVINOConfig(model_cache=False)))
        self._request = self._compiled.create_infer_request()
        self._ports = {p.get_any_name(): p for p in self._compiled.outputs}

    def run(self, names, feeds_: dict[str, np.ndarray]) -> list[np.ndarray]:
        result = self._request.infer(feeds_)
        return [result[self._ports[n]] for n in (names or self._ports)]


#: The engines a graph can be measured on: name -> session factory.
ENGINES = {"onnxruntime": lambda model: session(model), "openvino": OpenVINOSession}


def engines_here() -> tuple[str, ...]:
    """The engines this install can measure on: ONNX Runtime, and OpenVINO where installed."""
    from omniunet_edge.backends.openvino import openvino_version

    return ("onnxruntime", "openvino") if openvino_version() else ("onnxruntime",)


def is_qdq(model: Path | str | onnx.ModelProto) -> bool:
    """Whether the graph is a QDQ (INT8) one (:func:`omniunet_edge.onnxfile.is_qdq`, the
    runtime's rule; an in-memory graph by the same test)."""
    if isinstance(model, onnx.ModelProto):
        return any(n.op_type == "DequantizeLinear" for n in model.graph.node)
    from omniunet_edge.onnxfile import is_qdq as file_is_qdq

    return file_is_qdq(model)


def feeds(frame: Frame) -> dict[str, np.ndarray]:
    return {contract.INPUT_IMAGE: frame[0], contract.INPUT_MODALITIES: frame[1]}


def host_kernels(features: dict | None = None) -> str:
    """The INT8 kernels and provider the figures are measured on, one line, e.g.
    ``x86 AVX-512 with AVX-512 VNNI, AMX; ONNX Runtime 1.32.0 CPUExecutionProvider``
    (:func:`omniunet_edge.check.host.cpu_features`, the one reader of the host's kernels)."""
    import onnxruntime as ort

    from omniunet_edge.check.host import cpu_features

    f = cpu_features() if features is None else features
    return f"{f['int8_kernels']}; ONNX Runtime {ort.__version__} {PROVIDER}"


class HeldOut:
    """The FP32 graph's labels on the held-out frames, computed once; candidates (files or
    in-memory graphs) are compared against them."""

    def __init__(self, reference: Path | onnx.ModelProto, frames: Sequence[Frame]) -> None:
        self.frames = list(frames)
        sess = session(reference)
        self.labels = [sess.run([contract.OUTPUT_LABELS], feeds(f))[0] for f in self.frames]

    def per_frame(self, candidate: Path | onnx.ModelProto, which: Sequence[int] | None = None, *,
                  engine: str = "onnxruntime") -> tuple[float, ...]:
        """Fraction of labels equal to FP32's (on ONNX Runtime's CPU provider), per held-out
        frame (``which``: those indices), of ``candidate`` run on ``engine`` (:data:`ENGINES`;
        OpenVINO takes files only)."""
        sess = ENGINES[engine](candidate)
        idx = range(len(self.frames)) if which is None else which
        return tuple(agreement(sess, self.frames[i], self.labels[i]) for i in idx)


def agreement(sess, frame: Frame, reference: np.ndarray) -> float:
    """Fraction of ``sess``'s labels on ``frame`` equal to ``reference``."""
    return float(np.mean(sess.run([contract.OUTPUT_LABELS], feeds(frame))[0] == reference))


def latency_ms(paths: dict[str, Path], frame: Frame, runs: int = LATENCY_RUNS,
               engines: Sequence[str] = ("onnxruntime",), elsewhere: Collection[str] | None = None
               ) -> dict[str, float]:
    """Median ms a frame of each graph on each engine: one warm-up each, then ``runs`` rounds,
    interleaved. Every graph runs on ONNX Runtime; those in ``elsewhere`` (default all) on the
    other ``engines`` too. Keys: the graph's (``fp32``) on ONNX Runtime, ``"<graph> <engine>"``
    (``fp32 openvino``) on another engine."""
    sessions = {(k if e == "onnxruntime" else f"{k} {e}"): ENGINES[e](p) for e in engines for k, p in paths.items()
                if e == "onnxruntime" or elsewhere is None or k in elsewhere}
    f = feeds(frame)
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for s in sessions.values():
        s.run(None, f)
    for _ in range(runs):
        for k, s in sessions.items():
            t0 = time.perf_counter()
            s.run(None, f)
            times[k].append(1000 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


def node_profile(path: Path, frame: Frame, runs: int = LATENCY_RUNS) -> dict[str, tuple[str, float]]:
    """Node -> (op type, ms a frame) of the optimised graph as the runtime opens it (ORT's
    profiler, mean of ``runs`` runs after one warm-up; the profile is written to a temporary
    folder); fused nodes keep the name of the node they replace and carry their fused type
    (``MatMulIntegerToFloat``, ``BiasGelu``)."""
    import tempfile

    import onnxruntime as ort

    from omniunet_edge.providers import disabled_optimizers

    with tempfile.TemporaryDirectory(prefix="node_profile.") as tmp:
        so = ort.SessionOptions()
        so.log_severity_level = 3
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "profile")
        sess = ort.InferenceSession(str(path), so, providers=[PROVIDER],
                                    disabled_optimizers=disabled_optimizers(is_qdq(path)))
        f = feeds(frame)
        for _ in range(runs + 1):
            sess.run(None, f)
        events = json.loads(Path(sess.end_profiling()).read_text())
    times: dict[str, tuple[str, float]] = {}
    seen_warmup: set[str] = set()
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        name = e["name"][: -len("_kernel_time")]
        if name not in seen_warmup:  # the first occurrence is the warm-up run
            seen_warmup.add(name)
            continue
        op, ms = times.get(name, (e["args"]["op_name"], 0.0))
        times[name] = (op, ms + e["dur"] / 1000 / runs)
    return times
