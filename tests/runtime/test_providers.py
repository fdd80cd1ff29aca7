"""Provider choice and option dicts (pure code; the GPU providers are absent here)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from omniunet_edge.errors import ProviderError
from omniunet_edge.providers import (
    CPU,
    CUDA,
    TENSORRT,
    CUDAConfig,
    TensorRTConfig,
    cuda_options,
    engine_cache_key,
    physical_cores,
    resolve_providers,
    tensorrt_options,
)

ALL = [TENSORRT, CUDA, CPU]


def test_auto_prefers_tensorrt_then_cuda_then_cpu():
    assert resolve_providers("auto", ALL) == ALL
    assert resolve_providers("auto", [CUDA, CPU]) == [CUDA, CPU]
    assert resolve_providers("auto", [CPU, "AzureExecutionProvider"]) == [CPU]


def test_explicit_device_never_falls_back():
    with pytest.raises(ProviderError, match=r"CUDAExecutionProvider.*available: CPUExecutionProvider"):
        resolve_providers("cuda", [CPU])
    with pytest.raises(ProviderError, match="TensorrtExecutionProvider"):
        resolve_providers("tensorrt", [CUDA, CPU])
    assert resolve_providers("tensorrt", ALL) == ALL
    assert resolve_providers("cuda", ALL) == [CUDA, CPU]
    assert resolve_providers("cpu", ALL) == [CPU]
    with pytest.raises(ProviderError, match="device must be one of"):
        resolve_providers("gpu", ALL)


def test_tensorrt_defaults(tmp_path):
    opts = tensorrt_options(TensorRTConfig(cache_dir=tmp_path), "ab" * 32, "10.3.0")
    assert opts["trt_fp16_enable"] == "1"
    assert opts["trt_engine_cache_enable"] == "1" and opts["trt_timing_cache_enable"] == "1"
    assert opts["trt_layer_norm_fp32_fallback"] == "1"
    assert opts["trt_max_workspace_size"] == str(2 << 30)
    assert opts["trt_builder_optimization_level"] == "3"
    assert Path(opts["trt_engine_cache_path"]).parent == tmp_path
    assert opts["trt_timing_cache_path"] == str(tmp_path / "timing-10.3.0")


def test_engine_cache_is_keyed_by_model_trt_version_and_precision(tmp_path):
    cfg = TensorRTConfig(cache_dir=tmp_path)
    base = tensorrt_options(cfg, "a" * 64, "10.3.0")["trt_engine_cache_path"]
    assert tensorrt_options(cfg, "b" * 64, "10.3.0")["trt_engine_cache_path"] != base
    assert tensorrt_options(cfg, "a" * 64, "10.4.0")["trt_engine_cache_path"] != base
    assert tensorrt_options(TensorRTConfig(cache_dir=tmp_path, fp16=False), "a" * 64, "10.3.0")["trt_engine_cache_path"] != base
    assert engine_cache_key("a" * 64, "10.3.0") == engine_cache_key("a" * 64, "10.3.0")


def test_tensorrt_overrides_and_bad_values(tmp_path):
    opts = tensorrt_options(TensorRTConfig(fp16=False, engine_cache=False, workspace_bytes=1 << 28, builder_optimization_level=5, device_id=1, cache_dir=tmp_path), "a" * 64, None)
    assert opts["trt_fp16_enable"] == "0" and "trt_engine_cache_path" not in opts
    assert opts["trt_max_workspace_size"] == str(1 << 28) and opts["device_id"] == "1"
    with pytest.raises(ProviderError, match="0..5"):
        tensorrt_options(TensorRTConfig(builder_optimization_level=7), "a", None)


def test_default_cache_dir_is_per_user(monkeypatch, tmp_path):
    from omniunet_edge.cache import default_cache_dir

    monkeypatch.delenv("OMNIUNET_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "omniunet-edge"
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x"


def test_cuda_options():
    assert cuda_options(CUDAConfig()) == {"device_id": "0", "cudnn_conv_algo_search": "EXHAUSTIVE"}
    assert cuda_options(CUDAConfig(device_id=1, memory_limit_bytes=1 << 30, cudnn_conv_algo_search="HEURISTIC")) == {
        "device_id": "1", "cudnn_conv_algo_search": "HEURISTIC", "gpu_mem_limit": str(1 << 30)}
    with pytest.raises(ProviderError):
        cuda_options(CUDAConfig(cudnn_conv_algo_search="FAST"))
    with pytest.raises(ProviderError):
        cuda_options(CUDAConfig(memory_limit_bytes=0))


def test_physical_cores():
    assert 1 <= physical_cores() <= (os.cpu_count() or 1)
