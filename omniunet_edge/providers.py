"""ONNX Runtime execution providers: choice and option dicts.

Pure code except :func:`tensorrt_version` and :func:`available_providers`, the two seams to
the hardware: everything else is unit-tested on a CPU-only build. Option names are those of
ONNX Runtime's TensorRT, CUDA and OpenVINO execution providers.

OpenVINO through ONNX Runtime (``device="openvino"``, x86 hosts) comes with the
``onnxruntime-openvino`` wheel, installed in place of ``onnxruntime``. Its CPU device runs at
FP32 here (``precision=FP32``; the provider accepts only FP32 or ACCURACY on CPU), so its maps
are ONNX Runtime's. OpenVINO's own runtime (``backend="openvino"``, the ``openvino`` package
beside ``onnxruntime``: :mod:`omniunet_edge.backends.openvino`) takes the same
:class:`OpenVINOConfig`, and with it an explicit bf16 or f16 precision.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .cache import openvino_dir, tensorrt_dir
from .contract import PRECISIONS
from .errors import ProviderError

TENSORRT = "TensorrtExecutionProvider"
CUDA = "CUDAExecutionProvider"
OPENVINO = "OpenVINOExecutionProvider"
CPU = "CPUExecutionProvider"
#: ONNX Runtime graph optimisers the CPU provider runs a QDQ (INT8) graph without. NNCF's
#: INT8 graph leaves DequantizeLinear -> MatMul -> Add where the Add's output is not
#: quantised; ORT's MatMulAddFusion (a basic-level fusion) makes a float Gemm of it before the
#: QDQ transformers can make an integer MatMul. Measured on a Voronoi-trained checkpoint at
#: 720x900 (docs/int8.md): INT8 1.32x FP32's time with the fusion, 0.82x without, labels equal.
#: The export gate measures INT8 graphs the same way (omniunet_export.measure.session).
CPU_DISABLED_OPTIMIZERS_QDQ: tuple[str, ...] = ("MatMulAddFusion",)
DEVICES = {"tensorrt": TENSORRT, "cuda": CUDA, "openvino": OPENVINO, "cpu": CPU}
#: What a ``device=`` argument (and every CLI's ``--device``) accepts.
DEVICE_CHOICES = ("auto", *DEVICES)
AUTO_ORDER = (TENSORRT, CUDA, OPENVINO, CPU)
#: Providers that make ``device="auto"`` keep ONNX Runtime without measuring another backend:
#: TensorRT and CUDA (a Jetson, a GPU host) stay on ONNX Runtime.
GPU_PROVIDERS = (TENSORRT, CUDA)
#: ``OpenVINOConfig.precision``: OpenVINO's inference precision hints. f32 is the default;
#: bf16 and f16 only where asked for (the OpenVINO backend, with its agreement gate).
OPENVINO_PRECISIONS = ("f32", "bf16", "f16")
#: Where a device's provider comes from, for the refusal where it is missing.
PROVIDER_SOURCE = {
    OPENVINO: "install onnxruntime-openvino in place of onnxruntime (x86 Linux or Windows)",
    TENSORRT: "install the onnxruntime-gpu build with TensorRT (JetPack's wheel on a Jetson)",
    CUDA: "install the onnxruntime-gpu build (JetPack's wheel on a Jetson)",
}


def available_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def tensorrt_version() -> str | None:
    """The TensorRT library version, or None where TensorRT is absent."""
    try:
        import tensorrt  # type: ignore[import-not-found]

        return str(tensorrt.__version__)
    except ImportError:
        pass
    import ctypes

    for name in ("libnvinfer.so.10", "libnvinfer.so.8", "libnvinfer.so"):
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        v = int(lib.getInferLibVersion())
        # 10.x encodes major*10000 + minor*100 + patch; 8.x encodes major*1000 + minor*100 + patch.
        major = v // 10000 if v >= 10000 else v // 1000
        rest = v % 10000 if v >= 10000 else v % 1000
        return f"{major}.{rest // 100}.{rest % 100}"
    return None


def physical_cores() -> int:
    """Physical cores this process may run on (hyper-threads counted once)."""
    try:
        cpus = os.sched_getaffinity(0)
    except AttributeError:  # not Linux
        return max(1, (os.cpu_count() or 2) // 2)
    cores = set()
    for cpu in cpus:
        sib = Path(f"/sys/devices/system/cpu/cpu{cpu}/topology/thread_siblings_list")
        try:
            cores.add(sib.read_text().strip())
        except OSError:
            cores.add(str(cpu))
    return max(1, len(cores))


def resolve_providers(device: str, available: Sequence[str]) -> list[str]:
    """The provider list for ``device`` ("auto", "tensorrt", "cuda", "openvino", "cpu").

    Auto takes TensorRT, then CUDA, then OpenVINO, then CPU among ``available``. An explicit
    device that is not available raises; it never falls back silently. Providers are
    followed by the ones below them, so nodes a provider cannot take still run.

    Raises:
        ProviderError: unknown device, or the requested provider is missing.
    """
    if device == "auto":
        chosen = [p for p in AUTO_ORDER if p in available]
        return chosen or [CPU]
    if device not in DEVICES:
        raise ProviderError(f"device must be one of {', '.join(DEVICE_CHOICES)}; got {device!r}")
    wanted = DEVICES[device]
    if wanted not in available:
        raise ProviderError(
            f"device {device!r} needs {wanted}, which this onnxruntime build does not have;"
            f" available: {', '.join(available) or 'none'}"
            + (f" ({PROVIDER_SOURCE[wanted]})" if wanted in PROVIDER_SOURCE else "")
        )
    below = AUTO_ORDER[AUTO_ORDER.index(wanted):]
    return [p for p in below if p in available or p == CPU]


def engine_cache_key(model_sha256: str, trt_version: str | None, options: Sequence[str] = ()) -> str:
    """Directory name of a TensorRT engine cache: a changed model, TensorRT version or
    precision option gets a new one, so a stale engine is never reused."""
    text = "|".join([model_sha256, trt_version or "unknown-trt", *options])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class TensorRTConfig:
    fp16: bool = True
    engine_cache: bool = True
    timing_cache: bool = True
    layer_norm_fp32_fallback: bool = True
    workspace_bytes: int = 2 << 30
    builder_optimization_level: int = 3
    device_id: int = 0
    cache_dir: Path | None = None
    #: Build the engine and have ONNX Runtime dump it as an EP-context model beside the
    #: engine cache (``omniunet-serve --prebuild``); later sessions load that instead.
    dump_ep_context: bool = False


def tensorrt_key_options(cfg: TensorRTConfig, precision: str = "fp32") -> tuple[str, ...]:
    """The options that change the engine, as they enter its cache key."""
    return (f"fp16={cfg.fp16}", f"ln32={cfg.layer_norm_fp32_fallback}", f"int8={precision == 'int8'}")


def tensorrt_engine_folder(cfg: TensorRTConfig, model_sha256: str, trt_version: str | None,
                           precision: str = "fp32") -> Path:
    """The engine cache folder of one model, TensorRT version and precision options (also
    where its prebuilt EP-context model lives, as ONNX Runtime requires)."""
    root = cfg.cache_dir or tensorrt_dir()
    return root / engine_cache_key(model_sha256, trt_version, tensorrt_key_options(cfg, precision))


def tensorrt_options(cfg: TensorRTConfig, model_sha256: str, trt_version: str | None,
                     precision: str = "fp32") -> dict[str, str]:
    """ONNX Runtime TensorRT provider options for one model of ``precision`` (its
    ``omniunet.precision`` metadata).

    An INT8 export is a QDQ graph: its scales are in the graph, so TensorRT gets the INT8
    flag (``trt_int8_enable``) and no calibration table; FP16 stays on for the parts the
    graph keeps in floating point. Option names: ONNX Runtime's
    ``tensorrt_provider_options.h`` (read at the pinned 1.32)."""
    if not 0 <= cfg.builder_optimization_level <= 5:
        raise ProviderError(f"builder optimisation level must be 0..5, got {cfg.builder_optimization_level}")
    if cfg.workspace_bytes <= 0:
        raise ProviderError(f"workspace size must be positive, got {cfg.workspace_bytes}")
    opts = {
        "device_id": str(cfg.device_id),
        "trt_fp16_enable": _flag(cfg.fp16),
        "trt_layer_norm_fp32_fallback": _flag(cfg.layer_norm_fp32_fallback),
        "trt_max_workspace_size": str(cfg.workspace_bytes),
        "trt_builder_optimization_level": str(cfg.builder_optimization_level),
        "trt_engine_cache_enable": _flag(cfg.engine_cache),
        "trt_timing_cache_enable": _flag(cfg.timing_cache),
    }
    if precision not in PRECISIONS:
        raise ProviderError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "int8":
        opts["trt_int8_enable"] = "1"
    root = cfg.cache_dir or tensorrt_dir()
    if cfg.engine_cache:
        opts["trt_engine_cache_path"] = str(tensorrt_engine_folder(cfg, model_sha256, trt_version, precision))
    if cfg.timing_cache:
        # Timing caches are per TensorRT version and GPU, not per model.
        opts["trt_timing_cache_path"] = str(root / f"timing-{trt_version or 'unknown-trt'}")
    return opts


@dataclass(frozen=True)
class CUDAConfig:
    device_id: int = 0
    memory_limit_bytes: int | None = None
    cudnn_conv_algo_search: str = "EXHAUSTIVE"


def cuda_options(cfg: CUDAConfig) -> dict[str, str]:
    """ONNX Runtime CUDA provider options."""
    if cfg.cudnn_conv_algo_search not in ("EXHAUSTIVE", "HEURISTIC", "DEFAULT"):
        raise ProviderError(f"cudnn_conv_algo_search must be EXHAUSTIVE, HEURISTIC or DEFAULT, got {cfg.cudnn_conv_algo_search!r}")
    opts = {"device_id": str(cfg.device_id), "cudnn_conv_algo_search": cfg.cudnn_conv_algo_search}
    if cfg.memory_limit_bytes is not None:
        if cfg.memory_limit_bytes <= 0:
            raise ProviderError(f"memory limit must be positive, got {cfg.memory_limit_bytes}")
        opts["gpu_mem_limit"] = str(cfg.memory_limit_bytes)
    return opts


@dataclass(frozen=True)
class OpenVINOConfig:
    #: OpenVINO device ("CPU"; "GPU" for an Intel GPU).
    device_type: str = "CPU"
    #: Cache compiled models (OpenVINO keys them by model and settings): a later session
    #: loads in a fraction of the compile time.
    model_cache: bool = True
    cache_dir: Path | None = None
    #: Inference precision (:data:`OPENVINO_PRECISIONS`); not f32 only on the OpenVINO
    #: backend (ONNX Runtime's provider runs FP32).
    precision: str = "f32"
    #: With ``precision="f32"``, ``device="auto"`` also tries bf16 and f16 where the device
    #: offers them and the export recorded frames to judge them on (:mod:`omniunet_edge.recorded`),
    #: and takes one only where it agrees with FP32 there and is faster; False: f32 only.
    reduced: bool = True


def openvino_options(cfg: OpenVINOConfig, threads: int) -> dict[str, str]:
    """ONNX Runtime OpenVINO provider options: FP32 inference (the maps ONNX Runtime's CPU
    provider gives), ``threads`` inference threads. Option names: ONNX Runtime's OpenVINO
    execution provider (``device_type``, ``precision``, ``num_of_threads``, ``cache_dir``)."""
    if cfg.device_type not in ("CPU", "GPU"):
        raise ProviderError(f"OpenVINO device_type must be CPU or GPU, got {cfg.device_type!r}")
    if not isinstance(threads, int) or threads < 1:
        raise ProviderError(f"OpenVINO threads must be a positive integer, got {threads!r}")
    if cfg.precision != "f32":
        raise ProviderError(f"OpenVINO precision {cfg.precision!r} needs backend='openvino' (OpenVINO's own"
                            " runtime); ONNX Runtime's OpenVINO provider runs f32")
    opts = {"device_type": cfg.device_type, "precision": "FP32", "num_of_threads": str(threads)}
    if cfg.model_cache:
        opts["cache_dir"] = str(cfg.cache_dir or openvino_dir())
    return opts


def _flag(v: bool) -> str:
    return "1" if v else "0"


def disabled_optimizers(qdq: bool, provider: str = CPU) -> list[str]:
    """The ORT graph optimisers a session on ``provider`` runs without: those of
    :data:`CPU_DISABLED_OPTIMIZERS_QDQ` for a QDQ graph (``qdq``: it has DequantizeLinear
    nodes, :func:`omniunet_edge.onnxfile.is_qdq`) on the CPU provider; none otherwise (the
    GPU providers' path is as before: NOT RUN HERE)."""
    return list(CPU_DISABLED_OPTIMIZERS_QDQ) if qdq and provider == CPU else []
