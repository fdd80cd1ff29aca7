"""Provider choice and option dicts (pure code; the GPU providers are absent here)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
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


def test_openvino_is_a_device_below_the_gpus():
    from omniunet_edge.providers import DEVICE_CHOICES, OPENVINO

    assert "openvino" in DEVICE_CHOICES
    assert resolve_providers("auto", [OPENVINO, CPU]) == [OPENVINO, CPU]
    assert resolve_providers("auto", [CUDA, OPENVINO, CPU]) == [CUDA, OPENVINO, CPU]
    assert resolve_providers("openvino", [OPENVINO, CPU]) == [OPENVINO, CPU]
    assert resolve_providers("cpu", [OPENVINO, CPU]) == [CPU]
    with pytest.raises(ProviderError) as err:
        resolve_providers("openvino", [CPU])
    assert str(err.value) == ("device 'openvino' needs OpenVINOExecutionProvider, which this onnxruntime build does"
                              " not have; available: CPUExecutionProvider (install onnxruntime-openvino in place of"
                              " onnxruntime (x86 Linux or Windows))")


def test_openvino_options_are_fp32(tmp_path):
    from omniunet_edge.providers import OpenVINOConfig, openvino_options

    assert openvino_options(OpenVINOConfig(cache_dir=tmp_path), 2) == {
        "device_type": "CPU", "precision": "FP32", "num_of_threads": "2", "cache_dir": str(tmp_path)}
    assert "cache_dir" not in openvino_options(OpenVINOConfig(model_cache=False), 4)
    with pytest.raises(ProviderError, match="device_type must be CPU or GPU, got 'NPU'"):
        openvino_options(OpenVINOConfig(device_type="NPU"), 2)
    with pytest.raises(ProviderError, match="threads must be a positive integer"):
        openvino_options(OpenVINOConfig(), 0)


def test_a_provider_onnxruntime_drops_is_refused(small_onnx, monkeypatch, caplog):
    """ONNX Runtime runs a model on the next provider when it cannot create the one asked
    for, with only a warning. Here the CPU-only build is told CUDA exists: the real session
    drops it, and an explicit device refuses; auto says it and runs on the CPU."""
    from omniunet_edge.backends import onnxrt
    from omniunet_edge.session import ModelSession

    monkeypatch.setattr(onnxrt, "available_providers", lambda: [CUDA, CPU])
    with pytest.raises(ProviderError) as err:
        ModelSession(small_onnx, "cuda")
    assert str(err.value) == (f"device 'cuda': ONNX Runtime could not create CUDAExecutionProvider for"
                              f" {small_onnx.name} and would run it on CPUExecutionProvider; refused")
    s = ModelSession(small_onnx, "auto")
    assert s.providers == [CPU]
    assert "could not create CUDAExecutionProvider" in caplog.text


@pytest.mark.skipif("OpenVINOExecutionProvider" not in __import__("onnxruntime").get_available_providers(),
                    reason="this onnxruntime has no OpenVINO provider (the onnxruntime-openvino wheel has)")
def test_openvino_device_gives_the_cpu_providers_maps_or_is_refused(small_onnx, tmp_path):
    """Where the onnxruntime-openvino wheel is installed: device="openvino" either passes the
    parity check and gives the CPU provider's labels, or is refused saying why, and auto then
    runs on the CPU provider. (onnxruntime-openvino 1.24.1 on the development Xeon: refused on
    this rule-weight model, max |dlogit| ~0.4; 100 % on the 720x900 exports.)"""
    import numpy as np

    from omniunet_edge.providers import OPENVINO, OpenVINOConfig
    from omniunet_edge.sample import rig_for_model, synthetic_scene
    from omniunet_edge.segmenter import Segmenter

    rig = rig_for_model(small_onnx)
    cfg = OpenVINOConfig(cache_dir=tmp_path)
    try:
        ov = Segmenter(small_onnx, device="openvino", calibration=rig, openvino=cfg)
    except ProviderError as exc:
        assert str(exc).startswith(f"device 'openvino' refused: OpenVINO's results on {small_onnx.name} differ from"
                                   " ONNX Runtime CPU's on a seeded frame (max |dlogit| ")
        assert Segmenter(small_onnx, device="auto", calibration=rig, openvino=cfg).session.providers[0] == CPU
        return
    assert ov.session.providers[0] == OPENVINO and ov.session.openvino_parity["label_agreement"] >= 0.999
    cpu = Segmenter(small_onnx, device="cpu", calibration=rig)
    for seed in range(3):
        s = synthetic_scene(rig, seed=seed)
        a, b = cpu.segment(s.rgb, s.depth, s.thermal), ov.segment(s.rgb, s.depth, s.thermal)
        assert np.mean(a.labels == b.labels) >= 0.999


def _session_of(path):
    import onnxruntime as ort

    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def test_openvino_parity_check_refuses_another_network(small_onnx, small_config, tmp_path, caplog):
    """The parity check itself, on the CPU build: a session standing in for OpenVINO that
    computes the same graph passes and is recorded; one that computes other weights is
    refused for an explicit device, and under auto replaced by the CPU provider's."""
    import onnxruntime as ort

    from omniunet_edge.session import ModelSession
    from omniunet_export.exporter import export_onnx
    from omniunet_export.weights import weight_set

    other = export_onnx(weight_set("kaiming", small_config, 0), tmp_path / "other.onnx", height=72, width=104,
                        verify=False)
    s = ModelSession(small_onnx, "cpu")
    so = ort.SessionOptions()
    s._session = _session_of(small_onnx)
    s._check_openvino_parity("openvino", so)
    assert s.openvino_parity["max_abs_logit_diff"] == 0.0 and s.openvino_parity["label_agreement"] == 1.0
    s._session = _session_of(other)
    with pytest.raises(ProviderError) as err:
        s._check_openvino_parity("openvino", so)
    msg = str(err.value)
    assert msg.startswith(f"device 'openvino' refused: OpenVINO's results on {small_onnx.name} differ from ONNX"
                          " Runtime CPU's on a seeded frame (max |dlogit| ") and msg.endswith("; use device='cpu'")
    assert "parity needs |dlogit| <= 0.001 + 0.001*|logit| and >= 99.9 %" in msg
    s._session = _session_of(other)
    s._check_openvino_parity("auto", so)
    assert "running on the CPU provider" in caplog.text
    image = np.random.default_rng(1).random((1, 5, 72, 104), dtype=np.float32)
    labels, _ = s.run(image, np.ones(3, np.float32))
    ref = _session_of(small_onnx).run(["labels"], {"image": image, "modalities": np.ones(3, np.float32)})[0]
    assert np.array_equal(labels, ref)  # the model's own network again, not the other one


