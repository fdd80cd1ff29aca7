"""Prebuilt TensorRT engines (EP-context models) and the TensorRT options, as data: no GPU
here, so the session that dumps or loads an EP-context model is not run; what decides which
file it loads is."""

from __future__ import annotations

import logging
import time

import onnx
import pytest

from omniunet_edge import contract
from omniunet_edge.engines import (
    BuildRecord,
    PrebuiltEngine,
    build_watch,
    choose_model_file,
    ep_context_options,
    read_metadata,
)
from omniunet_edge.errors import ModelError, ProviderError
from omniunet_edge.providers import TensorRTConfig, tensorrt_engine_folder, tensorrt_key_options, tensorrt_options

#: The TensorRT provider option names this project writes, as spelled in ONNX Runtime's
#: include/onnxruntime/core/providers/tensorrt/tensorrt_provider_options.h (1.17 to 1.32).
TRT_OPTION_NAMES = {
    "device_id", "trt_fp16_enable", "trt_int8_enable", "trt_layer_norm_fp32_fallback", "trt_max_workspace_size",
    "trt_builder_optimization_level", "trt_engine_cache_enable", "trt_engine_cache_path", "trt_timing_cache_enable",
    "trt_timing_cache_path", "trt_dump_ep_context_model", "trt_ep_context_file_path", "trt_ep_context_embed_mode",
}
SHA = "ab" * 32


def test_int8_flag_follows_the_model_precision(tmp_path):
    cfg = TensorRTConfig(cache_dir=tmp_path)
    fp32 = tensorrt_options(cfg, SHA, "10.3.0")
    int8 = tensorrt_options(cfg, SHA, "10.3.0", precision="int8")
    fp16 = tensorrt_options(cfg, SHA, "10.3.0", precision="fp16")
    assert "trt_int8_enable" not in fp32 and "trt_int8_enable" not in fp16
    assert int8["trt_int8_enable"] == "1" and int8["trt_fp16_enable"] == "1"  # FP16 for the float parts
    assert not any("calibration" in k for k in int8)  # QDQ: the scales are in the graph
    assert fp32["trt_engine_cache_path"] != int8["trt_engine_cache_path"]  # another engine, another key
    assert set(fp32) | set(int8) <= TRT_OPTION_NAMES and set(ep_context_options(tmp_path / "x.onnx")) <= TRT_OPTION_NAMES
    with pytest.raises(ProviderError, match="precision must be one of"):
        tensorrt_options(cfg, SHA, "10.3.0", precision="int4")


def test_ep_context_options():
    assert ep_context_options(tmp := __import__("pathlib").Path("/c/k/omniunet_ctx.onnx")) == {
        "trt_dump_ep_context_model": "1", "trt_ep_context_file_path": str(tmp), "trt_ep_context_embed_mode": "1"}


def prebuilt(tmp_path, **over):
    cfg = TensorRTConfig(cache_dir=tmp_path)
    engine = PrebuiltEngine(tensorrt_engine_folder(cfg, SHA, "10.3.0"))
    engine.folder.mkdir(parents=True)
    engine.context_model.write_bytes(b"ctx")
    rec = dict(model_sha256=SHA, trt_version="10.3.0", options=tensorrt_key_options(cfg),
               metadata={contract.KEY_PRECISION: "fp32"}, build_s=312.0)
    rec.update(over)
    engine.write_record(BuildRecord(**rec))
    return cfg, engine


def test_a_valid_prebuilt_engine_is_loaded_with_its_metadata(tmp_path, caplog):
    cfg, engine = prebuilt(tmp_path)
    with caplog.at_level(logging.INFO, logger="omniunet_edge.engines"):
        path, meta = choose_model_file(tmp_path / "m.onnx", engine, SHA, "10.3.0", tensorrt_key_options(cfg))
    assert path == engine.context_model and meta == {contract.KEY_PRECISION: "fp32"}
    assert "built in 312 s" in caplog.records[-1].getMessage()


@pytest.mark.parametrize("over,now,reason", [
    ({"model_sha256": "cd" * 32}, {}, "another model file"),
    ({"trt_version": "8.6.1"}, {}, "TensorRT 8.6.1, this is 10.3.0"),
    ({"options": ("fp16=False",)}, {}, "built with options"),
    ({}, {"trt_version": "10.4.0"}, "this is 10.4.0"),
])
def test_a_stale_prebuilt_engine_falls_back_with_one_line(tmp_path, caplog, over, now, reason):
    cfg, engine = prebuilt(tmp_path, **over)
    with caplog.at_level(logging.WARNING, logger="omniunet_edge.engines"):
        path, meta = choose_model_file(tmp_path / "m.onnx", engine, SHA, now.get("trt_version", "10.3.0"),
                                       tensorrt_key_options(cfg))
    assert path == tmp_path / "m.onnx" and meta is None
    assert len(caplog.records) == 1 and "stale" in caplog.records[0].getMessage()
    assert reason in caplog.records[0].getMessage() and "\n" not in caplog.records[0].getMessage()


