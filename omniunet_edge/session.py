"""``ModelSession``: one exported model loaded into ONNX Runtime, bound and run.

Loads the file (path checks, provider choice, session options), reads its contract
metadata, checks its input/output signature against the contract, and runs it: through IO
binding on a GPU provider, plain ``run`` on the CPU. This is the network stage of the
pipeline and the public interface the benchmarks time; it knows nothing of sensors.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from . import contract
from .contract import ModelInfo, sha256_file
from .errors import ModelError, OmniUnetError, one_line
from .providers import (
    CUDA,
    TENSORRT,
    CUDAConfig,
    TensorRTConfig,
    available_providers,
    cuda_options,
    physical_cores,
    resolve_providers,
    tensorrt_options,
    tensorrt_version,
)

log = logging.getLogger(__name__)

_ORT_TYPES = {"float32": "tensor(float)", "uint8": "tensor(uint8)"}
_WANTED = [contract.OUTPUT_LABELS, contract.OUTPUT_CONFIDENCE]


class ModelSession:
    """One exported OmniUnet in an ONNX Runtime session.

    Args:
        model_path: an ``.onnx`` written by ``omniunet-export``.
        device: ``"auto"`` (TensorRT, then CUDA, then CPU), ``"tensorrt"``, ``"cuda"`` or
            ``"cpu"``. An explicit device that this onnxruntime lacks raises.
        threads: CPU intra-op threads; default the physical cores.
        tensorrt, cuda: provider settings.

    Raises:
        ModelError: missing, corrupt, or not an OmniUnet export of a known contract version.
        ProviderError: the requested device is not available.
    """

    def __init__(self, model_path: str | Path, device: str = "auto", *, threads: int | None = None,
                 tensorrt: TensorRTConfig | None = None, cuda: CUDAConfig | None = None) -> None:
        import onnxruntime as ort

        path = Path(model_path)
        if not path.exists():
            raise ModelError(f"model file {path} does not exist")
        if not path.is_file():
            raise ModelError(f"model path {path} is not a regular file")
        self.path = path
        self.providers_requested = resolve_providers(device, available_providers())
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads or physical_cores()
        so.log_severity_level = 3
        so.add_session_config_entry("session.record_ep_graph_assignment_info", "1")
        provider_args = self._provider_args(tensorrt or TensorRTConfig(), cuda or CUDAConfig())
        if TENSORRT in self.providers_requested:
            log.warning(
                "TensorRT builds an engine on first use of a model (minutes on a Jetson); it is cached in %s",
                provider_args[0][1].get("trt_engine_cache_path", "nowhere (engine cache off)"),
            )
        t0 = time.perf_counter()
        try:
            self._session = ort.InferenceSession(str(path), so, providers=provider_args)
        except Exception as exc:  # onnxruntime raises its own unrelated exception types
            raise ModelError(one_line(f"cannot load model {path}: {type(exc).__name__}: {exc}")) from None
        log.info("session for %s ready in %.1f s", path.name, time.perf_counter() - t0)
        self.info = ModelInfo.from_metadata(self._session.get_modelmeta().custom_metadata_map)
        self._check_signature()
        self._use_binding = self._session.get_providers()[0] in (TENSORRT, CUDA)

    def _provider_args(self, trt: TensorRTConfig, cuda: CUDAConfig) -> list[tuple[str, dict[str, str]]]:
        args = []
        for p in self.providers_requested:
            if p == TENSORRT:
                args.append((p, tensorrt_options(trt, sha256_file(self.path), tensorrt_version())))
            elif p == CUDA:
                args.append((p, cuda_options(cuda)))
            else:
                args.append((p, {}))
        return args

    def _check_signature(self) -> None:
        expected = contract.io_signature(self.info.height, self.info.width, self.info.n_classes)
        found = {
            v.name: (v.type, tuple(v.shape))
            for v in [*self._session.get_inputs(), *self._session.get_outputs()]
        }
        want = {name: (_ORT_TYPES[dtype], shape) for name, (dtype, shape) in expected.items()}
        if found != want:
            raise ModelError(f"model signature {found} does not match contract version {self.info.contract_version}: {want}")

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the model's fixed input."""
        return self.info.height, self.info.width

    @property
    def providers(self) -> list[str]:
        """Providers registered in the session, in priority order."""
        return list(self._session.get_providers())

    def node_assignment(self) -> dict[str, int]:
        """Nodes each provider actually got (empty where onnxruntime cannot tell)."""
        get = getattr(self._session, "get_provider_graph_assignment_info", None)
        if get is None:
            return {}
        counts: Counter[str] = Counter()
        for sub in get():
            counts[sub.ep_name] += len(sub.get_nodes())
        return dict(counts)

    def run(self, image: NDArray[np.float32], modalities: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
        """(1, 5, H, W) image and (3,) modality weights -> (1, H, W) uint8 labels and
        (1, H, W) float32 confidence, in host memory (the device work is finished).

        Raises:
            OmniUnetError: ONNX Runtime failed (its reason, on one line).
        """
        feeds = {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: modalities}
        try:
            if self._use_binding:
                # IO binding: the input goes to the device once; outputs come back to host memory.
                binding = self._session.io_binding()
                for name, value in feeds.items():
                    binding.bind_cpu_input(name, value)
                for name in _WANTED:
                    binding.bind_output(name, "cpu")
                self._session.run_with_iobinding(binding)
                labels, confidence = binding.copy_outputs_to_cpu()
            else:
                labels, confidence = self._session.run(_WANTED, feeds)
        except Exception as exc:  # onnxruntime's own exception types
            raise OmniUnetError(one_line(f"inference failed: {type(exc).__name__}: {exc}")) from None
        return labels, confidence

    def warmup(self, runs: int = 1) -> float:
        """Run blank inputs through the network (this is when TensorRT builds or loads its
        engine); returns the ms of the first run."""
        image = np.zeros((1, len(contract.CHANNELS), *self.size), dtype=np.float32)
        first = 0.0
        for i in range(max(1, runs)):
            t0 = time.perf_counter()
            self.run(image, np.ones(len(contract.MODALITIES), dtype=np.float32))
            if i == 0:
                first = (time.perf_counter() - t0) * 1e3
        log.info("warm-up: first run %.0f ms on %s", first, self.providers[0])
        return first
