"""The benchmark harness logic: statistics, interleaving, profiles, host detection, FLOP
counting, the JSON record and its table. No timed assertions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from omniunet_bench import bench, cli, table
from omniunet_bench.flops import count_graph, roofline
from omniunet_bench.host import Host, check_host, detect_host
from omniunet_bench.profiles import BenchError, Mode, load_profile
from omniunet_bench.records import BenchRecord, Ratio
from omniunet_bench.stats import pair_ratio, summarize


def test_summarize():
    s = summarize([1.0, 2.0, 3.0, 4.0])
    assert s["n"] == 4 and s["mean_ms"] == 2.5 and s["p50_ms"] == 2.5
    assert s["min_ms"] == 1.0 and s["max_ms"] == 4.0
    assert s["std_ms"] == pytest.approx(math.sqrt(1.25)) and s["fps"] == 400.0
    assert s["p90_ms"] == pytest.approx(3.7) and s["p99_ms"] == pytest.approx(3.97)
    with pytest.raises(ValueError):
        summarize([])


def test_pair_ratio_is_median_of_pairs():
    assert pair_ratio([2.0, 4.0, 6.0], [1.0, 2.0, 2.0]) == 2.0
    # One slow outlier pair does not move it, unlike a ratio of means.
    assert pair_ratio([1.0, 1.0, 1.0, 50.0], [1.0, 1.0, 1.0, 1.0]) == 1.0
    with pytest.raises(ValueError):
        pair_ratio([1.0], [1.0, 2.0])


def test_interleave_alternates_and_drops_warmup():
    calls, rounds = [], []
    sides = [lambda: calls.append("A") or float(len(calls)), lambda: calls.append("B") or float(len(calls))]
    a, b = bench.interleave(sides, iterations=3, warmup=2, settle_s=0.0, progress=rounds.append)
    assert calls == ["A", "B"] * 5
    assert a == [5.0, 7.0, 9.0] and b == [6.0, 8.0, 10.0]
    assert rounds == [0, 1, 2, 3, 4]


def test_profiles_from_data_files():
    orin = load_profile("orin")
    assert orin.paper_ms == 673.0 and orin.default_mode == "15W"
    m15, m25 = orin.mode("15W"), orin.mode("25W")
    assert (m15.gpu_clock_mhz, m15.fp32_tflops, m15.fp16_tensor_tflops, m15.memory_gbs) == (625, 1.28, 10.0, 68.0)
    assert (m25.gpu_clock_mhz, m25.memory_gbs) == (1020, 102.0)
    assert m15.peak_tflops("fp16") == 10.0 and m15.peak_tflops("fp32") == 1.28
    rtx = load_profile("rtx2070")
    assert rtx.paper_ms == 137.5
    assert (rtx.mode().fp32_tflops, rtx.mode().fp16_tensor_tflops, rtx.mode().memory_gbs) == (7.5, 59.7, 448.0)
    for p in (orin, rtx, load_profile("cpu")):
        assert p.sources and all("NVIDIA" in s or "measured" in s for s in p.sources[:1])
    with pytest.raises(BenchError, match="modes"):
        orin.mode("7W")
    with pytest.raises(BenchError, match="unknown device profile"):
        load_profile("a100")


def _write(root: Path, rel: str, text: str | bytes) -> None:
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(text if isinstance(text, bytes) else text.encode())


@pytest.fixture
def fake_orin(tmp_path) -> Path:
    _write(tmp_path, "proc/device-tree/model", b"NVIDIA Jetson Orin Nano Engineering Reference Developer Kit Super\x00")
    _write(tmp_path, "proc/cpuinfo", "processor\t: 0\nCPU part\t: 0xd42\n\nprocessor\t: 1\nCPU part\t: 0xd42\n")
    _write(tmp_path, "var/lib/nvpmodel/status", "pmode:0000\n")
    _write(tmp_path, "etc/nvpmodel.conf", "< POWER_MODEL ID=0 NAME=15W >\nCPU_ONLINE CORE_0 1\n< POWER_MODEL ID=1 NAME=7W >\n")
    _write(tmp_path, "sys/class/devfreq/17000000.gpu/min_freq", "624750000\n")
    _write(tmp_path, "sys/class/devfreq/17000000.gpu/max_freq", "624750000\n")
    return tmp_path


def test_detect_jetson(fake_orin):
    h = detect_host(fake_orin)
    assert h.jetson_model.startswith("NVIDIA Jetson Orin Nano")
    assert h.cpu_model == "ARM CPU part 0xd42" and h.cpu_count == 2
    assert h.power_mode == "15W" and h.clocks_locked is True
    assert check_host(load_profile("orin"), h, allow_mismatch=False) is True
    (fake_orin / "sys/class/devfreq/17000000.gpu/min_freq").write_text("306000000\n")
    assert detect_host(fake_orin).clocks_locked is False


def test_detect_x86_and_refuse_orin(tmp_path):
    _write(tmp_path, "proc/cpuinfo", "processor\t: 0\nmodel name\t: AMD EPYC 7B13\n\nprocessor\t: 1\nmodel name\t: AMD EPYC 7B13\n")
    h = detect_host(tmp_path, gpu_name="")
    assert (h.cpu_model, h.cpu_count, h.jetson_model, h.power_mode) == ("AMD EPYC 7B13", 2, None, None)
    with pytest.raises(BenchError, match=r"--device orin measures a NVIDIA Jetson Orin Nano 8 GB, but this host is: .*AMD EPYC 7B13"):
        check_host(load_profile("orin"), h, allow_mismatch=False)
    assert check_host(load_profile("orin"), h, allow_mismatch=True) is False
    assert check_host(load_profile("cpu"), h, allow_mismatch=False) is True
    rtx = Host("x", 8, gpu_name="NVIDIA GeForce RTX 2070 SUPER")
    assert check_host(load_profile("rtx2070"), rtx, allow_mismatch=False) is True


def _model(nodes, inputs, outputs, inits=()):
    g = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(inits))
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 20)])


def _vi(name, shape):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def _init(name, shape):
    return helper.make_tensor(name, TensorProto.FLOAT, shape, np.zeros(shape, np.float32).ravel().tolist())


def test_flops_of_small_graphs_by_hand():
    m = _model(
        [helper.make_node("MatMul", ["x", "w"], ["y"]),
         helper.make_node("Add", ["y", "b"], ["z"]),
         helper.make_node("Reshape", ["z", "s"], ["r"])],
        [_vi("x", [1, 2, 3])], [_vi("r", [8])],
        [_init("w", [3, 4]), _init("b", [4]),
         helper.make_tensor("s", TensorProto.INT64, [1], [8])],
    )
    costs = {c.op: c for c in count_graph(m)}
    assert costs["MatMul"].flops == 2 * 2 * 4 * 3
    assert costs["MatMul"].bytes == 4 * (6 + 12 + 8)
    assert costs["Add"].flops == 8 and costs["Reshape"].bytes == 0
    assert count_graph(m, "fp16")[0].bytes == 2 * (6 + 12 + 8)

    conv = _model(
        [helper.make_node("Conv", ["x", "w", "b"], ["y"], pads=[1, 1, 1, 1]),
         helper.make_node("ConvTranspose", ["y", "wt"], ["z"], strides=[2, 2])],
        [_vi("x", [1, 2, 5, 5])], [_vi("z", [1, 3, 10, 10])],
        [_init("w", [4, 2, 3, 3]), _init("b", [4]), _init("wt", [4, 3, 2, 2])],
    )
    c = {x.op: x for x in count_graph(conv)}
    assert c["Conv"].flops == 2 * (4 * 5 * 5) * (2 * 3 * 3) + 4 * 5 * 5
    assert c["ConvTranspose"].flops == 2 * (4 * 5 * 5) * (3 * 2 * 2)
    p = roofline(list(c.values()), Mode("m", fp32_tflops=1e-9, memory_gbs=1e-9))  # 1 kFLOP/s, 1 B/s
    by_hand = sum(max(x.flops / 1e3, x.bytes / 1.0) for x in c.values())
    assert p.lower_bound_ms == pytest.approx(by_hand * 1e3)
    assert p.gflop == pytest.approx((c["Conv"].flops + c["ConvTranspose"].flops) / 1e9)


def test_published_network_counts_about_170_gflop(reference_onnx):
    # 128x160 of the published network scales to 720x900 by pixel count: about 170 GFLOP.
    proj = roofline(count_graph(onnx.load(str(reference_onnx[(128, 160)]))), load_profile("orin").mode())
    per_pixel = proj.matrix_gflop / (128 * 160)
    assert 150 < per_pixel * 720 * 900 < 190


def test_record_schema_table_and_format(tiny_720_onnx, tmp_path, monkeypatch):
    pytest.importorskip("torch", reason="the torch-eager baseline needs torch")
    host = Host("test CPU", 2)
    opts = bench.Options(model=tiny_720_onnx, iterations=2, warmup=1, baseline="torch", pipeline=True, settle_s=0.0)
    rec = bench.run_benchmark(load_profile("cpu"), host, opts, ["--device", "cpu"])
    assert isinstance(rec, BenchRecord)
    keys = {"schema", "created", "command", "versions", "host", "on_profile_hardware", "profile", "model", "providers",
            "node_assignment", "protocol", "setup", "ours", "baseline", "control", "pipeline", "ratios", "memory", "projection",
            "ours_engine"}
    d = rec.to_dict()
    assert set(d) == keys and rec.schema == "omniunet-bench/1" and d["schema"] == "omniunet-bench/1"
    assert rec.ours.n == 2 and rec.baseline.stats.n == 2 and rec.pipeline.total.n == 2
    assert set(rec.pipeline.stages) == {"register", "normalise", "infer", "postprocess", "total"}
    assert rec.pipeline.stages["register"].n == 2
    assert set(d["ratios"]) == {"ours_over_baseline_median_pair", "pipeline_over_bare_median_pair"}
    assert set(rec.ratios) == {Ratio.OURS_OVER_BASELINE, Ratio.PIPELINE_OVER_BARE}
    # ours is device="auto"'s choice on this host: ONNX Runtime's CPU provider or the OpenVINO backend, named
    assert rec.providers == {"onnxruntime": ("CPUExecutionProvider",), "openvino": ("OpenVINO:CPU",)}[
        rec.ours_engine.engine] and rec.protocol.interleaved == ("ours", "baseline", "pipeline")
    assert d["providers"] == list(rec.providers) and d["ours_engine"]["engine"] == rec.ours_engine.engine
    assert d["protocol"]["interleaved"] == ["ours", "baseline", "pipeline"]
    assert rec.memory.ours_peak_rss_mb > 0 and rec.memory.baseline.peak_rss_mb > 0
    assert rec.projection.kind.startswith("projection") and rec.projection.gflop > 0
    assert rec.model.untrained is True
    assert json.loads(json.dumps(d)) == d
    assert BenchRecord.from_json(rec.to_json()) == rec
    text = bench.format_table(rec)
    assert "baseline: torch eager fp32, cpu (here)" in text and "roofline PROJECTION (not a measurement)" in text
    assert "ours / baseline (median of per-pair ratios)" in text
    assert "paper: torch eager, orin (reference only)" in text and "673.0" in text

    results = tmp_path / "results"
    results.mkdir()
    monkeypatch.setattr(bench, "RESULTS", results)
    path = bench.write_record(rec)
    readme = tmp_path / "README.md"
    readme.write_text(f"x\n{table.BEGIN}\nold\n{table.END}\ny\n")
    table.update_readme(readme, results)
    out = readme.read_text()
    assert "old" not in out and path.name in out and out.startswith("x\n") and out.endswith("y\n")
    assert f"| {rec.ours.mean_ms:.1f} |" in out
    assert path.read_text() == rec.to_json()


def test_cli_refuses_orin_here_and_fp16_on_fp32(tiny_720_onnx, capsys):
    from omniunet_bench import host as host_mod

    if not host_mod.host_matches(load_profile("orin"), detect_host()):
        assert cli.main(["--device", "orin", "--model", str(tiny_720_onnx)]) == 1
        assert "--allow-mismatch" in capsys.readouterr().err
    assert cli.main(["--device", "cpu", "--model", str(tiny_720_onnx), "--precision", "fp16", "--iterations", "1"]) == 1
    assert "offers fp32 only" in capsys.readouterr().err


def test_no_projection_without_a_peak_for_the_precision():
    """A CPU profile knows only its measured fp32 peak: an int8 graph gets no projection
    (an fp32-peak figure measured 1029 ms against an int8 run of 746 ms: not a bound)."""
    m = Mode("m", fp32_tflops=0.2, memory_gbs=25.0)
    assert m.has_peak("fp32") and not m.has_peak("int8") and not m.has_peak("fp16")
    with pytest.raises(ValueError, match="no int8 peak"):
        roofline([], m, "int8")
    assert roofline([], Mode("m", fp32_tflops=0.2, memory_gbs=25.0, int8_tops=1.0), "int8").lower_bound_ms == 0


def _projection_records():
    here = Path(__file__).parent / "data" / "records"
    return [BenchRecord.from_json(p.read_text()) for p in sorted([*bench.RESULTS.glob("*.json"), *here.glob("*.json")])
            if '"lower_bound_ms"' in p.read_text()]


def test_a_bound_is_never_printed_above_the_latency_beside_it():
    """A roofline from a peak measured on a busy host printed '>= 7470.7 ms' beside a measured
    4892.5 ms. Now: '>=' only at published peaks and never above ours' fastest run; a measured
    peak's figure is called a projection ('not a bound'), and says where it is above."""
    import dataclasses

    from omniunet_bench.records import ROOFLINE_KIND, ROOFLINE_MEASURED_KIND

    records = _projection_records()
    assert any(r.profile.mode == "measured" for r in records) and any(r.profile.mode != "measured" for r in records)
    for rec in records:
        for ms in (rec.projection.lower_bound_ms, rec.ours.min_ms * 1.5, rec.ours.min_ms * 0.5):
            r = dataclasses.replace(rec, projection=dataclasses.replace(rec.projection, lower_bound_ms=ms))
            line = table.projection_line(r)
            assert line in bench.format_table(r) and line.startswith("roofline PROJECTION (not a measurement)")
            if ">=" in line:
                assert ms <= r.ours.min_ms and r.profile.mode != "measured" and r.projection.is_bound
            else:
                assert "projected from" in line and "not a bound" in line
                assert ("above ours' fastest measured" in line) == (ms > r.ours.min_ms)
    # The record says it too: a measured peak makes a projection, a published one a bound.
    assert roofline([], Mode("measured", fp32_tflops=0.2, memory_gbs=25.0)).kind == ROOFLINE_MEASURED_KIND
    assert not roofline([], Mode("measured", fp32_tflops=0.2, memory_gbs=25.0)).is_bound
    assert roofline([], load_profile("orin").mode()).kind == ROOFLINE_KIND
    assert bench.measure_cpu_mode.__defaults__ and bench.measure_cpu_mode(256, 8, 2).peak_measured


