"""The speed/agreement plot and the INT8 weight-set table: points and rows from the records,
nothing typed by hand."""

from __future__ import annotations

import json

import cv2
import pytest

from omniunet_bench import bench, plot, table
from omniunet_bench.records import BenchRecord

RESULTS = bench.RESULTS
XEON = "Intel(R) Xeon(R) Processor"


def row(name: str, met: bool, host: str = XEON, sha_int8: str = "i" * 64, sha_fp32: str = "f" * 64) -> dict:
    """A weight-set row as ``benchmarks/int8_weight_sets.py`` writes it (the keys read here)."""
    return {
        "set": name, "architecture": "published", "size": [720, 900], "target": 0.99, "met": met,
        "method": "percentile", "agreement_full": {"mean": 0.9057, "worst": 0.9050},
        "agreement_weights_only": 0.95, "agreement": {"mean": 0.9685 if not met else 0.9921, "worst": 0.968},
        "ms_per_frame": {"fp32": 1200.0, "int8": 900.0}, "kept_nodes": 85, "n_nodes": 175,
        "export_s": {"total": 337.4}, "peak_rss_mb": {"int8": 7514.2}, "host": host,
        "sha256": {"fp32": sha_fp32, "int8": sha_int8},
        "fp16": {"agreement": {"mean": 0.9981, "worst": 0.9977}, "target": 0.995, "met": True, "sha256": "h" * 64,
                 "ms_per_frame": 700.0},
    }


def test_points_of_a_peer_record_and_weight_set_rows():
    records = [(p.name, BenchRecord.from_json(p.read_text())) for p in sorted(RESULTS.glob("*.json"))]
    peer_rec = [(n, r) for n, r in records if r.peers and r.model.precision == "fp32" and r.baseline is not None
                and (r.ours_engine is None or r.ours_engine.engine == "onnxruntime")]
    assert peer_rec, "the recorded peer run"
    name, rec = peer_rec[-1]  # the newest FP32 one: an older record of the same file is not drawn
    host = rec.host.cpu_model
    rows = [("a.json", row("timm", met=False, host=host)), ("b.json", row("timm", met=True, host="AMD EPYC"))]
    drawn, points, target = plot.collect(records, rows, host=host)
    assert drawn == host and target == 0.99
    by = {(p.variant, p.source): p for p in points}
    ours = by[("ORT FP32", name)]
    assert ours.ms == rec.ours.mean_ms and ours.agreement == 1.0 and ours.weights == plot.UNTRAINED
    assert by[(plot.TORCH, name)].ms == rec.baseline.stats.mean_ms
    for p in (p for p in rec.peers if p.stats is not None):  # a skipped peer has nothing to draw
        pt = by[(f"peer {p.name} ({p.precision})", name)]
        assert (pt.ms, pt.agreement) == (p.stats.mean_ms, p.label_agreement)
    int8 = by[("ORT INT8 (weight-set run)", "a.json")]
    assert int8.refused and int8.agreement == 0.9685 and int8.ms == 900.0 and int8.weights == "timm"
    fp16 = by[("ORT FP16 (weight-set run)", "a.json")]
    assert not fp16.refused and (fp16.ms, fp16.agreement) == (700.0, 0.9981)
    assert not any(p.source == "b.json" for p in points)  # another host's row is not drawn
    _, points, _ = plot.collect(records, [("z.json", row("timm", met=True, host=host)), *rows], host=host)
    assert {p.source for p in points if "weight-set" in p.variant} == {"z.json"}  # the newer row (by name) of the set
    assert all(r.host.cpu_model == host for n, r in records if any(p.source == n for p in points))
    # ours ran another engine (device="auto"'s choice): drawn as that variant, at what it measured against ORT
    auto = [(n, r) for n, r in records if r.ours_engine is not None and r.ours_engine.engine == "openvino"]
    assert auto, "the recorded run of ours on OpenVINO"
    name, rec = auto[-1]
    _, points, _ = plot.collect(records, [], host=rec.host.cpu_model)
    by = {(p.variant, p.source): p for p in points}
    oe = rec.ours_engine
    pt = by[(f"ours: openvino {oe.precision} (auto)", name)]
    assert (pt.ms, pt.agreement) == (rec.ours.mean_ms, oe.label_agreement) and ("ORT FP32", name) not in by


