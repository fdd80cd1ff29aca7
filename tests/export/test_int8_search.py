"""INT8 through NNCF (issue 20), on the reduced architecture at 72x104, and the independent
weight sets it is measured on.

Every assertion is a contract, not one host's numerics: INT8 agreement depends on the CPU's
kernels (VNNI or not), so no test says which figure a graph reaches. They say that the gate
refuses below its target and writes nothing, that the report agrees with itself and with the
graph written (re-measured), which nodes the graph runs in 8 bits, and that the host's kernels
choose the weight range (fake feature dicts for the hosts this one is not)."""

from __future__ import annotations

import importlib.util

import numpy as np
import onnx
import pytest

from omniunet_edge import contract
from omniunet_edge.errors import ExportError

from ..conftest import SMALL_SIZE

H, W = SMALL_SIZE
VNNI = {"arch": "x86_64", "flags": ["avx512f", "avx512_vnni"], "vnni": True, "bf16": False, "amx": False,
        "int8_kernels": "x86 AVX-512 with AVX-512 VNNI"}
NO_VNNI = {"arch": "x86_64", "flags": ["avx512f"], "vnni": False, "bf16": False, "amx": False,
           "int8_kernels": "x86 AVX-512 without VNNI"}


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


def _run(outlier_onnx, frames, out, target, features=VNNI, clock=None, **options):
    from omniunet_export.int8 import Int8Options, search_int8

    calib, held = frames
    seam = {} if clock is None else {"clock": clock}
    return search_int8(outlier_onnx, out, calib, held, target, Int8Options(**options), features=features, **seam)


@pytest.fixture(scope="module")
def met(outlier_onnx, frames, tmp_path_factory):
    """A target every graph meets (0), no search: the fully quantised graph, written."""
    out = tmp_path_factory.mktemp("met") / "q.onnx"
    return _run(outlier_onnx, frames, out, 0.0, search=False), out


def int8_weights(path) -> list[np.ndarray]:
    """The int8 weight initialisers a QDQ graph dequantises."""
    from onnx import numpy_helper

    g = onnx.load(str(path)).graph
    inits = {i.name: i for i in g.initializer}
    return [numpy_helper.to_array(inits[n.input[0]]) for n in g.node if n.op_type == "DequantizeLinear"
            and n.input[0] in inits and inits[n.input[0]].data_type == onnx.TensorProto.INT8
            and len(inits[n.input[0]].dims) >= 2]


def test_the_graph_written_is_the_one_reported(met, outlier_onnx, frames):
    from omniunet_export.int8_graph import quantised_nodes
    from omniunet_export.measure import engines_here, host_kernels
    from omniunet_export.precision import label_agreement

    r, out = met
    assert r.met and not r.searched and r.kept_nodes == () and len(r.trials) == 1
    assert r.final is r.full is r.trials[0] and r.weights_only is None
    # Re-measured from the file: the report's figure, frame by frame.
    assert label_agreement(outlier_onnx, out, frames[1]).per_frame == r.final.per_frame
    # Every node of every group is what the file runs in 8 bits; the head is not among them.
    graph = onnx.load(str(out))
    assert {n for ns in r.groups.values() for n in ns} == quantised_nodes(graph) and len(r.groups) > 10
    from omniunet_export.int8_graph import head_and_logits_nodes

    assert not quantised_nodes(graph) & set(head_and_logits_nodes(onnx.load(str(outlier_onnx))))
    # It names what it was measured on, and says where INT8 is the slower graph.
    assert r.kernels == host_kernels(VNNI) and r.kernels in r.summary() and "full 8-bit weights" in r.weight_range
    # Timed on every engine here (OpenVINO where installed); faster means each on its fastest.
    on_openvino = "openvino" in engines_here()
    assert set(r.latency_ms) == {"fp32", "int8"} | ({"fp32 openvino", "int8 openvino"} if on_openvino else set())
    # an engine below the INT8 rule (r.openvino_met False) is not counted among the INT8 graph's times
    assert r.faster == (min(v for k, v in r.latency_ms.items() if k == "int8" or (k.startswith("int8") and r.openvino_met))
                        < min(v for k, v in r.latency_ms.items() if k.startswith("fp32")))
    assert ("SLOWER than FP32" in r.summary()) == (not r.faster)
    # The same graph on OpenVINO's own INT8 kernels, on the same held-out frames.
    if on_openvino:
        assert len(r.openvino.per_frame) == len(frames[1]) and all(0 <= a <= 1 for a in r.openvino.per_frame)
        # judged by the contract's figure against FP32 (one INT8 rule), not by this search's target of 0
        from omniunet_export.int8 import ENGINE_TARGET

        assert r.openvino_met is (r.openvino.mean >= ENGINE_TARGET) and "on OpenVINO agreement" in r.summary()
        assert r.refused_engines == (() if r.openvino_met else ("openvino",))
    else:
        assert r.openvino is None and r.openvino_note == "OpenVINO is not installed" and r.refused_engines == ()
    d = r.to_dict()
    assert d["final"]["per_frame"] == list(r.final.per_frame) and d["met"] and d["faster_than_fp32"] == r.faster
    assert d["refused_engines"] == list(r.refused_engines) and d["openvino_met"] == r.openvino_met


