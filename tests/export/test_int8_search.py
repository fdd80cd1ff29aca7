"""INT8 that finds its own mixed precision (issue 13), on the reduced architecture at 72x104,
and the independent weight sets it is measured on.

The reduced network with the outlier weight set loses ~7 % of labels to full INT8 (the
published one with the same rule at 128x160: 92.1 % min-max); the search must reach a target
set above what full quantisation achieves, measured here."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from omniunet_edge.errors import ExportError

from ..conftest import SMALL_SIZE

H, W = SMALL_SIZE


@pytest.fixture(scope="module")
def outlier_onnx(tmp_path_factory, small_config):
    """The outlier weight set, wrapped and ``module.``-prefixed as a training script saves
    it, exported at 72x104."""
    from omniunet_export.exporter import export_onnx
    from omniunet_export.weights import outlier_state_dict

    sd = outlier_state_dict(small_config, seed=0)
    ckpt = {"state_dict": {f"module.{k}": v for k, v in sd.items()}}
    return export_onnx(ckpt, tmp_path_factory.mktemp("int8") / "outlier.onnx", height=H, width=W, verify=False)


@pytest.fixture(scope="module")
def frames(outlier_onnx):
    from omniunet_export.precision import gate_frames

    return gate_frames(outlier_onnx, H, W)


@pytest.fixture(scope="module")
def auto(outlier_onnx, frames, tmp_path_factory):
    """``auto`` with an unreachable target and no search: every method is measured."""
    from omniunet_export.int8_search import Int8Options, search_int8

    out = tmp_path_factory.mktemp("auto") / "q.onnx"
    calib, held = frames
    report = search_int8(outlier_onnx, out, calib, held, 1.01, Int8Options(search=False, measure_latency=False))
    return report, out


def test_auto_picks_the_best_measured_method(auto, outlier_onnx, frames):
    from omniunet_export.precision import label_agreement

    report, out = auto
    assert set(report.methods) == {"minmax", "percentile", "entropy"}
    assert "smoothquant" in report.skipped or "smoothquant" in report.methods  # skipped without neural-compressor
    assert report.method == max(report.methods, key=report.methods.get)
    assert report.full.mean == report.methods[report.method] == report.final.mean
    # The graph written is that method's, measured for real.
    assert abs(label_agreement(outlier_onnx, out, frames[1]).mean - report.final.mean) < 1e-9
    assert set(report.calibration_s) == {"minmax", "percentile+entropy"}  # one histogram pass for both
    assert "the mixed-precision search was off" in report.refusal()


def test_search_reaches_a_target_full_quantisation_misses(auto, outlier_onnx, frames, tmp_path):
    from omniunet_export import precision

    full = auto[0].methods["minmax"]
    assert full < 0.96  # full INT8 loses labels on this set
    target = round(full + (1 - full) / 3, 4)  # ~95.2 %
    out = tmp_path / "q.onnx"
    agreement = precision.lower_precision(outlier_onnx, out, "int8", height=H, width=W, min_agreement=target,
                                          int8_calibration="minmax")
    r = agreement.int8
    assert r.searched and r.met and r.method == "minmax" and set(r.methods) == {"minmax"}
    assert agreement.mean >= target > r.full.mean == full
    n_nodes = sum(map(len, r.groups.values()))
    assert 0 < len(r.kept) < len(r.groups) and 0 < len(r.kept_nodes) <= r.max_kept == n_nodes // 2
    assert set(r.kept_nodes) <= {n for ns in r.groups.values() for n in ns}
    # Ranked: every group once, alone or in a stage whose blocks were not ranked one by one.
    assert r.ranking_kind == "measured" and sorted(g for u, _ in r.ranking for g in r.units[u]) == sorted(r.groups)
    assert r.ranking == sorted(r.ranking, key=lambda us: -us[1])
    assert r.final.fp32 == r.kept_nodes and not r.final.simulated
    # The real graph keeps exactly those nodes in FP32: no DequantizeLinear feeds them.
    g = onnx.load(str(out)).graph
    dq = {o for n in g.node if n.op_type == "DequantizeLinear" for o in n.output}
    fed = {n.name: any(i in dq for i in n.input) for n in g.node}
    assert not any(fed[n] for n in r.kept_nodes)
    assert all(fed[n] for ns in r.groups.values() for n in ns if n not in set(r.kept_nodes))
    assert abs(precision.label_agreement(outlier_onnx, out, frames[1]).mean - agreement.mean) < 1e-9
    # What it reports: the kept groups, and their latency.
    text = r.summary()
    assert all(k in text for k in r.kept) and "kept in FP32" in text
    assert {"fp32", "int8 full", "int8"} <= set(r.latency_ms) and set(r.group_cost_ms) == set(r.kept)


def test_refusal_names_the_search_and_its_best(outlier_onnx, tmp_path):
    from omniunet_export import precision

    with pytest.raises(ExportError) as exc:
        precision.lower_precision(outlier_onnx, tmp_path / "q.onnx", "int8", height=H, width=W,
                                  min_agreement=0.99999, int8_calibration="minmax")
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith("int8 graph agrees with FP32 on ") and "(minmax calibration; tried minmax " in msg
    assert "the mixed-precision search (21 groups ranked by measured sensitivity, up to 39 of 79 nodes in FP32" in msg
    assert "reached at best " in msg and msg.endswith("at least 100.00 % is required")
    best = float(msg.split("reached at best ")[1].split(" %")[0])
    full = float(msg.split("agrees with FP32 on ")[1].split(" %")[0])
    assert full < best < 99.999
    with pytest.raises(ExportError, match=r"the mixed-precision search was off; 8-bit weights alone \(activations in"
                                          r" FP32\) agree on \d+\.\d\d %; at least 99.00 % is required"):
        precision.lower_precision(outlier_onnx, tmp_path / "q.onnx", "int8", height=H, width=W,
                                  int8_calibration="minmax", int8_search=False)
    with pytest.raises(ExportError, match="time budget spent"):
        precision.lower_precision(outlier_onnx, tmp_path / "q.onnx", "int8", height=H, width=W,
                                  int8_calibration="minmax", int8_budget_s=0)


def test_weights_alone_are_measured_when_the_target_is_missed(auto, outlier_onnx, frames, tmp_path):
    """The weights-only graph keeps every weight's DequantizeLinear and no activation's
    Q/DQ pair; its agreement is in the report and the refusal, and is what that graph gives."""
    from omniunet_export.int8_search import weights_only_graph
    from omniunet_export.precision import label_agreement

    report, out = auto
    wo = weights_only_graph(out)
    g, full = wo.graph, onnx.load(str(out)).graph
    inits = {i.name for i in g.initializer}
    assert not [n for n in g.node if n.op_type == "QuantizeLinear"]
    weight_dq = [n for n in full.node if n.op_type == "DequantizeLinear" and n.input[0] in inits]
    assert len([n for n in g.node if n.op_type == "DequantizeLinear"]) == len(weight_dq) > 0
    path = tmp_path / "wo.onnx"
    onnx.save(wo, str(path))
    measured = label_agreement(outlier_onnx, path, frames[1])
    assert abs(report.weights_only.mean - measured.mean) < 1e-9
    assert report.full.mean < report.weights_only.mean < 1.0  # weights cost labels; activations cost more
    assert f"8-bit weights alone (activations in FP32) agree on {100 * measured.mean:.2f} %" in report.refusal()
    assert report.to_dict()["weights_only"]["mean"] == report.weights_only.mean


def test_an_explicit_method_is_honoured(outlier_onnx, tmp_path):
    from omniunet_export import precision

    a = precision.lower_precision(outlier_onnx, tmp_path / "q.onnx", "int8", height=H, width=W, min_agreement=0.0,
                                  int8_calibration="percentile")
    assert a.int8.method == "percentile" and list(a.int8.methods) == ["percentile"]
    assert not a.int8.searched and a.int8.skipped == {}
    with pytest.raises(ExportError, match="calibration must be one of minmax, percentile, entropy, auto"):
        precision.lower_precision(outlier_onnx, tmp_path / "q.onnx", "int8", height=H, width=W,
                                  int8_calibration="kl")


def test_the_switchable_graph_reproduces_the_real_graphs(auto, outlier_onnx, frames, tmp_path):
    from omniunet_export.int8_search import (
        HeldOut,
        Simulation,
        calibrate,
        quantisable_groups,
        quantize,
    )

    groups = quantisable_groups(onnx.load(str(outlier_onnx)))
    nodes = [n for ns in groups.values() for n in ns]
    held = HeldOut(outlier_onnx, frames[1])
    caches = calibrate(outlier_onnx, frames[0], ["minmax"], tmp_path)
    full = quantize(outlier_onnx, tmp_path / "full.onnx", "minmax", caches["minmax"])
    sim = Simulation(outlier_onnx, full, nodes, held, tmp_path)
    assert sim.per_frame([]) == held.per_frame(full)  # all quantised: the real graph
    assert min(sim.per_frame(nodes)) >= 0.999  # all FP32: the FP32 graph, up to float rounding
    keep = list(groups["trunk.layers.0.blocks.1"]) + list(groups["up4"])
    part = quantize(outlier_onnx, tmp_path / "part.onnx", "minmax", caches["minmax"], keep)
    assert np.allclose(sim.per_frame(keep), held.per_frame(part), atol=3e-3)  # 0.2 % worst seen


def test_groups_are_modules_and_the_head_stays_out(outlier_onnx):
    from omniunet_export.int8_search import head_and_logits_nodes, quantisable_groups

    model = onnx.load(str(outlier_onnx))
    groups = quantisable_groups(model)
    assert list(groups)[:3] == ["trunk.patch_embed", "trunk.add_patch_embed_0", "trunk.add_patch_embed_1"] or \
        set(list(groups)[:3]) == {"trunk.patch_embed", "trunk.add_patch_embed_0", "trunk.add_patch_embed_1"}
    assert {f"trunk.layers.{i}.blocks.{j}" for i in range(5) for j in range(2)} <= set(groups)
    assert {f"trunk.layers.{i}.downsample" for i in range(4)} | {f"up{k}" for k in range(1, 5)} <= set(groups)
    assert len(groups) == 21 and len(groups["trunk.layers.0.blocks.0"]) == 6 and len(groups["up1"]) == 3
    nodes = [n for ns in groups.values() for n in ns]
    assert len(nodes) == len(set(nodes))
    assert not set(nodes) & set(head_and_logits_nodes(model))
    assert len(quantisable_groups(model, "node")) == len(nodes)


def test_entropy_threshold_is_onnxruntimes():
    from omniunet_export.int8_search import entropy_threshold
    from onnxruntime.quantization.calibrate import HistogramCollector

    rng = np.random.default_rng(0)
    c = HistogramCollector("entropy", False, 512, 128, 99.999, "same")
    data = {"normal": rng.normal(size=20000).astype(np.float32),
            "relu": np.maximum(rng.normal(size=20000), 0).astype(np.float32),
            "outliers": np.concatenate([rng.normal(size=20000), 40 * rng.normal(size=20)]).astype(np.float32)}
    c.collect_value(data)
    c.collect_value({k: 1.5 * v for k, v in data.items()})  # the histogram grows
    for h in c.histogram_dict.values():
        ours, theirs = entropy_threshold(h, 128), c.get_entropy_threshold(h, 128)
        assert ours[0] == theirs[0] and ours[1] == theirs[1]


def test_cli_int8_options(tmp_path, monkeypatch):
    from omniunet_export import cli, exporter

    calls = []

    def fake_export(checkpoint, out, **kwargs):
        calls.append(kwargs)
        out.write_bytes(b"")
        return out

    monkeypatch.setattr(exporter, "export_onnx", fake_export)
    base = ["--untrained", "--precision", "int8", "-o", str(tmp_path / "q.onnx")]
    assert cli.main(base) == 0
    assert cli.main([*base, "--int8-calibration", "minmax", "--no-int8-search", "--int8-budget", "60"]) == 0
    assert [(c["int8_calibration"], c["int8_search"], c["int8_budget_s"]) for c in calls] == [
        ("auto", True, None), ("minmax", False, 60.0)]
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args([*base, "--int8-calibration", "kl"])


# ---------------------------------------------------------------------------------------
# Weight sets
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sets(small_config, torch):
    """Every weight set of the reduced architecture, seed 0."""
    from omniunet_export.weights import WEIGHT_SETS, weight_set

    return {n: weight_set(n, small_config, 0) for n in WEIGHT_SETS}


@pytest.mark.parametrize("name", ["timm", "kaiming", "outlier"])
def test_weight_sets_are_seeded_and_loadable(name, sets, small_config, torch):
    from omniunet_export.model import OmniUnet
    from omniunet_export.weights import weight_set

    state = torch.random.get_rng_state()
    a, b, c = sets[name], weight_set(name, small_config, 0), weight_set(name, small_config, 1)
    assert torch.equal(torch.random.get_rng_state(), state)  # the global RNG is untouched
    template = OmniUnet(small_config).state_dict()
    assert list(a) == list(template)
    assert all(a[k].shape == template[k].shape and a[k].dtype == template[k].dtype for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a)
    floats = [k for k in a if a[k].is_floating_point() and "norm" not in k]
    assert any(not torch.equal(a[k], c[k]) for k in floats)
    assert all(torch.equal(a[k], template[k]) for k in a if not a[k].is_floating_point())
    OmniUnet(small_config).load_state_dict(a, strict=True)


def test_weight_sets_differ_from_each_other_and_the_rule(sets, small_state_dict, torch):
    sets = {**sets, "rule": small_state_dict}
    key = "trunk.layers.0.blocks.0.mlp.fc1.weight"
    stds = {n: float(sd[key].std()) for n, sd in sets.items()}
    names = list(sets)
    for i, x in enumerate(names):
        for y in names[i + 1:]:
            differ = [k for k in sets[x] if sets[x][k].is_floating_point() and not torch.equal(sets[x][k], sets[y][k])]
            assert len(differ) > 10, (x, y)
    assert abs(stds["timm"] - 0.02) < 0.003 and abs(stds["kaiming"] - (2 / 16) ** 0.5) < 0.05
    # timm's LayerNorm: 1 and 0; the outlier set: a few gains 20-50x in some blocks.
    timm, out = sets["timm"], sets["outlier"]
    assert torch.all(timm["trunk.layers.0.blocks.0.norm1.weight"] == 1)
    ratios = [float(out[k].max()) for k in out if k.endswith(("norm1.weight", "norm2.weight"))]
    assert max(ratios) >= 20 and min(ratios) == 1.0
    assert sum(r >= 20 for r in ratios) >= 5


def _ops_quantised(path) -> set[str]:
    """Op types of the nodes a QDQ graph runs in 8 bits: every input an initialiser or a
    DequantizeLinear's output, every output read by QuantizeLinear nodes alone."""
    g = onnx.load(str(path)).graph
    inits = {i.name for i in g.initializer}
    dq = {o for n in g.node if n.op_type == "DequantizeLinear" for o in n.output}
    readers: dict[str, set[str]] = {}
    for n in g.node:
        for i in n.input:
            readers.setdefault(i, set()).add(n.op_type)
    return {n.op_type for n in g.node if n.op_type not in ("QuantizeLinear", "DequantizeLinear")
            and all(i in dq or i in inits for i in n.input if i)
            and all(readers.get(o) == {"QuantizeLinear"} for o in n.output)}


