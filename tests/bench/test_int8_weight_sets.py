"""``benchmarks/int8_weight_sets.py`` end to end on the reduced architecture: the rows it
writes are the ones the INT8 table and the speed/agreement plot read, and the graphs it keeps
are what the harness can time."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("torch", reason="benchmarks/int8_weight_sets.py needs torch (the export extra)")

from omniunet_bench import plot, table  # noqa: E402

from .scripts import load  # noqa: E402


def _script():
    return load("int8_weight_sets")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    mod = _script()
    tmp = tmp_path_factory.mktemp("sets")
    out, keep = tmp / "int8" / "rows.json", tmp / "keep"
    out.parent.mkdir()
    # Target 0: what a set reaches is the host's INT8 kernels'; the rows' contract is tested.
    assert mod.main(["--small", "--sets", "outlier", "--runs", "1", "--target", "0", "--json", str(out),
                     "--keep", str(keep)]) == 0
    return json.loads(out.read_text()), keep, tmp


def test_rows_and_kept_graphs(run):
    from omniunet_edge.contract import ModelInfo, sha256_file
    from omniunet_edge.engines import read_metadata

    rows, keep, _ = run
    (r,) = rows
    from omniunet_export.measure import engines_here, host_kernels
    from omniunet_export.precision import gate_frames, label_agreement

    assert r["set"] == "outlier" and r["architecture"] == "small" and r["size"] == [72, 104]
    assert r["target"] == 0.0 and r["met"] and r["kept_nodes"] == 0 and r["agreement_weights_only"] is None
    assert r["agreement"]["mean"] == r["agreement_full"]["mean"] and r["kernels"] == host_kernels()
    fp32, int8 = keep / "outlier_fp32.onnx", keep / "outlier_int8.onnx"
    held = gate_frames(fp32, 72, 104)[1]
    assert list(label_agreement(fp32, int8, held).per_frame) == r["agreement"]["per_frame"]
    for precision in ("fp32", "int8", "fp16"):
        path = keep / f"outlier_{precision}.onnx"
        assert ModelInfo.from_metadata(read_metadata(path)).precision == precision
        sha = r["fp16"]["sha256"] if precision == "fp16" else r["sha256"][precision]
        assert sha == sha256_file(path)
    assert (keep / "outlier.pt").is_file()
    assert r["fp16"]["met"] and r["fp16"]["agreement"]["mean"] >= r["fp16"]["target"] == 0.995
    ms = r["ms_per_frame"]
    on_openvino = "openvino" in engines_here()  # the FP32 and INT8 graphs on OpenVINO too
    assert set(ms) == {"fp32", "int8", "torch eager"} | ({"fp32 openvino", "int8 openvino"} if on_openvino else set())
    assert r["fp16"]["ms_per_frame"] > 0
    if on_openvino:
        ov = r["openvino"]
        assert len(ov["agreement"]["per_frame"]) == len(held) and ov["met"] == (ov["agreement"]["mean"] >= r["target"])
        assert r["int8_openvino_vs_torch"] == ms["int8 openvino"] / ms["torch eager"]
    else:
        assert r["openvino"] is None and r["int8_openvino_vs_torch"] is None
    assert r["int8_vs_torch"] == ms["int8"] / ms["torch eager"] and r["int8_vs_fp32"] == ms["int8"] / ms["fp32"]


def test_the_table_and_the_plot_read_them(run):
    rows, _, tmp = run
    loaded = table.load_weight_set_rows(tmp)
    assert [r for _, r in loaded] == rows
    line = table.render_int8(loaded).splitlines()[2]
    assert line.startswith(f"| rows.json | {rows[0]['host']} | {rows[0]['kernels']} | outlier (small) | 72x104 | ")
    host, points, target = plot.collect([], loaded, host=rows[0]["host"])
    assert target == rows[0]["target"]
    assert {p.variant for p in points} == {"ORT FP32 (weight-set run)", "ORT INT8 (weight-set run)",
                                          "ORT FP16 (weight-set run)"}


def test_the_kept_int8_graph_in_the_harness(run, capsys):
    """The README's harness line for a kept graph: the precision comes from the model's
    metadata, the baseline loads the checkpoint it was exported from."""
    from omniunet_bench import cli
    from omniunet_bench.records import BenchRecord

    _, keep, tmp = run
    out = tmp / "record.json"
    rc = cli.main(["--device", "cpu", "--model", str(keep / "outlier_int8.onnx"), "--checkpoint",
                   str(keep / "outlier.pt"), "--baseline", "torch", "--iterations", "1", "--warmup", "0",
                   "--settle", "0", "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    rec = BenchRecord.from_json(out.read_text())
    assert rec.model.precision == "int8" and rec.baseline is not None
    rc = cli.main(["--device", "cpu", "--model", str(keep / "outlier_int8.onnx"), "--precision", "fp32"])
    assert rc == 1 and capsys.readouterr().err.strip().splitlines()[-1] == (
        "omniunet-bench: --precision fp32: outlier_int8.onnx is an int8 model (it offers int8 only); leave"
        " --precision out, or export the model at fp32")


def test_a_set_from_a_checkpoint_file(run):
    """``--checkpoint NAME=PATH``: the weights of the file, checked and exported as the export
    does; the kept outlier checkpoint gives the outlier row's fully quantised agreement."""
    from omniunet_edge.contract import sha256_file

    rows, keep, tmp = run
    mod = _script()
    out = tmp / "from_file.json"
    ckpt = keep / "outlier.pt"
    assert mod.main(["--small", "--sets", "", "--checkpoint", f"again={ckpt}", "--target", "0",
                     "--no-search", "--no-fp16", "--no-torch", "--runs", "1", "--json", str(out)]) == 0
    (r,) = json.loads(out.read_text())
    assert r["set"] == "again" and r["seed"] is None
    assert r["checkpoint"] == {"path": str(ckpt), "sha256": sha256_file(ckpt)}
    assert r["agreement_full"]["mean"] == rows[0]["agreement_full"]["mean"]
    assert r["kept_nodes"] == 0 and r["fp16"] is None and "torch eager" not in r["ms_per_frame"]


