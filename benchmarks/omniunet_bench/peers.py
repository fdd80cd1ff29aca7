"""Peers a user would pick instead of ours, run on the same ONNX file beside it.

``omniunet-bench --peer openvino`` (and ``openvino-f32``) runs OpenVINO's CPU plugin in a
worker process of its own, interleaved with ours and the baseline, on the same input ours
runs on, and reports its time and its label agreement with ours (the ONNX Runtime FP32
graph): a peer that is faster by computing in bf16 is shown with the labels it changes.
``--peer ort-openvino`` is the runtime's own ``device="openvino"``: a
:class:`~omniunet_edge.session.ModelSession` on ONNX Runtime's OpenVINO provider (FP32), which
needs the ``onnxruntime-openvino`` wheel in place of ``onnxruntime``.

OpenVINO is an optional dependency (``pip install '.[peers]' in the omniunet-edge checkout``); where it is
absent the peer is skipped with one line and the run goes on.
"""

from __future__ import annotations

import importlib.util
import time
import traceback
from dataclasses import dataclass

from omniunet_edge.memory import peak_rss_mb

from .worker_loop import serve

#: name -> (title, OpenVINO compile properties). The default hint is what a user gets with no
#: work: bf16 inference on CPUs with AVX-512 BF16 or AMX, f32 elsewhere.
PEERS = {
    "openvino": ("OpenVINO CPU, default precision hint", {}),
    "openvino-f32": ("OpenVINO CPU, INFERENCE_PRECISION_HINT=f32", {"INFERENCE_PRECISION_HINT": "f32"}),
    "ort-openvino": ("ONNX Runtime, OpenVINO provider (device='openvino')", None),
}


@dataclass(frozen=True)
class PeerStatus:
    name: str
    available: bool
    reason: str = ""


def peer_status(name: str) -> PeerStatus:
    """Whether ``name`` can run here; the reason when it cannot."""
    if name not in PEERS:
        return PeerStatus(name, False, f"unknown peer {name!r}; peers: {', '.join(PEERS)}")
    if PEERS[name][1] is None:
        from omniunet_edge.providers import OPENVINO, PROVIDER_SOURCE, available_providers

        if OPENVINO not in available_providers():
            return PeerStatus(name, False, f"this onnxruntime has no {OPENVINO} ({PROVIDER_SOURCE[OPENVINO]})")
        return PeerStatus(name, True)
    if importlib.util.find_spec("openvino") is None:
        return PeerStatus(name, False, "OpenVINO is not installed (pip install '.[peers]' in the omniunet-edge checkout)")
    return PeerStatus(name, True)


def _type_name(t) -> str:
    """OpenVINO's element type as its short name: "f32", "bf16"."""
    return getattr(t, "type_name", None) or getattr(t, "get_type_name", lambda: str(t))()


def peer_worker(conn, model_path: str, name: str, image, modalities, threads: int) -> None:
    """One peer in its own process: compile the model, then run it on ``image``."""
    if PEERS[name][1] is None:
        return _runtime_peer(conn, model_path, image, modalities, threads)
    try:
        import openvino as ov

        from omniunet_edge import contract

        t0 = time.perf_counter()
        core = ov.Core()
        props = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": str(threads), **PEERS[name][1]}
        compiled = core.compile_model(core.read_model(model_path), "CPU", props)
        feeds = {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: modalities}
        labels_out = compiled.output(contract.OUTPUT_LABELS)
        request = compiled.create_infer_request()
        conn.send(("ok", {"compile_s": time.perf_counter() - t0, "version": ov.__version__,
                          "precision": _type_name(compiled.get_property("INFERENCE_PRECISION_HINT"))}))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    def run() -> float:
        t = time.perf_counter()
        request.infer(feeds)
        return (time.perf_counter() - t) * 1e3

    def labels():
        return request.infer(feeds)[labels_out]

    serve(conn, {"run": run, "labels": labels, "info": lambda: {"peak_rss_mb": peak_rss_mb()}})


def _runtime_peer(conn, model_path: str, image, modalities, threads: int) -> None:
    """``ort-openvino``: the runtime's session on ONNX Runtime's OpenVINO provider."""
    try:
        import onnxruntime as ort

        from omniunet_edge.session import ModelSession

        t0 = time.perf_counter()
        session = ModelSession(model_path, "openvino", threads=threads)
        conn.send(("ok", {"compile_s": time.perf_counter() - t0, "version": f"via onnxruntime {ort.__version__}",
                          "precision": "f32"}))
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return
    def run() -> float:
        t = time.perf_counter()
        session.run(image, modalities)
        return (time.perf_counter() - t) * 1e3

    serve(conn, {"run": run, "labels": lambda: session.run(image, modalities)[0],
                  "info": lambda: {"peak_rss_mb": peak_rss_mb()}})
