"""Peers a user would pick instead of ours, run on the same ONNX file beside it.

``omniunet-bench --peer openvino`` (and ``openvino-f32``, ``openvino-bf16``) runs OpenVINO's
CPU plugin in a worker process of its own, interleaved with ours and the baseline, on the same
input ours runs on, and reports its time and its label agreement with ours (the ONNX Runtime
FP32 graph): a peer that is faster by computing in bf16 is shown with the labels it changes.
The model is compiled as the runtime's own OpenVINO backend compiles it
(:func:`omniunet_edge.backends.openvino.openvino_plan` and ``compile_model``: LATENCY hint,
the worker's threads), with the peer's precision hint and no compiled-model cache (the
compile time is reported).
``--peer runtime-openvino`` is the runtime's own OpenVINO backend (``backend="openvino"``,
f32, checked against ONNX Runtime's CPU provider first), as ``device="auto"`` takes it where
it is faster; ``runtime-openvino-bf16`` the same at bf16, behind its agreement gate. ``--peer ort-openvino`` is the runtime's own ``device="openvino"``: an
:class:`~omniunet_edge.backends.onnxrt.OnnxRuntimeBackend` on ONNX Runtime's OpenVINO provider
(FP32), which needs the ``onnxruntime-openvino`` wheel in place of ``onnxruntime``.

OpenVINO is an optional dependency (``pip install '.[openvino]' in the omniunet-edge checkout``); where it is
absent the peer is skipped with one line and the run goes on.
"""

from __future__ import annotations

import importlib.util
import time
import traceback
from dataclasses import dataclass

from omniunet_edge.errors import ProviderError
from omniunet_edge.memory import peak_rss_mb

from .worker_loop import serve

#: name -> (title, OpenVINO precision hint: "" for OpenVINO's default, None for one of the
#: runtime's own backends, :data:`RUNTIME_PEERS`). The default hint is what a user gets with
#: no work: bf16 inference on CPUs with AVX-512 BF16 or AMX, f32 elsewhere.
PEERS = {
    "openvino": ("OpenVINO CPU, default precision hint", ""),
    "openvino-f32": ("OpenVINO CPU, INFERENCE_PRECISION_HINT=f32", "f32"),
    "openvino-bf16": ("OpenVINO CPU, INFERENCE_PRECISION_HINT=bf16", "bf16"),
    "ort-openvino": ("ONNX Runtime, OpenVINO provider (device='openvino')", None),
    "runtime-openvino": ("the runtime's OpenVINO backend (backend='openvino', f32, parity-checked)", None),
    "runtime-openvino-bf16": ("the runtime's OpenVINO backend, precision='bf16' (agreement-gated)", None),
    "onnxruntime-cpu": ("ONNX Runtime CPU provider (device='cpu', FP32 graph as exported)", None),
}
#: The row every CPU run has beside ours (``device="auto"``'s choice): ONNX Runtime's CPU
#: provider, whose labels are the ones every row's agreement is measured against.
REFERENCE_PEER = "onnxruntime-cpu"
#: The peers that are the runtime's own backends: name -> (backend, device, OpenVINO precision).
RUNTIME_PEERS = {"ort-openvino": ("onnxruntime", "openvino", "f32"), "runtime-openvino": ("openvino", "auto", "f32"),
                 "runtime-openvino-bf16": ("openvino", "auto", "bf16"), "onnxruntime-cpu": ("onnxruntime", "cpu", "f32")}


@dataclass(frozen=True)
class PeerStatus:
    name: str
    available: bool
    reason: str = ""


def peer_status(name: str) -> PeerStatus:
    """Whether ``name`` can run here; the reason when it cannot."""
    if name not in PEERS:
        return PeerStatus(name, False, f"unknown peer {name!r}; peers: {', '.join(PEERS)}")
    if name == "ort-openvino":
        from omniunet_edge.providers import OPENVINO, PROVIDER_SOURCE, available_providers

        if OPENVINO not in available_providers():
            return PeerStatus(name, False, f"this onnxruntime has no {OPENVINO} ({PROVIDER_SOURCE[OPENVINO]})")
        return PeerStatus(name, True)
    if importlib.util.find_spec("openvino") is None:
        return PeerStatus(name, False, "OpenVINO is not installed (pip install '.[openvino]' in the omniunet-edge checkout)")
    return PeerStatus(name, True)


def peer_worker(conn, model_path: str, name: str, image, modalities, threads: int) -> None:
    """One peer in its own process: compile the model, then run it on ``image``."""
    if name in RUNTIME_PEERS:
        return _runtime_peer(conn, model_path, name, image, modalities, threads)
    try:
        from dataclasses import replace
        from pathlib import Path

        from omniunet_edge import contract
        from omniunet_edge.backends.openvino import compile_model, element_type_name, openvino_plan, openvino_version
        from omniunet_edge.providers import OpenVINOConfig

        hint = PEERS[name][1]
        plan = openvino_plan(Path(model_path), OpenVINOConfig(model_cache=False, precision=hint or "f32"),
                             threads=threads)
        if not hint:  # OpenVINO's own default
            plan = replace(plan, properties={k: v for k, v in plan.properties.items()
                                             if k != "INFERENCE_PRECISION_HINT"})
        compiled, compile_s = compile_model(plan)
        feeds = {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: modalities}
        labels_out = compiled.output(contract.OUTPUT_LABELS)
        request = compiled.create_infer_request()
        conn.send(("ok", {"compile_s": compile_s, "version": openvino_version(),
                          "precision": element_type_name(compiled.get_property("INFERENCE_PRECISION_HINT"))}))
    except ProviderError as exc:  # refused here: the gate, a precision this CPU lacks
        conn.send(("refused", str(exc)))
        return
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


def _runtime_peer(conn, model_path: str, name: str, image, modalities, threads: int) -> None:
    """``ort-openvino``: the runtime's session on ONNX Runtime's OpenVINO provider;
    ``runtime-openvino``: the runtime's OpenVINO backend (its parity check included)."""
    try:
        import onnxruntime as ort

        from omniunet_edge.backends import OWN_PROCESS_FLUSH_DENORMALS, open_backend
        from omniunet_edge.backends.openvino import openvino_version
        from omniunet_edge.providers import OpenVINOConfig

        backend, device, precision = RUNTIME_PEERS[name]
        t0 = time.perf_counter()
        session = open_backend(model_path, device, backend, threads=threads,
                               openvino=OpenVINOConfig(precision=precision), flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        version = f"via onnxruntime {ort.__version__}" if backend == "onnxruntime" else openvino_version()
        conn.send(("ok", {"compile_s": time.perf_counter() - t0, "version": version,
                          "precision": getattr(session, "precision", session.info.precision)}))
    except ProviderError as exc:  # refused here: the gate, a precision this CPU lacks
        conn.send(("refused", str(exc)))
        return
    except Exception:
        conn.send(("error", traceback.format_exc()))
        return

    def run() -> float:
        t = time.perf_counter()
        session.run(image, modalities)
        return (time.perf_counter() - t) * 1e3

    serve(conn, {"run": run, "labels": lambda: session.run(image, modalities)[0],
                  "info": lambda: {"peak_rss_mb": peak_rss_mb()}})