def test_extended_graph_where_the_full_one_holds(outlier_onnx, frames, tmp_path):
    """Full quantisation meets a low target: the extended graph (Add, Transpose, ... quantised
    too) is measured; it is the one written exactly when it meets the target and ran faster."""
    from omniunet_export.int8_search import EXTENDED_OPS, Int8Options, search_int8
    from omniunet_export.precision import label_agreement

    calib, held = frames
    out = tmp_path / "q.onnx"
    r = search_int8(outlier_onnx, out, calib, held, 0.5, Int8Options(calibration="minmax"))
    assert r.met and not r.kept_nodes and r.extended is not None and not r.extended_skipped
    assert r.extended.mean >= 0.5 and set(r.extended_ms) == {"int8 full", "int8 extended"}
    assert r.extended_kept == (r.extended_ms["int8 extended"] < r.extended_ms["int8 full"])
    assert "minmax+extended" in r.calibration_s
    if r.extended_kept:  # the final time comes from the pair step 3b measured, not a second run
        assert r.latency_ms["int8"] == pytest.approx(
            r.latency_ms["int8 full"] + r.extended_ms["int8 extended"] - r.extended_ms["int8 full"])
    else:
        assert "int8" not in r.latency_ms
    written = _ops_quantised(out)
    assert bool(written & set(EXTENDED_OPS)) == r.extended_kept
    assert {"MatMul", "Conv"} <= written
    assert abs(label_agreement(outlier_onnx, out, held).mean - r.final.mean) < 1e-9
    assert (r.final is r.extended) == r.extended_kept
    d = r.to_dict()["extended"]
    assert d["kept"] == r.extended_kept and d["ops"] == list(EXTENDED_OPS) and d["trial"]["mean"] == r.extended.mean
    assert ("; extended (" if r.extended_kept else "; not extended (") in r.summary()


