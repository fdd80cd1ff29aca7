"""--precision int8 / fp16 on the reduced architecture: the contract holds, the metadata
says the precision, and labels agree with the FP32 graph on held-out frames."""

from __future__ import annotations

from collections import Counter

import numpy as np
import onnx
import pytest

from omniunet_edge.errors import ExportError
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE


@pytest.fixture(scope="module")
def lowered(tmp_path_factory, small_state_dict):
    from omniunet_export.exporter import export_onnx

    out = tmp_path_factory.mktemp("precision")
    h, w = SMALL_SIZE
    # INT8 agreement is the host's kernels' (VNNI or not): the INT8 gate is opened here (1e-9, the
    # least a target in (0, 1] asks), so the graph's structure is what is tested; test_int8_search
    # tests the gate.
    return {p: export_onnx(small_state_dict, out / f"small_{p}.onnx", height=h, width=w, precision=p, verify=False,
                           min_agreement=1e-9 if p == "int8" else None)
            for p in ("int8", "fp16")}


def frames_seg(model):
    return Segmenter(model, device="cpu", calibration=SMALL_CALIBRATION)


def ops(path):
    return Counter(n.op_type for n in onnx.load(str(path)).graph.node)


def test_int8_graph(lowered, small_onnx):
    from omniunet_export.precision import label_agreement, synthetic_frames

    c = ops(lowered["int8"])
    assert c["QuantizeLinear"] > 0 and c["DequantizeLinear"] > 0
    assert lowered["int8"].stat().st_size < 0.5 * small_onnx.stat().st_size
    seg = Segmenter(lowered["int8"], device="cpu", calibration=SMALL_CALIBRATION)
    assert seg.info.precision == "int8"
    held = synthetic_frames(frames_seg(small_onnx), range(200, 203))
    assert 0.0 < label_agreement(small_onnx, lowered["int8"], held).mean <= 1.0  # it runs and labels
    # The head stays FP32: nothing downstream of the logits is quantised.
    g = onnx.load(str(lowered["int8"])).graph
    downstream, quantised_after = {"logits"}, []
    for n in g.node:
        if any(i in downstream for i in n.input):
            downstream.update(n.output)
            if n.op_type in ("QuantizeLinear", "DequantizeLinear"):
                quantised_after.append(n.name)
    assert quantised_after == []


def test_fp16_graph(lowered, small_onnx):
    from omniunet_export.precision import label_agreement, synthetic_frames

    m = onnx.load(str(lowered["fp16"]))
    assert sum(t.data_type == onnx.TensorProto.FLOAT16 for t in m.graph.initializer) > 0
    assert {i.type.tensor_type.elem_type for i in m.graph.input} == {onnx.TensorProto.FLOAT}
    layer_norm_inputs = {n.input[0] for n in m.graph.node if n.op_type == "LayerNormalization"}
    casts = {o for n in m.graph.node if n.op_type == "Cast" for o in n.output}
    assert layer_norm_inputs and layer_norm_inputs <= casts | {i.name for i in m.graph.input} | {
        o for n in m.graph.node if n.op_type != "Cast" for o in n.output}
    seg = Segmenter(lowered["fp16"], device="cpu", calibration=SMALL_CALIBRATION)
    assert seg.info.precision == "fp16"
    r = seg.segment_tensor(synthetic_frames(frames_seg(small_onnx), [7])[0][0])
    assert r.labels.dtype == np.uint8 and np.isfinite(r.confidence).all()
    held = synthetic_frames(frames_seg(small_onnx), range(200, 203))
    assert label_agreement(small_onnx, lowered["fp16"], held).mean >= 0.995


def test_agreement_gate(tmp_path, small_onnx, monkeypatch):
    """A lowered graph that disagrees is refused, and no file is left."""
    from omniunet_export import precision

    monkeypatch.setitem(precision.MIN_AGREEMENT, "fp16", 1.01)  # unreachable
    with pytest.raises(ExportError, match="agrees with FP32 on"):
        precision.lower_precision(small_onnx, tmp_path / "x.onnx", "fp16", height=SMALL_SIZE[0], width=SMALL_SIZE[1])
    with pytest.raises(ExportError, match="precision must be"):
        precision.lower_precision(small_onnx, tmp_path / "x.onnx", "int4", height=72, width=104)


def test_int8_calibrated_on_a_users_frames(tmp_path, small_onnx, capsys):
    """--int8-frames DIR: frames in the labelled BASEPROD layout calibrate INT8; the last
    quarter is held out for the agreement."""
    import cv2

    from omniunet_edge.registration import Registrar
    from omniunet_edge.sample import synthetic_scene
    from omniunet_export import precision

    reg = Registrar(SMALL_CALIBRATION)
    for d in ("imgs", "depths", "thermals"):
        (tmp_path / d).mkdir()
    for k in range(4):
        s = synthetic_scene(SMALL_CALIBRATION, seed=50 + k)
        depth = s.depth.astype(np.float64)
        cv2.imwrite(str(tmp_path / "imgs" / f"{k}.png"), np.ascontiguousarray(reg.crop(s.rgb))[..., ::-1])
        np.savetxt(tmp_path / "depths" / f"{k}d.csv", reg.crop(depth), delimiter=",", fmt="%.2f")
        np.savetxt(tmp_path / "thermals" / f"{k}t.csv", reg.register(s.thermal, depth), delimiter=",", fmt="%.2f")
    agreement = precision.lower_precision(small_onnx, tmp_path / "q.onnx", "int8", height=SMALL_SIZE[0],
                                          width=SMALL_SIZE[1], int8_frames=tmp_path, min_agreement=1e-9)
    assert len(agreement.per_frame) == 1 and (tmp_path / "q.onnx").is_file()
    held = precision.labelled_frames(precision.frame_source(small_onnx, *SMALL_SIZE), tmp_path)[-1:]
    assert precision.label_agreement(small_onnx, tmp_path / "q.onnx", held).per_frame == agreement.per_frame
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "imgs").mkdir()
    cv2.imwrite(str(tmp_path / "one" / "imgs" / "0.png"), np.zeros((*SMALL_SIZE, 3), np.uint8))
    with pytest.raises(ExportError, match="need at least 2 frames"):
        precision.lower_precision(small_onnx, tmp_path / "q.onnx", "int8", height=SMALL_SIZE[0], width=SMALL_SIZE[1],
                                  int8_frames=tmp_path / "one")
    cv2.imwrite(str(tmp_path / "one" / "imgs" / "1.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ExportError, match=r"^int8 frames: \S*1\.png: the RGB frame is 10x10, expected 72x104"):
        precision.lower_precision(small_onnx, tmp_path / "q.onnx", "int8", height=SMALL_SIZE[0], width=SMALL_SIZE[1],
                                  int8_frames=tmp_path / "one")


def test_int8_that_meets_its_target_is_not_searched(tmp_path, small_onnx):
    """A target the fully quantised graph meets: NNCF's accuracy control returns no op to FP32,
    and the agreement given is that graph's."""
    from omniunet_export import precision

    a = precision.lower_precision(small_onnx, tmp_path / "q.onnx", "int8", height=SMALL_SIZE[0], width=SMALL_SIZE[1],
                                  min_agreement=1e-9)
    r = a.int8
    assert r.searched and r.met and r.kept_nodes == () and r.trials == [r.full]
    assert a.per_frame == r.final.per_frame == r.full.per_frame
    assert "fully quantised" in r.summary() and {"fp32", "int8"} <= set(r.latency_ms)