def test_the_runtime_runs_the_int8_graph_as_the_gate_measured_it(met, outlier_onnx, frames):
    """One rule for both sides (providers.disabled_optimizers on onnxfile.is_qdq): the
    runtime's CPU session of the INT8 file runs without MatMulAddFusion, as the gate's did,
    and gives the gate's labels frame for frame, whatever its metadata says; the FP32 file
    keeps every optimiser."""
    from omniunet_edge.onnxfile import is_qdq
    from omniunet_edge.providers import CPU, CUDA, TENSORRT, disabled_optimizers
    from omniunet_edge.session import ModelSession
    from omniunet_export.measure import HeldOut
    from omniunet_export.measure import is_qdq as graph_is_qdq

    r, out = met
    assert disabled_optimizers(True) == ["MatMulAddFusion"] == disabled_optimizers(True, CPU)
    assert disabled_optimizers(False) == [] == disabled_optimizers(True, TENSORRT) == disabled_optimizers(True, CUDA)
    assert is_qdq(out) and not is_qdq(outlier_onnx) and graph_is_qdq(onnx.load(str(out))) and graph_is_qdq(out)
    held = HeldOut(outlier_onnx, frames[1])
    for meta_precision in (None, "int8"):  # as search_int8 wrote it (FP32 metadata), as the export stamps it
        path = out
        if meta_precision is not None:
            m = onnx.load(str(out))
            meta = {p.key: p.value for p in m.metadata_props}
            onnx.helper.set_model_props(m, {**meta, contract.KEY_PRECISION: meta_precision})
            path = out.with_name("written_int8.onnx")
            onnx.save(m, str(path))
        runtime = ModelSession(path, device="cpu")
        assert runtime.disabled_optimizers == ["MatMulAddFusion"]
        ours = tuple(float(np.mean(runtime.run(image, mods)[0] == ref))
                     for (image, mods), ref in zip(held.frames, held.labels))
        assert ours == r.final.per_frame
    assert ModelSession(outlier_onnx, device="cpu").disabled_optimizers == []