@pytest.mark.parametrize("options, why", [({"extend": False}, "off"), ({"symmetric": True}, "symmetric (TensorRT) activations")])
def test_extended_graph_not_tried(outlier_onnx, frames, tmp_path, options, why):
    from omniunet_export.int8_search import EXTENDED_OPS, Int8Options, search_int8

    calib, held = frames
    r = search_int8(outlier_onnx, tmp_path / "q.onnx", calib, held, 0.5,
                    Int8Options(calibration="minmax", measure_latency=False, **options))
    assert r.met and r.extended is None and r.extended_skipped == why
    assert not _ops_quantised(tmp_path / "q.onnx") & set(EXTENDED_OPS)


def test_extended_graph_forced_on_a_small_graph(outlier_onnx, frames, tmp_path):
    """The extended graph itself, whatever the timing: its extra ops carry Q/DQ and its
    agreement is the one the report gives."""
    from omniunet_export.int8_search import EXTENDED_OPS, INT8_OPS, HeldOut, calibrate, quantize

    calib, held = frames
    ops = (*INT8_OPS, *EXTENDED_OPS)
    cache = calibrate(outlier_onnx, calib[:2], ["minmax"], tmp_path, op_types=ops, tag="+x")["minmax"]
    assert cache.name == "calibration_minmax+x.json"
    path = quantize(outlier_onnx, tmp_path / "x.onnx", "minmax", cache, op_types=ops)
    assert {"Add", "Transpose", "Reshape"} <= _ops_quantised(path)
    assert 0.5 < float(np.mean(HeldOut(outlier_onnx, held).per_frame(path))) <= 1.0