def test_missing_or_garbled_record(tmp_path, caplog):
    cfg, engine = prebuilt(tmp_path)
    engine.record_path.write_text("{not json")
    assert engine.record() is None
    with caplog.at_level(logging.WARNING, logger="omniunet_edge.engines"):
        path, _ = choose_model_file(tmp_path / "m.onnx", engine, SHA, "10.3.0", tensorrt_key_options(cfg))
    assert path == tmp_path / "m.onnx" and "no readable build record" in caplog.records[0].getMessage()
    caplog.clear()
    nothing = PrebuiltEngine(tmp_path / "none")
    assert choose_model_file(tmp_path / "m.onnx", nothing, SHA, "10.3.0", ()) == (tmp_path / "m.onnx", None)
    assert not caplog.records  # no prebuilt engine at all: nothing to say


def test_build_watch_never_looks_hung(caplog):
    with caplog.at_level(logging.WARNING, logger="omniunet_edge.engines"):
        with build_watch("the TensorRT engine of m.onnx", last_s=300.0, heartbeat_s=0.05) as w:
            time.sleep(0.2)
    msgs = [r.getMessage() for r in caplog.records]
    assert "the last build on this device took 300 s" in msgs[0]
    assert sum(m.startswith("still building") for m in msgs) >= 2
    assert msgs[-1].startswith("built the TensorRT engine of m.onnx in") and w["seconds"] >= 0.2


def test_read_metadata_without_loading_the_graph(small_onnx, tmp_path):
    want = {p.key: p.value for p in onnx.load(str(small_onnx), load_external_data=False).metadata_props}
    assert read_metadata(small_onnx) == want and contract.KEY_CONTRACT in want
    (tmp_path / "junk.onnx").write_bytes(b"\xff" * 64)
    with pytest.raises(ModelError, match="cannot read the metadata"):
        read_metadata(tmp_path / "junk.onnx")
    data = small_onnx.read_bytes()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="cannot read the metadata"):
        read_metadata(tmp_path / "cut.onnx")


def test_opsets_read_without_the_onnx_package(small_onnx, tmp_path):
    """onnxfile's opset reader agrees with onnx's own parse, and foreign_format names no
    real export."""
    from omniunet_edge.onnxfile import foreign_format, opsets

    m = onnx.load(str(small_onnx), load_external_data=False)
    assert opsets(small_onnx) == {("" if o.domain == "ai.onnx" else o.domain): o.version for o in m.opset_import}
    assert opsets(small_onnx)[""] == contract.DEFAULT_OPSET and foreign_format(small_onnx) is None
    (tmp_path / "p.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(32))
    assert foreign_format(tmp_path / "p.png") == "a PNG image"


def test_tensorrt_plan_on_a_real_file(small_onnx, tmp_path, caplog):
    """The decision a TensorRT session is built from, on this CPU: options by precision,
    the prebuilt EP-context model when valid, the source file when stale."""
    from omniunet_edge.session import tensorrt_plan

    cfg = TensorRTConfig(cache_dir=tmp_path)
    plan = tensorrt_plan(small_onnx, cfg)
    assert plan.load_path == small_onnx and plan.builds and "trt_int8_enable" not in plan.options
    assert plan.metadata[contract.KEY_PRECISION] == "fp32"
    dump = tensorrt_plan(small_onnx, TensorRTConfig(cache_dir=tmp_path, dump_ep_context=True))
    assert dump.options["trt_dump_ep_context_model"] == "1"
    assert dump.options["trt_ep_context_file_path"] == str(dump.engine.context_model)
    assert dump.engine.folder == __import__("pathlib").Path(dump.options["trt_engine_cache_path"])
    # The prebuild's record and context model (what ORT would write), then a new session:
    dump.engine.folder.mkdir(parents=True)
    dump.engine.context_model.write_bytes(b"engine")
    dump.after_build(42.0)
    again = tensorrt_plan(small_onnx, cfg)
    assert again.load_path == dump.engine.context_model and not again.builds
    assert again.metadata == plan.metadata  # the contract comes from the record
    # The model file changes: the prebuilt engine is stale, one line, and a normal build.
    changed = tmp_path / "changed.onnx"
    m = onnx.load(str(small_onnx))
    m.doc_string = "re-exported"
    onnx.save(m, str(changed))
    with caplog.at_level(logging.WARNING, logger="omniunet_edge.engines"):
        other = tensorrt_plan(changed, cfg)
    assert other.load_path == changed  # another sha256: another key, no prebuilt engine
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x07garbage")
    with pytest.raises(ModelError):
        tensorrt_plan(tmp_path / "junk.onnx", cfg)


def test_int8_model_plan_sets_the_flag(small_onnx, tmp_path):
    from omniunet_edge.session import tensorrt_plan

    m = onnx.load(str(small_onnx))
    for p in m.metadata_props:
        if p.key == contract.KEY_PRECISION:
            p.value = "int8"
    onnx.save(m, str(tmp_path / "q.onnx"))
    plan = tensorrt_plan(tmp_path / "q.onnx", TensorRTConfig(cache_dir=tmp_path))
    assert plan.options["trt_int8_enable"] == "1" and "int8=True" in plan.key