def test_readme_pipeline_example_at_the_small_size(small_onnx, capsys):
    """`omniunet-bench --device cpu --baseline torch --pipeline` on a 72x104 model: the
    built-in small rig serves the pipeline (it used to end in two nested tracebacks)."""
    pytest.importorskip("torch", reason="the torch-eager baseline needs torch")
    rc = cli.main(["--device", "cpu", "--model", str(small_onnx), "--baseline", "torch", "--pipeline",
                   "--iterations", "1", "--warmup", "0", "--settle", "0"])
    out = capsys.readouterr().out
    assert rc == 0 and "ours: Segmenter on raw frames (here)" in out


def test_pipeline_without_a_rig_is_one_line(small_onnx, tmp_path, capsys):
    with pytest.raises(BenchError, match=r"128x160 model needs --calibration FILE"):
        bench.pipeline_rig(bench.Options(model=small_onnx, pipeline=True), (128, 160))
    from omniunet_edge.calibration import MARTA

    MARTA.save(tmp_path / "marta.json")
    rc = cli.main(["--device", "cpu", "--model", str(small_onnx), "--pipeline", "--calibration",
                   str(tmp_path / "marta.json"), "--iterations", "1", "--warmup", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and err[-1] == (f"omniunet-bench: --calibration {tmp_path / 'marta.json'} crops frames to"
                                   " 720x900; the model takes 72x104")


def test_worker_failure_is_one_line(tmp_path):
    from omniunet_bench.workers import WorkerError, start_ours

    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(WorkerError, match=r"^ours worker failed to start: .*ModelError: cannot load model") as e:
        start_ours(tmp_path / "junk.onnx", "cpu", False)
    assert "\n" not in str(e.value)


def test_model_with_the_checkpoint_it_came_from(small_state_dict, tmp_path, capsys):
    """`--model M --checkpoint C`: the baseline loads C, which must be the checkpoint M was
    exported from (its SHA-256 in M's metadata); another one is refused before any run."""
    import torch
    from omniunet_export.exporter import export_onnx

    ckpt = tmp_path / "model.pt"
    torch.save({"state_dict": {f"module.{k}": v for k, v in small_state_dict.items()}}, ckpt)
    model = export_onnx(ckpt, tmp_path / "model.onnx", height=72, width=104, verify=False)
    rc = cli.main(["--device", "cpu", "--model", str(model), "--checkpoint", str(ckpt), "--baseline", "torch",
                   "--iterations", "1", "--warmup", "0", "--settle", "0"])
    assert rc == 0 and "baseline" in capsys.readouterr().out
    other = tmp_path / "other.pt"
    torch.save({k: v + 1 if v.is_floating_point() else v for k, v in small_state_dict.items()}, other)
    rc = cli.main(["--device", "cpu", "--model", str(model), "--checkpoint", str(other), "--baseline", "torch"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and err[-1].startswith(f"omniunet-bench: {model} was exported from checkpoint ")
    assert err[-1].endswith(f"not from {other} ({__import__('hashlib').sha256(other.read_bytes()).hexdigest()[:12]});"
                            " the baseline would run another network")


def test_projection_of_a_graph_shape_inference_refuses(small_onnx, tmp_path):
    """An FP16 graph of ONNX Runtime's converter fails ONNX shape inference (a value_info
    keeps float32 where the tensor is float16): the record says there is no projection, the
    run does not end in a traceback (it did, after every round had run). A mode without a
    peak for the precision says so without reading the graph."""
    from omniunet_bench.records import ProjectionUnavailable
    from omniunet_export.precision import convert_fp16

    fp16 = convert_fp16(small_onnx, tmp_path / "fp16.onnx")
    with_peak = Mode("m", fp32_tflops=0.2, memory_gbs=25.0, fp16_tensor_tflops=1.0)
    p = bench.project(fp16, with_peak, "fp16")
    assert isinstance(p, ProjectionUnavailable)
    assert p.reason.startswith("InferenceError: [TypeInferenceError] Inferred elem type differs") and "\n" not in p.reason
    no_peak = bench.project(tmp_path / "missing.onnx", Mode("m", fp32_tflops=0.2, memory_gbs=25.0), "fp16")
    assert isinstance(no_peak, ProjectionUnavailable)
    assert no_peak.reason == "mode m has no fp16 peak; an fp32-peak projection would not bound it"