def test_an_int8_record_takes_its_rows_agreement_and_weight_set():
    rec = BenchRecord.from_json(next(p for p in sorted(RESULTS.glob("*.json"))
                                     if BenchRecord.from_json(p.read_text()).model.precision == "int8").read_text())
    host = rec.host.cpu_model
    r = row("kaiming", met=True, host=host, sha_int8=rec.model.sha256)
    _, points, _ = plot.collect([("int8.json", rec)], [("rows.json", r)], host=host)
    ours = [p for p in points if p.source == "int8.json" and p.variant == "ORT INT8"]
    assert len(ours) == 1 and ours[0].agreement == 0.9921 and ours[0].weights == "kaiming" and not ours[0].refused
    refused = row("kaiming", met=False, host=host, sha_int8=rec.model.sha256)
    _, points, _ = plot.collect([("int8.json", rec)], [("rows.json", refused)], host=host)
    assert [p.refused for p in points if p.source == "int8.json" and p.variant == "ORT INT8"] == [True]
    # Of two records of one file, the newer is drawn.
    _, points, _ = plot.collect([("2.json", rec), ("1.json", rec)], [("rows.json", r)], host=host)
    assert {p.source for p in points if p.variant in ("ORT INT8", plot.TORCH)} == {"2.json"}
    # Without a row for its file, an INT8 record has no agreement to draw: only its baseline is.
    _, points, _ = plot.collect([("int8.json", rec)], [], host=host)
    assert [p.variant for p in points] == [plot.TORCH]


def test_unknown_host_is_refused():
    with pytest.raises(SystemExit, match="no record from a host matching 'Jetson AGX'"):
        plot.collect([], [("a.json", row("timm", met=True))], host="Jetson AGX")