def test_openvino_provider_never_runs_a_graph_the_export_refused_there(small_onnx, tmp_path, caplog):
    """``omniunet.refused_engines: ["openvino"]`` (an INT8 graph below its gate on OpenVINO):
    ONNX Runtime's OpenVINO provider is refused before any parity run, explicit device or
    auto (then the CPU provider runs it, and says why)."""
    import onnx
    import onnxruntime as ort

    from omniunet_edge import contract
    from omniunet_edge.session import ModelSession

    m = onnx.load(str(small_onnx))
    meta = {p.key: p.value for p in m.metadata_props}
    onnx.helper.set_model_props(m, {**meta, contract.KEY_REFUSED_ENGINES: '["openvino"]'})
    refused = tmp_path / "refused.onnx"
    onnx.save(m, str(refused))
    s = ModelSession(refused, "cpu")
    assert s.info.refused_engines == ("openvino",)
    so = ort.SessionOptions()
    with pytest.raises(ProviderError) as err:
        s._check_openvino_parity("openvino", so)
    assert str(err.value) == (f"device 'openvino' refused: the export of {refused.name} measured this graph on openvino"
                              " below its fp32 gate; use device='cpu'")
    assert s.openvino_parity is None  # no parity run was made
    s._check_openvino_parity("auto", so)
    assert "running on the CPU provider" in caplog.text and s.providers == ["CPUExecutionProvider"]


_DENORMAL_PROBE = """
import sys, numpy as np
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.errors import CalibrationError, InputError
from omniunet_edge.calibration import Calibration
from omniunet_edge.sample import SMALL_RIG
from omniunet_edge.backends.base import seeded_feeds
x = np.array([1e-40], np.float32)
assert x[0] * np.float32(2) != 0  # IEEE denormals before
flush = sys.argv[2] == "1"
seg = Segmenter(sys.argv[1], device="cpu", flush_denormals=flush)
entry = seg.session._session.get_session_options().get_session_config_entry("session.set_denormal_as_zero") \\
    if flush else None
seg.session.run(*seeded_feeds(seg.session.size, seed=0))
print(seg.session.flush_denormals, entry, float(x[0] * np.float32(2)) == 0.0)
try:
    Segmenter(sys.argv[1], device="cpu", flush_denormals="yes")
except InputError as exc:
    print(exc)
rig = SMALL_RIG.to_dict()
rig["translation_m"] = [1e308, 0, 0]
try:
    Calibration.from_dict(rig)
except CalibrationError as exc:
    print("refused:", "at most 10 m" in str(exc))
"""


@pytest.mark.parametrize("flush", [False, True])
def test_flush_denormals_and_what_it_does_to_the_calling_thread(small_onnx, flush):
    """In a process of its own (its first session): ``flush_denormals=True`` sets ONNX Runtime's
    ``session.set_denormal_as_zero``, which flushed the creating thread too; the backend now
    keeps the caller's floating-point environment across the load and each run (fpenv), so
    the caller's denormals survive and a hostile rig read afterwards is still refused."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _DENORMAL_PROBE, str(small_onnx), "1" if flush else "0"],
                         capture_output=True, text=True, timeout=600, check=True).stdout.splitlines()
    assert out[0] == ("True 1 False" if flush else "False None False")
    assert out[1] == "flush_denormals must be True or False, got 'yes'"
    assert out[2] == "refused: True"


def test_fpenv_flushes_for_the_block_only():
    """``fpenv.flushing``: denormals flushed inside the block (x86-64's FTZ/DAZ, aarch64's
    FPCR.FZ; glibc), the caller's environment after it, also when the block raises; ``kept``
    undoes a change made inside."""
    from omniunet_edge import fpenv

    tiny = float("1e-320")
    if not fpenv.FLUSHES:
        pytest.skip("fpenv flushes on x86-64 and aarch64 Linux (glibc) only")
    assert tiny * 1.0 != 0.0
    with fpenv.flushing():
        assert tiny * 1.0 == 0.0
    assert tiny * 1.0 != 0.0
    with pytest.raises(ZeroDivisionError), fpenv.flushing():
        1 / 0
    assert tiny * 1.0 != 0.0
    with fpenv.flushing(False):
        assert tiny * 1.0 != 0.0
    with fpenv.kept():
        with fpenv.flushing():
            pass
        fpenv._put(fpenv._flushed(fpenv._get()))  # a change left inside: kept() undoes it
        assert tiny * 1.0 == 0.0
    assert tiny * 1.0 != 0.0

