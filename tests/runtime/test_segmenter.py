"""Segmenter end to end on real exported models and real ONNX Runtime sessions."""

from __future__ import annotations

import json
import logging
import threading

import cv2
import numpy as np
import onnx
import pytest

from omniunet_edge import contract
from omniunet_edge.calibration import MARTA
from omniunet_edge.errors import InputError, ModelError, ProviderError
from omniunet_edge.check.run import has_assignment_api
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import STAGES, Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE, reference_labels


@pytest.fixture(scope="module")
def seg(small_onnx) -> Segmenter:
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION,
                     stream=False)  # unrelated frames, one scene again and again: not a stuck camera


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(SMALL_CALIBRATION)


def test_fixture_parity_through_segmenter(reference_onnx):
    from omniunet_export.reference import rule_input

    s = Segmenter(reference_onnx[(128, 160)], device="cpu")
    assert s.calibration is None  # 128x160 is not the MaRTA crop
    result = s.segment_tensor(rule_input(128, 160))
    assert result.labels.shape == (128, 160) and result.labels.dtype == np.uint8
    assert np.mean(result.labels == reference_labels(128, 160)) >= 0.999


def test_raw_frames_to_map(seg, scene):
    r = seg.segment(scene.rgb, scene.depth, scene.thermal)
    assert r.labels.shape == SMALL_SIZE and r.labels.dtype == np.uint8
    assert r.confidence.shape == SMALL_SIZE and r.confidence.dtype == np.float32
    assert np.all((r.confidence > 0) & (r.confidence <= 1))
    assert r.modalities == ("rgb", "depth", "thermal") and r.flags == {}
    assert set(r.timings) == set(STAGES)
    assert r.timings["total"] >= r.timings["infer"] > 0
    assert [c.name for c in r.classes] == [c.name for c in contract.BASEPROD_CLASSES]


def test_raw_equals_registered_pipeline(seg, scene):
    """segment() is exactly: register + crop, then segment_registered()."""
    reg = Registrar(SMALL_CALIBRATION)
    depth = scene.depth.astype(np.float64)
    thermal = reg.register(scene.thermal, depth)
    a = seg.segment(scene.rgb, scene.depth, scene.thermal)
    b = seg.segment_registered(np.ascontiguousarray(reg.crop(scene.rgb)), reg.crop(scene.depth), thermal)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.confidence, b.confidence)


def test_prepare_is_the_input_segment_uses(seg, scene):
    norm = seg.prepare(scene.rgb, scene.depth, None)
    assert norm.image.shape == (1, 5, *SMALL_SIZE) and norm.image.dtype == np.float32
    assert norm.modalities.tolist() == [1, 1, 0] and norm.flags == {"thermal_absent": 1}
    a = seg.segment(scene.rgb, scene.depth, None)
    b = seg.segment_tensor(norm.image, norm.modalities)
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.confidence, b.confidence)
    with pytest.raises(InputError):
        seg.prepare(scene.rgb[:-1], scene.depth, scene.thermal)


def test_missing_thermal_switches_the_modality_off(seg, scene):
    r = seg.segment(scene.rgb, scene.depth, None)
    assert r.modalities == ("rgb", "depth") and r.flags == {"thermal_absent": 1}
    full = seg.segment(scene.rgb, scene.depth, scene.thermal)
    assert not np.array_equal(r.confidence, full.confidence)
    flagged = seg.segment(scene.rgb, scene.depth, scene.thermal, invalid={"thermal"})
    assert flagged.modalities == ("rgb", "depth")
    assert flagged.flags == {"thermal_invalid": 1, "thermal_absent": 1}
    assert np.array_equal(flagged.labels, r.labels)


def test_constant_thermal_is_flagged_not_nan(seg, scene):
    r = seg.segment(scene.rgb, scene.depth, np.full_like(scene.thermal, 21.0))
    # one fault, one flag: the whole frame's (checks), no crop-level thermal_constant beside it
    assert r.flags == {"thermal_frame_constant": 1} and r.modalities == ("rgb", "depth")
    assert np.isfinite(r.confidence).all()