def test_render_writes_the_png(tmp_path):
    pytest.importorskip("matplotlib")
    points = [plot.Point("timm", "ORT FP32", 1200.0, 1.0, "a"), plot.Point("timm", "ORT INT8", 900.0, 0.968, "a", True)]
    out = plot.render(points, XEON, 0.99, tmp_path / "p.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (720, 1440, 3)


def test_update_plot_without_matplotlib_is_one_line(monkeypatch, capsys, tmp_path):
    import builtins

    real = builtins.__import__

    def no_matplotlib(name, *a, **k):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError("No module named 'matplotlib'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    assert plot.update_plot(RESULTS, tmp_path / "p.png") is None
    assert capsys.readouterr().err.strip().splitlines() == [
        "omniunet-bench: the speed/agreement plot needs matplotlib (pip install '.[bench]' in the omniunet-edge checkout); not drawn"]
    assert not (tmp_path / "p.png").exists()


def test_int8_table_rows(tmp_path):
    (tmp_path / "int8").mkdir()
    (tmp_path / "int8" / "x.json").write_text(json.dumps([row("timm", met=False), row("outlier", met=True)]))
    rows = table.load_weight_set_rows(tmp_path)
    text = table.render_int8(rows)
    lines = text.splitlines()
    assert len(lines) == 4
    assert lines[2] == (f"| x.json | {XEON} | - | timm (published) | 720x900 | percentile | 90.57 % | 95.00 % | 96.85 %"
                        " (96.80 %) | refused (99 %) | 1200 | 900 | - | 0.750 | - | 85/175 | - | 337 | 7514"
                        " | 99.81 % (met) | 700 | - |")
    assert "| met (99 %) |" in lines[3] and "99.21 %" in lines[3]
    ov = {**row("outlier", met=True), "openvino": {"agreement": {"mean": 0.9994, "worst": 0.9981}, "met": True}}
    ov["ms_per_frame"] = {**ov["ms_per_frame"], "int8 openvino": 450.0, "torch eager": 1000.0}
    assert table._openvino(ov) == "99.94 % (99.81 %, met), 450 ms, 0.450"
    assert table._openvino({**ov, "openvino": None}) == "-"


def test_int8_table_extended_cell():
    trial = {"mean": 0.9998, "worst": 0.9998}
    cells = [table._extended(e) for e in (
        None, {"trial": None, "kept": False, "ms": {}, "skipped": "off"},
        {"trial": trial, "kept": True, "ms": {"int8 full": 736.2, "int8 extended": 606.4}},
        {"trial": trial, "kept": False, "ms": {"int8 full": 700.0, "int8 extended": 710.0}},
        {"trial": {"mean": 0.95, "worst": 0.94}, "kept": False, "ms": {}})]
    assert cells == ["-", "-", "kept: 606 vs 736 ms", "not kept (99.98 %, 710 vs 700 ms)", "not kept (95.00 %)"]


def test_readme_int8_table_is_current():
    readme = (RESULTS.parent / "README.md").read_text()
    between = readme[readme.index(table.INT8_BEGIN) + len(table.INT8_BEGIN) + 1: readme.index(table.INT8_END)]
    assert between == table.render_int8(table.load_weight_set_rows(RESULTS)) + "\n"


def test_weight_set_runs_in_the_harness():
    """A harness record of a weight set's graph gets its row's weight set and agreement; a
    record of any other file is not in that table."""
    records = [(p.name, BenchRecord.from_json(p.read_text())) for p in sorted(RESULTS.glob("*.json"))]
    name, rec = next((n, r) for n, r in records if r.model.precision == "int8" and r.baseline is not None)
    rows = [("rows.json", row("kaiming", met=False, sha_int8=rec.model.sha256))]
    lines = table.render_weight_set_runs([(name, rec), *[(n, r) for n, r in records if n != name]], rows).splitlines()
    ratio = rec.ratios.get(bench.Ratio.OURS_OVER_BASELINE)
    assert lines[2:] == [f"| {name} | kaiming | int8 | 96.85 % | refused | {rec.baseline.stats.mean_ms:.1f}"
                         f" | {rec.ours.mean_ms:.1f} | {ratio:.3f} |"]


def test_readme_weight_set_runs_table_is_current():
    readme = (RESULTS.parent / "README.md").read_text()
    between = readme[readme.index(table.SETS_BEGIN) + len(table.SETS_BEGIN) + 1: readme.index(table.SETS_END)]
    assert between == table.render_weight_set_runs(table.load_records(RESULTS),
                                                   table.load_weight_set_rows(RESULTS)) + "\n"


def test_weight_bits_table_rows(tmp_path):
    (tmp_path / "weight_bits").mkdir()
    rows = [{"set": "kaiming", "architecture": "published", "size": [720, 900], "weights_rounded": 94,
             "agreement": {"8": {"mean": 0.9149, "worst": 0.91}, "12": {"mean": 0.9944, "worst": 0.99},
                           "fp16w": {"mean": 0.9971, "worst": 0.997}}},
            {"set": "timm", "architecture": "small", "size": [72, 104], "weights_rounded": 59,
             "agreement": {"10": {"mean": 0.99, "worst": 0.98}, "fp16w": {"mean": 1.0, "worst": 1.0},
                           "gptq8": {"mean": 0.9764, "worst": 0.97}}}]
    (tmp_path / "weight_bits" / "b.json").write_text(json.dumps(rows))
    lines = table.render_weight_bits(table.load_weight_bits_rows(tmp_path)).splitlines()
    assert lines[0] == ("| record | weights | size | weights rounded | 8-bit | 10-bit | 12-bit | FP16 weights"
                        " | 8-bit, MatMuls by GPTQ |")
    assert lines[2:] == ["| b.json | kaiming (published) | 720x900 | 94 | 91.49 % | - | 99.44 % | 99.71 % | - |",
                         "| b.json | timm (small) | 72x104 | 59 | - | 99.00 % | - | 100.00 % | 97.64 % |"]


def test_readme_weight_bits_table_is_current():
    readme = (RESULTS.parent / "README.md").read_text()
    between = readme[readme.index(table.BITS_BEGIN) + len(table.BITS_BEGIN) + 1: readme.index(table.BITS_END)]
    assert between == table.render_weight_bits(table.load_weight_bits_rows(RESULTS)) + "\n"


def test_each_marker_means_one_variant():
    """A marker stands for one variant only (the plot had ten shapes for twelve variants, so a
    circle meant two); weight sets are colours, never a marker."""
    variants = [f"variant {i}" for i in range(len(plot.MARKERS) + 5)]
    markers = plot.variant_markers(variants)
    assert len(set(markers.values())) == len(variants)
    assert [markers[v] for v in variants[: len(plot.MARKERS)]] == list(plot.MARKERS)