@pytest.mark.parametrize("spec, message", [("nosep", "--checkpoint: NAME=PATH, not 'nosep'"),
                                           ("timm=x.pt", "the name 'timm' is taken"),
                                           ("mine=/nonexistent.pt", "no such file /nonexistent.pt")])
def test_bad_checkpoint_arguments(spec, message, capsys):
    with pytest.raises(SystemExit) as exc:
        _script().main(["--small", "--checkpoint", spec])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_op_profile_splits_the_int8_graph_by_op_type(run, tmp_path, capsys):
    """``benchmarks/op_profile.py`` on the kept graphs: the INT8 graph opened as the runtime
    opens it runs integer MatMuls and dequantises, the FP32 one neither; the JSON is what it
    printed."""
    _, keep, _ = run
    prof = load("op_profile")
    fp32, int8 = keep / "outlier_fp32.onnx", keep / "outlier_int8.onnx"
    out = tmp_path / "ops.json"
    assert prof.main([str(fp32), str(int8), "--runs", "2", "--json", str(out)]) == 0
    ops = json.loads(out.read_text())
    q, f = ops[str(int8)], ops[str(fp32)]
    assert {"MatMulIntegerToFloat", "DequantizeLinear"} <= set(q) and not {"MatMulIntegerToFloat", "DequantizeLinear"} & set(f)
    assert "Gemm" not in q  # the session rule: no MatMulAddFusion on a QDQ graph
    assert all(ms >= 0 and nodes >= 1 for ms, nodes in (*q.values(), *f.values()))
    text = capsys.readouterr().out
    assert text.startswith(f"{fp32.name}: ") and f"\n{int8.name}: " in text and "MatMulIntegerToFloat" in text