def test_an_engine_below_the_target_is_refused_and_not_counted():
    """The report's rule, on figures: OpenVINO's INT8 below the target is not its best time,
    is named in the summary, and becomes the file's refused engine."""
    from omniunet_export.int8 import Int8Report, Trial

    r = Int8Report(target=0.99, final=Trial((), (0.995, 0.993)), full=Trial((), (0.995, 0.993)),
                   openvino=Trial((), (0.985, 0.97)),
                   latency_ms={"fp32": 100.0, "int8": 120.0, "fp32 openvino": 90.0, "int8 openvino": 50.0})
    assert r.openvino_met is False and r.refused_engines == ("openvino",)
    assert r.best_ms("int8") == 120.0 and r.best_ms("fp32") == 90.0 and r.faster is False
    assert "BELOW the contract's 99 %, the runtime will not run it on OpenVINO" in r.summary()
    assert "SLOWER than FP32" in r.summary()
    r.openvino = Trial((), (0.995, 0.991))
    assert r.openvino_met is True and r.refused_engines == () and r.best_ms("int8") == 50.0 and r.faster is True
    # one rule: an engine is judged by the contract's figure, not by a stricter --min-agreement of the search
    strict = Int8Report(target=0.995, final=Trial((), (0.996, 0.996)), openvino=Trial((), (0.992, 0.992)))
    assert strict.met and strict.openvino_met is True and strict.refused_engines == ()
    assert Int8Report(target=0.995, openvino=Trial((), (0.9899,))).refused_engines == ("openvino",)
    r.openvino, r.openvino_note = None, "RuntimeError: No suitable implementations."
    assert r.openvino_met is None and r.refused_engines == () and r.best_ms("int8") == 120.0
    assert "OpenVINO not measured: RuntimeError: No suitable implementations." in r.summary()


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="OpenVINO is not installed")
def test_openvino_runs_the_int8_graph_behind_the_int8_gate(met, outlier_onnx, tmp_path, monkeypatch):
    """The runtime's OpenVINO backend on the INT8 file: its own integer kernels, so the label
    gate (not the f32 logits rule) against ONNX Runtime's CPU run of the same file; and never
    where the export's gate refused OpenVINO (before any compile), whatever device="auto"
    would measure."""
    from omniunet_edge.backends import choice
    from omniunet_edge.backends.onnxrt import OnnxRuntimeBackend
    from omniunet_edge.backends.openvino import OpenVINOBackend
    from omniunet_edge.backends.parity import REDUCED_MIN_AGREEMENT
    from omniunet_edge.contract import ModelInfo
    from omniunet_edge.engines import read_metadata
    from omniunet_edge.errors import ProviderError
    from omniunet_edge.providers import OpenVINOConfig
    from omniunet_edge.segmenter import Segmenter
    from omniunet_export.exporter import stamp_lowered

    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    r, out = met
    info = ModelInfo.from_metadata(read_metadata(outlier_onnx))
    plain, refused = tmp_path / "int8.onnx", tmp_path / "int8_refused.onnx"
    stamp_lowered(out, plain, info, "int8")
    stamp_lowered(out, refused, info, "int8", refused_engines=("openvino",))
    cfg = OpenVINOConfig(model_cache=False)
    try:
        b = OpenVINOBackend(plain, openvino=cfg)
    except ProviderError as exc:  # this host's OpenVINO INT8 kernels may differ by more
        assert "(the gate of a reduced precision or of an INT8 graph)" in str(exc)
    else:
        assert b.precision == "f32" and b.parity.gate == "agreement"
        assert b.parity.label_agreement >= REDUCED_MIN_AGREEMENT and b.parity.passed
    with pytest.raises(ProviderError) as err:
        OpenVINOBackend(refused, openvino=cfg)
    assert str(err.value) == (f"backend 'openvino' refused: the export of {refused.name} measured this graph on"
                              " openvino below its int8 gate (metadata omniunet.refused_engines); use another backend")
    assert OnnxRuntimeBackend(refused, "cpu").info.refused_engines == ("openvino",)
    monkeypatch.setattr(choice, "measure", lambda *a, **k: pytest.fail("measured a refused engine"))
    seg = Segmenter(refused, device="auto")
    assert type(seg.session) is OnnxRuntimeBackend and seg.session.selection["chosen"] == "onnxruntime"
    assert "measured this graph on openvino below its int8 gate" in seg.session.selection["reason"]