def test_uint16_depth(seg, scene):
    z16 = np.round(scene.depth * 1000).astype(np.uint16)
    a = seg.segment(scene.rgb, z16, scene.thermal)
    b = seg.segment(scene.rgb, z16 * 0.001, scene.thermal)
    assert np.array_equal(a.labels, b.labels)


BAD = {
    "rgb wrong shape": lambda s: dict(rgb=s.rgb[:-1]),
    "rgb float": lambda s: dict(rgb=s.rgb.astype(np.float32)),
    "rgb 4 channels": lambda s: dict(rgb=np.zeros((*s.rgb.shape[:2], 4), np.uint8)),
    "rgb empty": lambda s: dict(rgb=np.zeros((0, 0, 3), np.uint8)),
    "rgb none": lambda s: dict(rgb=None),
    "rgb list": lambda s: dict(rgb=s.rgb.tolist()),
    "depth wrong shape": lambda s: dict(depth=s.depth.T),
    "depth int32": lambda s: dict(depth=s.depth.astype(np.int32)),
    "thermal on depth grid": lambda s: dict(thermal=s.depth),
    "thermal uint16": lambda s: dict(thermal=s.thermal.astype(np.uint16)),
    "thermal 3-d": lambda s: dict(thermal=s.thermal[..., None]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_inputs_raise_input_error_and_segmenter_recovers(seg, scene, case):
    frames = dict(rgb=scene.rgb, depth=scene.depth, thermal=scene.thermal) | BAD[case](scene)
    with pytest.raises(InputError) as err:
        seg.segment(**frames)
    assert "got" in str(err.value) or "required" in str(err.value)
    good = seg.segment(scene.rgb, scene.depth, scene.thermal)
    assert good.flags == {}


def test_bad_tensor_inputs(seg):
    with pytest.raises(InputError, match=r"\(1, 5, 72, 104\) float32"):
        seg.segment_tensor(np.zeros((1, 4, 72, 104), np.float32))
    with pytest.raises(InputError, match="NaN"):
        seg.segment_tensor(np.full((1, 5, 72, 104), np.nan, np.float32))
    with pytest.raises(InputError, match="invalid="):
        seg.segment(np.zeros((72, 160, 3), np.uint8), None, None, invalid={"lidar"})


def test_thread_safety(seg, scene):
    frames = [synthetic_scene(SMALL_CALIBRATION, seed=i) for i in range(3)]
    expected = [seg.segment(f.rgb, f.depth, f.thermal).labels for f in frames]
    before = seg.frames
    errors, results = [], {}

    def work(tid):
        try:
            for i, f in enumerate(frames):
                results[(tid, i)] = seg.segment(f.rgb, f.depth, f.thermal).labels
        except Exception as exc:  # collected, asserted below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert all(np.array_equal(results[(t, i)], expected[i]) for t in range(4) for i in range(3))
    assert seg.frames == before + 12


def test_stats(small_onnx, scene):
    s = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, stats_window=3)
    assert s.stats() == {"frames": {"segmented": 0, "with_deadline": 0, "late": 0, "rejected": 0}}
    for _ in range(5):
        s.segment(scene.rgb, scene.depth, scene.thermal)
    with pytest.raises(InputError):
        s.segment(scene.rgb[1:], scene.depth, scene.thermal)
    st = s.stats()
    assert set(st) == {*STAGES, "frames"} and st["total"]["count"] == 3 and s.frames == 5
    assert st["frames"] == {"segmented": 5, "with_deadline": 0, "late": 0, "rejected": 1}
    t = st["total"]
    assert t["p50"] <= t["p90"] <= t["p99"] <= t["max"] and t["mean"] > 0


def test_outputs_colorize_overlay_cost_save(seg, scene, tmp_path):
    r = seg.segment(scene.rgb, scene.depth, scene.thermal)
    colour = r.colorize()
    assert colour.shape == (*SMALL_SIZE, 3)
    i, j = 10, 20
    assert tuple(colour[i, j]) == contract.BASEPROD_CLASSES[r.labels[i, j]].color
    cost = r.cost_map()
    assert cost[i, j] == contract.BASEPROD_CLASSES[r.labels[i, j]].cost
    r.labels[0, 0] = 0
    assert r.cost_map(void_cost=255)[0, 0] == 255 and r.cost_map()[0, 0] == 0
    rgb = np.full((*SMALL_SIZE, 3), 100, np.uint8)
    ov = r.overlay(rgb, alpha=0.5)
    assert abs(int(ov[i, j, 0]) - (int(colour[i, j, 0]) + 100) / 2) <= 1
    with pytest.raises(InputError):
        r.overlay(rgb[:-1])
    png = r.save(tmp_path / "map.png")
    assert np.array_equal(cv2.imread(str(png))[..., ::-1], r.colorize())
    npz = np.load(r.save(tmp_path / "map.npz"))
    assert np.array_equal(npz["labels"], r.labels) and np.array_equal(npz["cost"], r.cost_map())


def test_model_file_errors(tmp_path, small_onnx):
    with pytest.raises(ModelError, match="does not exist"):
        Segmenter(tmp_path / "none.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ModelError, match="cannot load"):
        Segmenter(tmp_path / "junk.onnx")
    data = small_onnx.read_bytes()
    (tmp_path / "cut.onnx").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError):
        Segmenter(tmp_path / "cut.onnx")


def test_foreign_model_and_wrong_contract(tmp_path, small_onnx):
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    g = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    onnx.save(onnx.helper.make_model(g, opset_imports=[onnx.helper.make_opsetid("", 17)]), tmp_path / "foreign.onnx")
    with pytest.raises(ModelError, match="not an OmniUnet export"):
        Segmenter(tmp_path / "foreign.onnx")
    m = onnx.load(str(small_onnx))
    for p in m.metadata_props:
        if p.key == contract.KEY_CONTRACT:
            p.value = "2"
    onnx.save(m, tmp_path / "v2.onnx")
    with pytest.raises(ModelError, match="contract version 2"):
        Segmenter(tmp_path / "v2.onnx")
    for p in m.metadata_props:
        if p.key == contract.KEY_CONTRACT:
            p.value = "1"
        if p.key == contract.KEY_INPUT_SIZE:
            p.value = "[720, 900]"
        if p.key == contract.KEY_REGISTRATION_CROP:
            p.value = '{"columns": [200, 1100]}'  # consistent metadata; only the graph disagrees
    onnx.save(m, tmp_path / "lying.onnx")
    with pytest.raises(ModelError, match="signature"):
        Segmenter(tmp_path / "lying.onnx")


def test_calibration_size_mismatch(small_onnx):
    with pytest.raises(ModelError, match="72x104 but the calibration crops frames to 720x900"):
        Segmenter(small_onnx, calibration=MARTA)
    s = Segmenter(small_onnx)  # no calibration for this size: only registered frames
    with pytest.raises(ModelError, match="no calibration"):
        s.segment(np.zeros((720, 1280, 3), np.uint8), None, None)


def test_untrained_model_warns_once(tmp_path, small_config, caplog):
    from omniunet_export.exporter import export_onnx

    path = export_onnx(None, tmp_path / "u.onnx", height=72, width=104, untrained=True, untrained_config=small_config, verify=False)
    with caplog.at_level(logging.WARNING, logger="omniunet_edge"):
        s = Segmenter(path, device="cpu", calibration=SMALL_CALIBRATION)
        s.segment_tensor(np.zeros((1, 5, 72, 104), np.float32))
    assert [r.message for r in caplog.records].count(
        "u.onnx is an UNTRAINED export (random weights): its terrain maps are meaningless") == 1
    assert s.info.untrained


def test_cpu_session_and_missing_gpu_provider(small_onnx):
    s = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    assert s.providers == ["CPUExecutionProvider"]
    # onnxruntime 1.23 (Python 3.10's newest) cannot say which provider ran each node
    assert set(s.node_assignment()) == ({"CPUExecutionProvider"} if has_assignment_api() else set())
    assert s.warmup() > 0
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(ProviderError, match="available: "):
            Segmenter(small_onnx, device="cuda")


def test_summary_json_serialisable(seg, scene):
    r = seg.segment(scene.rgb, scene.depth, None)
    json.dumps({"flags": r.flags, "timings": r.timings, "modalities": r.modalities})
