"""Which provider ran which node, and what fell back from TensorRT: the readers on fake
TensorRT/CUDA/CPU data (no GPU here) and on real CPU sessions; the ONNX file reader against
the onnx package's own parse."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from omniunet_edge import contract
from omniunet_edge.check import assignment as assign
from omniunet_edge.onnxfile import graph_op_types, metadata
from omniunet_edge.check.run import has_assignment_api, open_session
from omniunet_edge.check.verdict import FAILED, NOT_CHECKED, PASSED, judge
from omniunet_edge.providers import CPU, CUDA, TENSORRT


def sub(ep, *nodes):
    return SimpleNamespace(ep_name=ep, get_nodes=lambda: [SimpleNamespace(name=n, op_type=op, domain="")
                                                          for n, op in nodes])


FAKE_TRT = [
    sub(TENSORRT, *[(f"n{i}", "MatMul") for i in range(10)]),
    sub(CUDA, ("ln_3", "LayerNormalization"), ("cast_1", "Cast")),
    sub(CPU, ("argmax", "")),  # no op type: looked up in the graph
    sub(CUDA, ("ln_3", "LayerNormalization")),  # recorded twice: counted once
]


def test_fallback_from_the_assignment_api():
    a = assign.from_assignment_info(FAKE_TRT)
    assert a.source == "assignment_info" and a.counts == {TENSORRT: 10, CUDA: 2, CPU: 1}
    fb = assign.fallback(a, TENSORRT, graph_ops={"argmax": "ArgMax"})
    assert (fb.total, fb.on_primary, fb.nodes) == (13, 10, 3)
    assert fb.op_types == {"LayerNormalization": 1, "Cast": 1, "ArgMax": 1}
    assert fb.by_provider == {CUDA: 2, CPU: 1}
    assert [CPU, "argmax", "ArgMax"] in fb.listed
    assert fb.describe().startswith(f"3 of 13 nodes not on {TENSORRT} (1 on {CPU}, 2 on {CUDA})")
    assert assign.fallback(a, TENSORRT).op_types["unknown"] == 1  # no graph to look it up in


def test_everything_on_tensorrt():
    fb = assign.fallback(assign.from_assignment_info(FAKE_TRT[:1]), TENSORRT)
    assert fb.nodes == 0 and fb.on_primary == 10 and fb.op_types == {}


def test_fallback_from_a_profiling_trace():
    """onnxruntime without the assignment API (the Jetson's 1.20): the profiling trace."""
    def ev(name, provider, op):
        return {"cat": "Node", "name": name, "args": {"provider": provider, "op_name": op}}

    events = [
        {"cat": "Session", "name": "model_run"},
        ev("TRTKernel_graph_main_0_kernel_time", TENSORRT, "TRTKernel_graph_main_0"),
        ev("ln_3_kernel_time", CUDA, "LayerNormalization"),
        {"cat": "Node", "name": "ln_3_fence_before", "args": {"op_name": "LayerNormalization"}},
        ev("ln_3_kernel_time", CUDA, "LayerNormalization"),  # a second run: once
        ev("argmax_kernel_time", CPU, "ArgMax"),
        "not an event",
    ]
    a = assign.from_profile(events)
    assert a.source == "profile" and a.counts == {TENSORRT: 1, CUDA: 1, CPU: 1} and "kernel" in a.note
    fb = assign.fallback(a, TENSORRT)
    assert fb.nodes == 2 and fb.op_types == {"LayerNormalization": 1, "ArgMax": 1}


def test_criterion_from_fake_tensorrt_data():
    summary = {"agreement": {"frames": 1, "mean": 1.0, "worst": 1.0}, "nonfinite": {}, "reference_nonfinite": {},
               "nonfinite_frames": 0, "contract_fault_frames": 0}

    def crit(primary, fb, known=True):
        cs = judge(summary, precision="fp16", primary=primary, fallback=fb, fallback_known=known,
                   latency_p99_ms=1.0, budget_ms=None)
        return next(c for c in cs if c.name == "fallback")

    fell = assign.fallback(assign.from_assignment_info(FAKE_TRT), TENSORRT, {"argmax": "ArgMax"}).to_dict()
    c = crit(TENSORRT, fell)
    assert c.status == FAILED and c.value == 3.0
    assert "3 nodes fell back from TensorRT" in c.message and "LayerNormalization x1" in c.message
    assert "ArgMax x1" in c.message and f"2 on {CUDA}" in c.message
    clean = assign.fallback(assign.from_assignment_info(FAKE_TRT[:1]), TENSORRT).to_dict()
    assert crit(TENSORRT, clean).status == PASSED
    assert crit(TENSORRT, None, known=False).status == NOT_CHECKED
    assert crit(CUDA, fell).status == NOT_CHECKED  # only TensorRT fallbacks fail the check
    assert crit(CPU, None, known=False).status == NOT_CHECKED


def test_real_cpu_session_assignment_and_profile(small_onnx, tmp_path):
    feeds = {contract.INPUT_IMAGE: np.full((1, 5, 72, 104), 0.5, np.float32),
             contract.INPUT_MODALITIES: np.ones(3, np.float32)}
    s = open_session(small_onnx, [(CPU, {})])
    s.run(None, feeds)
    a = assign.session_assignment(s)
    graph = graph_op_types(small_onnx)
    if has_assignment_api():
        assert a is not None and set(a.counts) == {CPU} and a.counts[CPU] > 100
        # Names are those of ONNX Runtime's optimised graph: most, not all, are the file's.
        assert all(op for _, op in a.nodes[CPU]) and {n for n, _ in a.nodes[CPU]} & set(graph)
        assert assign.fallback(a, CPU, graph).nodes == 0
    else:  # onnxruntime 1.23 (Python 3.10's newest) has no such API: the profile below tells instead
        assert a is None
    p = open_session(small_onnx, [(CPU, {})], profile_dir=tmp_path)
    p.run(None, feeds)
    trace = assign.read_profile(p.end_profiling())
    assert set(trace.counts) == {CPU} and all(op for _, op in trace.nodes[CPU])
    assert assign.session_assignment(SimpleNamespace()) is None  # an onnxruntime without the API


def test_onnx_file_reader_equals_the_onnx_package(small_onnx, tmp_path):
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(small_onnx))
    assert graph_op_types(small_onnx) == {n.name: n.op_type for n in m.graph.node if n.name}
    meta = metadata(small_onnx)
    assert meta == {p.key: p.value for p in m.metadata_props}
    assert json.loads(meta[contract.KEY_INPUT_SIZE]) == [72, 104]
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\xff" * 64)
    with pytest.raises(ValueError):
        graph_op_types(bad)
    with pytest.raises(ValueError):
        metadata(bad)