def test_refusal_writes_nothing_and_says_why_in_one_line(outlier_onnx, frames, tmp_path):
    out = tmp_path / "q.onnx"
    r = _run(outlier_onnx, frames, out, 1.0 + 1e-9, features=NO_VNNI, search=False)
    assert not r.met and not out.exists()
    msg = r.refusal()
    assert "\n" not in msg and msg.startswith(f"int8 graph agrees with FP32 on {100 * r.full.mean:.2f} % of labels")
    assert "measured on x86 AVX-512 without VNNI; ONNX Runtime " in msg
    assert "the accuracy-controlled search was off" in msg
    assert f"8-bit weights alone (activations in FP32) agree on {100 * r.weights_only.mean:.2f} %" in msg
    assert msg.endswith("at least 100.00 % is required")
    assert "7-bit weights" in r.weight_range and r.to_dict()["weights_only"]["mean"] == r.weights_only.mean


def test_the_export_refuses_below_its_target_and_leaves_no_file(outlier_onnx, tmp_path, monkeypatch):
    from omniunet_export import precision

    out = tmp_path / "q.onnx"
    monkeypatch.setitem(precision.MIN_AGREEMENT, "int8", 1.0 + 1e-9)  # unreachable (a user's is in (0, 1])
    with pytest.raises(ExportError, match=r"^int8 graph agrees with FP32 on .*; at least 100\.00 % is required$"):
        precision.lower_precision(outlier_onnx, out, "int8", height=H, width=W, int8_search=False)
    assert not out.exists() and not list(tmp_path.iterdir())


def test_search_meets_its_target_or_refuses(met, outlier_onnx, frames, tmp_path):
    """A target above what full quantisation gives: accuracy control returns ops to FP32. Met
    or not is the host's; either way the report and the file say the same."""
    from omniunet_export.int8_graph import quantised_nodes
    from omniunet_export.precision import label_agreement

    full = met[0].full.mean
    target = min(1.0, full + (1 - full) / 3)
    out = tmp_path / "q.onnx"
    r = _run(outlier_onnx, frames, out, target, max_reverted=3, measure_latency=False)
    assert r.searched and r.max_reverted == 3 and r.full is r.trials[0] and not r.full.fp32
    assert 1 <= len(r.trials) <= 1 + 3
    all_nodes = {n for ns in r.groups.values() for n in ns}
    assert set(r.kept_nodes) <= all_nodes and r.final in r.trials
    if r.met:
        assert r.final.mean >= target and out.exists()
        assert label_agreement(outlier_onnx, out, frames[1]).per_frame == r.final.per_frame
        assert quantised_nodes(onnx.load(str(out))) == all_nodes - set(r.kept_nodes)
        assert all(g in r.summary() for g in r.kept)
    else:
        assert not out.exists() and "NNCF's accuracy control (up to 3 of " in r.refusal()
        assert "reached at best " in r.refusal()


def _searched(outlier_onnx, frames, tmp_path, **options):
    """A search toward 100 % (more than the fully quantised graph gives) under a budget."""
    out = tmp_path / "q.onnx"
    r = _run(outlier_onnx, frames, out, 1.0, max_reverted=3, measure_latency=False, **options)
    if r.full.mean >= 1.0:
        pytest.skip("the fully quantised graph agrees on every label here: nothing to search")
    return r, out


def test_a_spent_budget_stops_the_search_before_its_first_graph(outlier_onnx, frames, tmp_path):
    """Budget 0: calibration and the fully quantised graph's measurement run (there is no graph
    without them), then the search stops at its first step with the best graph so far (the
    fully quantised one) and the gate refuses it, saying so in its one line."""
    r, out = _searched(outlier_onnx, frames, tmp_path, budget_s=0.0)
    assert r.searched and r.budget_exhausted and r.budget_s == 0.0
    assert r.steps == r.ranked == 0 and r.trials == [r.full] and r.final is r.full
    assert r.expected_steps > r.max_reverted == 3  # said when it started: ranking graphs and reverts
    assert not r.met and not out.exists() and r.weights_only is None  # nothing measured past the budget
    msg = r.refusal()
    assert "\n" not in msg and f"stopped by its 0 s budget (--int8-budget-s) after 0 of about {r.expected_steps}" \
        " graphs (0 ranked, 0 reverted)" in msg and msg.endswith("at least 100.00 % is required")
    assert "best graph so far kept" in r.summary()
    d = r.to_dict()
    assert d["budget_exhausted"] is True and d["steps"] == 0 and d["expected_steps"] == r.expected_steps


