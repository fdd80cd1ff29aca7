"""The engines an exported model runs on, behind one seam (:class:`~.base.Backend`).

``device`` says where the model runs (ONNX Runtime's providers: ``tensorrt``, ``cuda``,
``openvino`` (the provider), ``cpu``, or ``auto``); ``backend`` says which engine runs it
(:data:`BACKENDS`: ``onnxruntime``, ``openvino`` (OpenVINO's own runtime), or ``auto``).
:data:`BACKENDS` is the one table of them: the CLIs' choices, the extras named where one is
missing, and the lazy import of its module (an engine's package is imported only when used).

``device="auto"`` with ``backend="auto"`` (the default) on a host without TensorRT or CUDA,
where OpenVINO is installed, picks by measurement (:mod:`.choice`); everywhere else, and on
an ONNX Runtime-only install, it is ONNX Runtime's own order (TensorRT, CUDA, OpenVINO
provider, CPU), as before there were backends.
"""

from __future__ import annotations

import importlib
import logging
from dataclasses import dataclass
from pathlib import Path

from ..checks import check_choice, check_instance
from ..providers import GPU_PROVIDERS, CUDAConfig, OpenVINOConfig, TensorRTConfig
from .base import NOT_INSTALLED, OWN_PROCESS_FLUSH_DENORMALS, Backend, import_problem
from .openvino import OPENVINO_EXTRA

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class BackendKind:
    """One engine: its title, the module and class that run it, the Python package it
    needs and how to install that."""

    title: str
    module: str
    cls: str
    package: str
    install: str

    def import_problem(self) -> str | None:
        """:func:`.base.import_problem` of the engine's package: None where it imports."""
        return import_problem(self.package)

    def installed(self) -> bool:
        """The engine's package imports here (a broken install is not installed)."""
        return self.import_problem() is None

    def load(self) -> type[Backend]:
        return getattr(importlib.import_module(self.module, __name__), self.cls)


BACKENDS = {
    "onnxruntime": BackendKind("ONNX Runtime (TensorRT, CUDA, OpenVINO provider or CPU)", ".onnxrt",
                               "OnnxRuntimeBackend", "onnxruntime", "pip install onnxruntime"),
    "openvino": BackendKind("OpenVINO's own runtime (CPU)", ".openvino", "OpenVINOBackend", "openvino",
                            OPENVINO_EXTRA),
}
#: What a ``backend=`` argument (and every CLI's ``--backend``) accepts.
BACKEND_CHOICES = ("auto", *BACKENDS)


def installed_backends() -> list[str]:
    """The :data:`BACKENDS` whose package imports here, in the table's order."""
    return [name for name, kind in BACKENDS.items() if kind.installed()]


def open_backend(model_path: str | Path, device: str = "auto", backend: str = "auto", *,
                 threads: int | None = None, tensorrt: TensorRTConfig | None = None,
                 cuda: CUDAConfig | None = None, openvino: OpenVINOConfig | None = None,
                 flush_denormals: bool = False) -> Backend:
    """The backend that runs ``model_path``: ``backend`` where named, else ONNX Runtime on
    an explicit ``device``, else (``device="auto"``) the measured choice of :mod:`.choice`.

    Raises:
        ModelError, InputError, ProviderError: as the backends' constructors.
    """
    from .onnxrt import OnnxRuntimeBackend

    backend = check_choice("backend", backend, BACKEND_CHOICES)
    if backend == "openvino":
        return BACKENDS["openvino"].load()(model_path, device, threads=threads, openvino=openvino,
                                           flush_denormals=flush_denormals)
    from . import onnxrt

    check_instance("tensorrt", tensorrt, TensorRTConfig)  # checked here too: a recorded choice may never make ORT's
    check_instance("cuda", cuda, CUDAConfig)

    def make_ort() -> OnnxRuntimeBackend:
        return OnnxRuntimeBackend(model_path, device, threads=threads, tensorrt=tensorrt, cuda=cuda,
                                  openvino=openvino, flush_denormals=flush_denormals)

    if backend == "onnxruntime" or device != "auto":
        return make_ort()
    if onnxrt.resolve_providers(device, onnxrt.available_providers())[0] in GPU_PROVIDERS:
        return make_ort()  # TensorRT and CUDA stay on ONNX Runtime
    problem = BACKENDS["openvino"].import_problem()
    if problem is not None:
        if problem != NOT_INSTALLED:
            _say_once(f"OpenVINO is installed but cannot be imported here ({problem}); device auto runs ONNX Runtime")
        return make_ort()
    from .base import checked_path, refuse_foreign
    from .choice import choose

    path = checked_path(model_path)
    refuse_foreign(path)  # a foreign or damaged file is refused before anything is hashed or compiled
    return choose(path, make_ort, threads=threads, openvino=openvino or OpenVINOConfig(),
                  flush_denormals=flush_denormals)


_SAID: set[str] = set()


def _say_once(message: str) -> None:
    """Log ``message`` as a warning the first time this process meets it."""
    if message not in _SAID:
        _SAID.add(message)
        log.warning("%s", message)


__all__ = ["BACKENDS", "BACKEND_CHOICES", "NOT_INSTALLED", "OWN_PROCESS_FLUSH_DENORMALS", "Backend", "BackendKind",
           "installed_backends", "open_backend"]
