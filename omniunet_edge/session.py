"""The runtime's session, by its first name: :class:`ModelSession` is
:class:`~omniunet_edge.backends.onnxrt.OnnxRuntimeBackend`. The engines live in
:mod:`omniunet_edge.backends`; this module keeps ``from omniunet_edge.session import ...``
working."""

from __future__ import annotations

from .backends.base import OWN_PROCESS_FLUSH_DENORMALS, Backend
from .backends.onnxrt import ModelSession, OnnxRuntimeBackend, TensorRTPlan, tensorrt_plan

__all__ = ["OWN_PROCESS_FLUSH_DENORMALS", "Backend", "ModelSession", "OnnxRuntimeBackend", "TensorRTPlan",
           "tensorrt_plan"]
