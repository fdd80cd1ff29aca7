"""``benchmarks/weight_bits.py``: it rounds exactly the weights of the nodes the INT8 lowering
runs in 8 bits, per output channel to nearest, and its rows say what more bits buy."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

pytest.importorskip("torch")

from .scripts import load

H, W = 72, 104


@pytest.fixture(scope="module")
def wb():
    return load("weight_bits")


@pytest.fixture(scope="module")
def graphs(wb, tmp_path_factory):
    """The reduced outlier set's FP32 graph and its fully quantised QDQ graph (min-max)."""
    from omniunet_export.precision import gate_frames, quantize_int8

    tmp = tmp_path_factory.mktemp("bits")
    fp32 = wb.small_graphs(["outlier"], tmp, H, W)["outlier"]
    calib, _ = gate_frames(fp32, H, W)
    return fp32, quantize_int8(fp32, tmp / "q.onnx", calib[:2])


def test_round_weights_per_channel(wb):
    w = np.array([[0.25, 0.0], [-0.6, 0.0], [0.13, 0.0]], np.float32)  # (in, out): channel 1 all zero
    out = wb.round_weights(w, 3, axis=1)  # qmax 3: channel 0's step is 0.6 / 3
    np.testing.assert_allclose(out[:, 0], [0.2, -0.6, 0.2], rtol=1e-6)
    np.testing.assert_array_equal(out[:, 1], 0.0)
    assert out.dtype == np.float32
    conv = np.random.default_rng(0).normal(size=(4, 2, 3, 3)).astype(np.float32)
    q = wb.round_weights(conv, 8, axis=0)
    for c in range(4):  # 255 levels per output channel, the largest magnitude kept exactly
        step = np.abs(conv[c]).max() / 127
        np.testing.assert_allclose(q[c] / step, np.round(q[c] / step), atol=1e-3)
        assert np.isclose(np.abs(q[c]).max(), np.abs(conv[c]).max())


def test_it_rounds_the_weights_of_the_nodes_the_lowering_quantises(wb, graphs):
    """The weights rounded are those of every node NNCF's graph runs in 8 bits that has a
    weight (not the attention products of two activations), and no other."""
    from omniunet_export.int8_graph import quantised_nodes

    fp32, qdq = graphs
    model = onnx.load(str(fp32))
    inits = {i.name for i in model.graph.initializer}
    by_name = {n.name: n for n in model.graph.node}
    with_weight = {n for n in quantised_nodes(onnx.load(str(qdq))) if by_name[n].input[1] in inits}
    targets = wb.quantised_weights(model, nodes=True)
    assert set(targets.values()) == with_weight and len(targets) > 20
    assert all(by_name[node].input[1] == init for init, node in targets.items())


def test_rows(wb, tmp_path):
    out = tmp_path / "rows.json"
    assert wb.main(["--small", "--sets", "outlier", "--bits", "8,14", "--gptq", "--json", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["set"] == "outlier" and row["architecture"] == "small" and row["size"] == [H, W]
    a = row["agreement"]
    assert list(a) == ["8", "14", "fp16w", "gptq8"]
    assert a["8"]["mean"] < 0.99 < a["14"]["mean"]  # the reduced outlier set: 8-bit weights alone miss the gate
    assert all(v["worst"] <= v["mean"] <= 1.0 for v in a.values())


def test_bad_arguments(wb, capsys):
    for argv, message in ((["--small", "--bits", "8,x"], "--bits: comma-separated integers"),
                          (["--small", "--bits", "1"], "--bits: widths from 2 to 16"),
                          (["--small", "--sets", "nope"], "unknown weight set(s) nope"),
                          (["--graphs", "/nonexistent", "--sets", "timm,mine"],
                           "no such graph: /nonexistent/timm_fp32.onnx, /nonexistent/mine_fp32.onnx")):
        with pytest.raises(SystemExit) as exc:
            wb.main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_gptq_weights_are_eight_bit_and_not_round_to_nearest(wb, graphs):
    from omniunet_export.precision import gate_frames

    fp32, _ = graphs
    model = onnx.load(str(fp32))
    names = wb.quantised_weights(model, nodes=True)
    calib, _ = gate_frames(fp32, H, W)
    gptq = wb.gptq_matmul_weights(model, calib[:2], names)
    ops = {n.name: n.op_type for n in model.graph.node}
    assert set(gptq) == {k for k, node in names.items() if ops[node] == "MatMul"} and gptq
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    for name, w in gptq.items():
        assert w.shape == inits[name].shape
        assert max(len(np.unique(w[:, c])) for c in range(w.shape[1])) <= 256  # 8 bits per output channel
    assert any(not np.array_equal(w, wb.round_weights(inits[n], 8, 1)) for n, w in gptq.items())