def test_the_budget_stops_the_search_within_one_step_and_counts(outlier_onnx, frames, tmp_path):
    """A clock that ticks one second per reading (no wall clock): the search measures graphs
    until its budget is spent, checks before each one, so it ends at most one step past the
    budget, with every step counted."""
    import itertools

    ticks = itertools.count()
    budget = 21.0
    r, out = _searched(outlier_onnx, frames, tmp_path, budget_s=budget, clock=lambda: float(next(ticks)))
    assert r.budget_exhausted and not r.met and not out.exists()
    assert r.steps >= 1 and r.steps == r.ranked + len(r.trials) - 1 and r.steps < r.expected_steps
    assert budget < r.stopped_at_s <= budget + r.longest_step_s  # the last step began within the budget
    assert r.final is max(r.trials, key=lambda t: t.mean)  # the best graph measured on every frame
    assert f"after {r.steps} of about {r.expected_steps} graphs ({r.ranked} ranked" in r.refusal()


def test_the_budget_reaches_the_search_from_the_export_and_the_cli(outlier_onnx, tmp_path, monkeypatch):
    from omniunet_export import cli, exporter, precision
    from omniunet_export.int8 import DEFAULT_BUDGET_S, Int8Options

    given = []

    class Seen(Exception):
        pass

    def fake_search(fp32, out, calib, held, target, options):
        given.append(options.budget_s)
        raise Seen

    monkeypatch.setattr(precision, "search_int8", fake_search)
    for budget in (None, 7.0):
        with pytest.raises(Seen):
            precision.lower_precision(outlier_onnx, tmp_path / "q.onnx", "int8", height=H, width=W,
                                      int8_budget_s=budget)
    assert given == [DEFAULT_BUDGET_S, 7.0] and Int8Options().budget_s == DEFAULT_BUDGET_S
    calls = []
    monkeypatch.setattr(exporter, "export_onnx", lambda ckpt, out, **kw: calls.append(kw) or out.write_bytes(b"") or out)
    base = ["--untrained", "--precision", "int8", "-o", str(tmp_path / "m.onnx")]
    assert cli.main(base) == 0 and cli.main([*base, "--int8-budget-s", "90"]) == 0
    assert [c["int8_budget_s"] for c in calls] == [None, 90.0]


def test_weights_alone_keep_the_weights_and_drop_the_activations(met):
    from omniunet_export.int8_graph import quantised_nodes, weights_only_graph

    _, out = met
    q = onnx.load(str(out))
    wo = weights_only_graph(q)
    inits = {i.name for i in q.graph.initializer}
    weight_dq = [n for n in q.graph.node if n.op_type == "DequantizeLinear" and n.input[0] in inits]
    assert not [n for n in wo.graph.node if n.op_type == "QuantizeLinear"]
    assert len([n for n in wo.graph.node if n.op_type == "DequantizeLinear"]) == len(weight_dq) > 0
    assert quantised_nodes(wo) == set() and quantised_nodes(q)  # no 8-bit activation is left
    assert len(q.graph.node) == len(onnx.load(str(out)).graph.node)  # a copy: the graph given is untouched


@pytest.mark.parametrize("features, symmetric, fix", [
    (NO_VNNI, False, "enable"), (VNNI, False, "disable"), (NO_VNNI, True, "disable"),
    ({"arch": "aarch64", "vnni": True, "int8_kernels": "ARM NEON with dot product"}, False, "disable"),
    ({"arch": "aarch64", "vnni": False, "int8_kernels": "ARM NEON without dot product"}, False, "disable"),
])
def test_weight_range_follows_the_hosts_kernels(features, symmetric, fix):
    from omniunet_export.int8 import weight_range

    assert weight_range(features, symmetric)[0] == fix


