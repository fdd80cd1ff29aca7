"""``OnnxRuntimeBackend`` (``ModelSession``): one exported model loaded into ONNX Runtime.

Loads the file (provider choice, session options), reads its contract metadata, and runs
it: through IO binding on a GPU provider, plain ``run`` on the CPU; the shared checks are
:class:`~.base.Backend`'s. This is the network stage of the pipeline and the public
interface the benchmarks time; it knows nothing of sensors.

Under TensorRT, :func:`tensorrt_plan` decides first, from the file alone: its contract
metadata (read without loading the graph, so a foreign file is refused before any engine
build), the options its precision needs (INT8 flag for a QDQ graph), and whether a valid
prebuilt EP-context model (:mod:`engines`) can be loaded instead of building. A build is
announced with the last build's time and a heartbeat. What ran here: the plan on CPU; no
TensorRT session (no GPU).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from numpy.typing import NDArray

from .. import fpenv
from ..checks import MAX_THREADS, check_count, check_flag, check_instance
from ..contract import DEFAULT_OPSET, ModelInfo, sha256_file
from ..engines import BuildRecord, PrebuiltEngine, build_watch, choose_model_file, ep_context_options, read_metadata
from ..errors import ModelError, OmniUnetError, ProviderError, one_line
from ..onnxfile import is_qdq, opsets
from ..providers import (
    CPU,
    CUDA,
    OPENVINO,
    TENSORRT,
    CUDAConfig,
    OpenVINOConfig,
    TensorRTConfig,
    available_providers,
    cuda_options,
    disabled_optimizers,
    openvino_options,
    physical_cores,
    resolve_providers,
    tensorrt_engine_folder,
    tensorrt_key_options,
    tensorrt_options,
    tensorrt_version,
)
from .base import Backend, check_device, checked_path, checkpoint_hint, refuse_foreign
from .parity import parity

log = logging.getLogger(__name__)

_NUMPY_TYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8"}


class OnnxRuntimeBackend(Backend):
    """One exported OmniUnet in an ONNX Runtime session (``ModelSession``).

    Args:
        model_path: an ``.onnx`` written by ``omniunet-export``.
        device: ``"auto"`` (TensorRT, then CUDA, then OpenVINO, then CPU), ``"tensorrt"``,
            ``"cuda"``, ``"openvino"`` or ``"cpu"``. An explicit device that this onnxruntime
            lacks, or whose provider ONNX Runtime cannot create for this model, raises.
        threads: CPU intra-op threads (OpenVINO's inference threads); default the physical cores.
        tensorrt, cuda, openvino: provider settings.
        flush_denormals: ONNX Runtime's ``session.set_denormal_as_zero``: the CPU threads that
            run the model flush denormal floats to zero (FTZ/DAZ). Weights of small magnitude
            (timm's init) make denormal activations, each many times slower on x86: the FP32
            graph of such a weight set took 2022 ms a frame without, 1076 ms with, labels
            equal on every held-out frame. ONNX Runtime also sets the mode on the thread that
            creates the first such session of a process; the session is therefore created in
            :func:`fpenv.kept` (the caller's floats stay as they were: a 1e308 translation in a
            rig file read afterwards is still refused) and runs in :func:`fpenv.flushing` (FTZ/DAZ
            on the calling thread for the call only, x86-64). Off by default in the library;
            the project's own processes (:data:`OWN_PROCESS_FLUSH_DENORMALS`) turn it on.

    Raises:
        ModelError: ``model_path`` is not a path, or the file is missing, corrupt, or not an
            OmniUnet export of a known contract version.
        InputError: a setting of the wrong type or value (``device`` not a string,
            ``threads`` not an integer 1..MAX_THREADS, a provider config of the wrong class).
        ProviderError: the requested device is unknown or not available, or ONNX Runtime
            could not create its provider (it would have run the model on the next one).
    """

    name = "onnxruntime"

    def __init__(self, model_path: str | Path, device: str = "auto", *, threads: int | None = None,
                 tensorrt: TensorRTConfig | None = None, cuda: CUDAConfig | None = None,
                 openvino: OpenVINOConfig | None = None, flush_denormals: bool = False) -> None:
        import onnxruntime as ort

        if not isinstance(model_path, (str, os.PathLike)):
            raise ModelError(f"model_path must be the path of an .onnx file, got {type(model_path).__name__}")
        device = check_device(device)
        threads = check_count("threads", threads, maximum=MAX_THREADS, optional=True)
        check_instance("tensorrt", tensorrt, TensorRTConfig)
        check_instance("cuda", cuda, CUDAConfig)
        check_instance("openvino", openvino, OpenVINOConfig)
        flush_denormals = check_flag("flush_denormals", flush_denormals)
        self.path = path = checked_path(model_path)
        self.providers_requested = resolve_providers(device, available_providers())
        refuse_foreign(path)
        so = ort.SessionOptions()
        self.threads = threads = threads or physical_cores()
        so.intra_op_num_threads = threads
        so.log_severity_level = 3
        so.add_session_config_entry("session.record_ep_graph_assignment_info", "1")
        if flush_denormals:
            so.add_session_config_entry("session.set_denormal_as_zero", "1")
        self.flush_denormals = flush_denormals
        self.tensorrt_plan = (tensorrt_plan(path, tensorrt or TensorRTConfig())
                              if TENSORRT in self.providers_requested else None)
        #: The (provider, options) list the session was created with.
        self.provider_args = provider_args = self._provider_args(cuda or CUDAConfig(), openvino or OpenVINOConfig(),
                                                                 threads)
        load = self.tensorrt_plan.load_path if self.tensorrt_plan else path
        #: Whether the graph is a QDQ (INT8) one, and the ORT optimisers this session runs
        #: without for it (:func:`providers.disabled_optimizers`).
        self.qdq = _is_qdq(path)
        self.disabled_optimizers = disabled = disabled_optimizers(self.qdq, self.providers_requested[0])
        t0 = time.perf_counter()
        with self._watch_engine_build():
            try:
                with fpenv.kept():  # set_denormal_as_zero would leave FTZ/DAZ on this thread
                    self._session = ort.InferenceSession(str(load), so, providers=provider_args,
                                                         disabled_optimizers=disabled)
            except Exception as exc:  # onnxruntime raises its own unrelated exception types
                too_new = _opset_refused(path, exc)
                if too_new:  # ONNX Runtime's own text of it runs to a page
                    raise ModelError(f"cannot load model {load}: {too_new}") from None
                hint = checkpoint_hint(path) or _corrupt_hint(exc)
                raise ModelError(one_line(f"cannot load model {load}: {type(exc).__name__}: {exc}{hint}")) from None
        self._check_provider_created(device)
        log.info("session for %s ready in %.1f s", path.name, time.perf_counter() - t0)
        meta = self._session.get_modelmeta().custom_metadata_map
        if self.tensorrt_plan is not None:
            self.tensorrt_plan.after_build(time.perf_counter() - t0)
            meta = self.tensorrt_plan.metadata  # an EP-context model does not carry the contract
        self.info = ModelInfo.from_metadata(meta)
        self._check_engine_allowed("onnxruntime")
        self._check_signature()
        self._use_binding = self._session.get_providers()[0] in (TENSORRT, CUDA)
        #: OpenVINO's agreement with the CPU provider, measured when the session runs on it.
        self.openvino_parity: dict[str, float] | None = None
        if self._session.get_providers()[0] == OPENVINO:
            self._check_openvino_parity(device, so)

    def _provider_args(self, cuda: CUDAConfig, openvino: OpenVINOConfig,
                       threads: int) -> list[tuple[str, dict[str, str]]]:
        args = []
        for p in self.providers_requested:
            if p == TENSORRT:
                args.append((p, dict(self.tensorrt_plan.options)))
            elif p == CUDA:
                args.append((p, cuda_options(cuda)))
            elif p == OPENVINO:
                args.append((p, openvino_options(openvino, threads)))
            else:
                args.append((p, {}))
        return args

    def _check_openvino_parity(self, device: str, so) -> None:
        """The OpenVINO provider must agree with the CPU provider on a seeded frame
        (:func:`.parity.parity`: the contract's parity rule; on an INT8 graph, whose integer
        kernels are OpenVINO's, the label gate) and must not be an engine the export refused
        (``ModelInfo.refused_engines``) before it is used; an explicit device refuses
        otherwise, ``auto`` falls back to the CPU provider and says so."""
        import onnxruntime as ort

        why = self._engine_refused("openvino")
        if why is None:
            try:
                ref = OnnxRuntimeBackend(self.path, "cpu", threads=self.threads, flush_denormals=self.flush_denormals)
                result = parity(self, ref, reduced=self.qdq)
            except OmniUnetError as exc:
                raise ModelError(one_line(f"model {self.path.name}: the OpenVINO parity run failed: {exc}")) from None
            del ref
            self.openvino_parity = {"max_abs_logit_diff": result.max_abs_logit_diff,
                                    "label_agreement": result.label_agreement}
            if result.passed:
                log.info("OpenVINO agrees with the CPU provider on %s: %s", self.path.name, result.figures())
                return
            why = (f"OpenVINO's results on {self.path.name} differ from ONNX Runtime CPU's on a seeded frame"
                   f" ({result.figures()}; parity needs {result.rule()})")
        if device != "auto":
            raise ProviderError(f"device 'openvino' refused: {why}; use device='cpu'")
        log.warning("%s; running on the CPU provider", why)
        self.disabled_optimizers = disabled_optimizers(self.qdq, CPU)
        with fpenv.kept():
            self._session = ort.InferenceSession(str(self.path), so, providers=[CPU],
                                                 disabled_optimizers=self.disabled_optimizers)

    def _check_provider_created(self, device: str) -> None:
        """ONNX Runtime drops a provider it cannot create (a failed CUDA or TensorRT load, an
        OpenVINO option it refuses) with a warning, and runs on the next one. An explicit
        device refuses that; ``auto`` says it."""
        wanted, got = self.providers_requested[0], self._session.get_providers()[0]
        if wanted == got:
            return
        if device != "auto":
            raise ProviderError(f"device {device!r}: ONNX Runtime could not create {wanted} for {self.path.name}"
                                f" and would run it on {got}; refused")
        log.warning("ONNX Runtime could not create %s for %s; running on %s", wanted, self.path.name, got)

    def _watch_engine_build(self):
        """Around the session's creation: where TensorRT will build an engine (no prebuilt
        one, none in the engine cache), say so, with the last build's time, and keep saying
        it is still going; else nothing."""
        plan = self.tensorrt_plan
        if plan is None or not plan.builds:
            return contextlib.nullcontext()
        return build_watch(f"the TensorRT engine of {self.path.name}", plan.engine.last_build_s())

    def _signature(self) -> dict[str, tuple[str, tuple[int, ...]]]:
        return {v.name: (_NUMPY_TYPES.get(v.type, v.type), tuple(v.shape))
                for v in [*self._session.get_inputs(), *self._session.get_outputs()]}

    @property
    def providers(self) -> list[str]:
        """Providers registered in the session, in priority order."""
        return list(self._session.get_providers())

    @property
    def inference_session(self):
        """The ``onnxruntime.InferenceSession`` (it records its node assignment)."""
        return self._session

    def node_assignment(self) -> dict[str, int]:
        """Nodes each provider actually got (empty where onnxruntime cannot tell)."""
        get = getattr(self._session, "get_provider_graph_assignment_info", None)
        if get is None:
            return {}
        counts: Counter[str] = Counter()
        for sub in get():
            counts[sub.ep_name] += len(sub.get_nodes())
        return dict(counts)

    def _run_impl(self, feeds: dict[str, NDArray], outputs: Sequence[str]) -> list[NDArray]:
        if self._use_binding:
            # IO binding: the input goes to the device once; outputs come back to host memory.
            binding = self._session.io_binding()
            for name, value in feeds.items():
                binding.bind_cpu_input(name, value)
            for name in outputs:
                binding.bind_output(name, "cpu")
            self._session.run_with_iobinding(binding)
            return binding.copy_outputs_to_cpu()
        # The calling thread computes its share of the graph: flushed too, for the call only.
        with fpenv.flushing(self.flush_denormals):
            return self._session.run(list(outputs), feeds)


#: The name the runtime's session had before there were other backends.
ModelSession = OnnxRuntimeBackend


#: How PyTorch checkpoints begin: a zip archive (torch.save since 1.6) or a raw pickle.
def _opset_refused(path: Path, exc: Exception) -> str:
    """Where ONNX Runtime refused the graph's opset, which opset the file carries and what to
    do; "" otherwise."""
    import onnxruntime as ort

    if "opset" not in str(exc).lower():
        return ""
    try:
        stamped = opsets(path).get("")
    except (OSError, ValueError):
        return ""
    return (f"the graph is stamped with ONNX opset {stamped}, which onnxruntime {ort.__version__} does not"
            f" support: export it again with omniunet-export --opset {DEFAULT_OPSET}, or upgrade onnxruntime")


def _corrupt_hint(exc: Exception) -> str:
    """Where ONNX Runtime could not parse the file at all, what that means."""
    if "INVALID_PROTOBUF" in str(exc) or "Protobuf parsing failed" in str(exc):
        return (" (the file is not a complete ONNX graph: truncated or corrupt; copy it again from where it was"
                " made, or export it again with omniunet-export)")
    return ""


@dataclass
class TensorRTPlan:
    """How a TensorRT session of one model is made: which file it loads (the model, or its
    prebuilt EP-context model), with which options, and the contract metadata (read from
    the model file without loading it, so a foreign file is refused before minutes of
    engine building, and so the precision can set the INT8 flag)."""

    model: Path
    load_path: Path
    options: dict[str, str]
    metadata: dict[str, str]
    engine: PrebuiltEngine
    sha256: str
    trt_version: str | None
    key: tuple[str, ...]
    dump: bool

    @property
    def builds(self) -> bool:
        """TensorRT will build an engine: no prebuilt model is loaded and the engine cache
        holds no engine for this key."""
        if self.load_path != self.model:
            return False
        cache = self.options.get("trt_engine_cache_path")
        return self.dump or not (cache and any(Path(cache).glob("*.engine")))

    def after_build(self, seconds: float) -> None:
        """Record the build: its time (shown before the next build), and with ``dump`` what
        the EP-context model beside it was built from."""
        if self.load_path != self.model or not self.builds:
            return
        self.engine.write_record(BuildRecord(self.sha256, self.trt_version, self.key, self.metadata, seconds))
        if self.dump:
            log.warning("prebuilt the TensorRT engine of %s as %s in %.0f s", self.model.name,
                        self.engine.context_model, seconds)


def _is_qdq(path: Path) -> bool:
    """:func:`onnxfile.is_qdq`, False where the graph cannot be walked (the session's own
    load then says what is wrong with the file)."""
    try:
        return is_qdq(path)
    except (OSError, ValueError):
        return False


def tensorrt_plan(model: Path, cfg: TensorRTConfig) -> TensorRTPlan:
    """The :class:`TensorRTPlan` of ``model`` (pure file work: runs on any machine).

    Raises:
        ModelError: the file is not an OmniUnet export of a known contract.
    """
    metadata = read_metadata(model)
    info = ModelInfo.from_metadata(metadata)
    sha, trt_version = sha256_file(model), tensorrt_version()
    key = tensorrt_key_options(cfg, info.precision)
    engine = PrebuiltEngine(tensorrt_engine_folder(cfg, sha, trt_version, info.precision))
    options = tensorrt_options(cfg, sha, trt_version, info.precision)
    if cfg.dump_ep_context:
        options.update(ep_context_options(engine.context_model))
        load, meta = model, None
    else:
        load, meta = choose_model_file(model, engine, sha, trt_version, key)
    return TensorRTPlan(model, load, options, dict(meta or metadata), engine, sha, trt_version, key,
                        cfg.dump_ep_context)