def test_without_vnni_the_weights_use_half_the_range(outlier_onnx, frames, met, tmp_path):
    """ORT's advice for u8s8 without VNNI (reduce range), taken: every int8 weight within +-64;
    with VNNI the full range is used (+-127 reached)."""
    out = tmp_path / "q.onnx"
    r = _run(outlier_onnx, frames, out, 0.0, features=NO_VNNI, search=False, measure_latency=False)
    assert r.met and "x86 AVX-512 without VNNI" in r.kernels
    half, full = int8_weights(out), int8_weights(met[1])
    assert len(half) == len(full) > 20
    assert max(int(np.abs(w.astype(np.int32)).max()) for w in half) <= 64
    assert max(int(np.abs(w.astype(np.int32)).max()) for w in full) == 127


def test_symmetric_activations_for_tensorrt(outlier_onnx, frames, tmp_path):
    out = tmp_path / "q.onnx"
    r = _run(outlier_onnx, frames, out, 0.0, search=False, measure_latency=False, symmetric=True)
    assert "performance" in r.method
    g = onnx.load(str(out)).graph
    from onnx import numpy_helper

    inits = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    zps = [inits[n.input[2]] for n in g.node if n.op_type == "QuantizeLinear" and len(n.input) > 2]
    assert zps and all(z.dtype == np.int8 and not z.any() for z in zps)


def test_groups_are_modules_and_the_head_stays_out(outlier_onnx):
    from omniunet_export.int8_graph import head_and_logits_nodes, quantisable_groups

    model = onnx.load(str(outlier_onnx))
    groups = quantisable_groups(model)
    assert set(list(groups)[:3]) == {"trunk.patch_embed", "trunk.add_patch_embed_0", "trunk.add_patch_embed_1"}
    assert {f"trunk.layers.{i}.blocks.{j}" for i in range(5) for j in range(2)} <= set(groups)
    assert {f"trunk.layers.{i}.downsample" for i in range(4)} | {f"up{k}" for k in range(1, 5)} <= set(groups)
    assert len(groups) == 21 and len(groups["trunk.layers.0.blocks.0"]) == 6 and len(groups["up1"]) == 3
    nodes = [n for ns in groups.values() for n in ns]
    assert len(nodes) == len(set(nodes))
    assert not set(nodes) & set(head_and_logits_nodes(model))


def test_options_are_checked():
    from omniunet_export.int8 import Int8Options

    with pytest.raises(ExportError, match="max_reverted must be at least 0, got -1"):
        Int8Options(max_reverted=-1)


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
    assert cli.main([*base, "--no-int8-search", "--int8-max-reverted", "5"]) == 0
    assert [(c["int8_search"], c["int8_max_reverted"]) for c in calls] == [(True, None), (False, 5)]
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args([*base, "--int8-calibration", "minmax"])  # NNCF calibrates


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


def test_the_export_writes_the_engine_its_gate_refused(outlier_onnx, tmp_path, monkeypatch):
    """The export's last step on a report whose graph missed the target on OpenVINO: the file
    it leaves says so (``omniunet.refused_engines``), and says nothing where OpenVINO met it.
    The lowering itself is replaced by a copy (its own tests are above)."""
    import shutil

    from omniunet_edge.contract import ModelInfo
    from omniunet_edge.engines import read_metadata
    from omniunet_export import exporter, precision
    from omniunet_export.int8 import Int8Report, Trial

    info = ModelInfo.from_metadata(read_metadata(outlier_onnx))
    for ov, refused in (((0.97, 0.96), ("openvino",)), ((0.995, 0.994), ())):
        report = Int8Report(target=0.99, final=Trial((), (0.995,)), full=Trial((), (0.995,)), openvino=Trial((), ov))

        def lowered(fp32, low, prec, report=report, **kw):
            shutil.copyfile(fp32, low)
            return precision.Agreement((0.995,), int8=report)

        monkeypatch.setattr(precision, "lower_precision", lowered)
        path = tmp_path / f"model_{len(refused)}.onnx"
        shutil.copyfile(outlier_onnx, path)
        exporter._lower(path, info, "int8", H, W, None, False, None)
        got = ModelInfo.from_metadata(read_metadata(path))
        assert got.precision == "int8" and got.refused_engines == refused
        assert not list(tmp_path.glob("*.int8"))  # the lowering's own file is gone
