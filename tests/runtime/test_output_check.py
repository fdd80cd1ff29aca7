"""The network's own output is checked on every frame: hostile graphs (real ONNX files edited
with the onnx package, run by real ONNX Runtime sessions) give a flagged, unusable map, never
a NaN map or an IndexError, and are refused at warm-up."""

from __future__ import annotations

import time

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from omniunet_edge import contract
from omniunet_edge.checks import output_fault
from omniunet_edge.errors import InputError, ModelError
from omniunet_edge.flags import MODEL_OUTPUT_INVALID
from omniunet_edge.result import UNKNOWN_COST, Segmentation
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter, warmup_tensor

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE

N_PIXELS = SMALL_SIZE[0] * SMALL_SIZE[1]
N_CLASSES = len(contract.BASEPROD_CLASSES)


@pytest.fixture(scope="module")
def small_proto(small_onnx) -> onnx.ModelProto:
    return onnx.load(str(small_onnx))


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(SMALL_CALIBRATION)


@pytest.fixture(scope="module")
def good(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def after_output(proto: onnx.ModelProto, output: str, op: str, constant: np.ndarray) -> onnx.ModelProto:
    """A copy of ``proto`` whose graph output ``output`` is ``op(original, constant)``: same
    signature and metadata, other values."""
    m = onnx.ModelProto()
    m.CopyFrom(proto)
    raw = output + "_raw"
    for node in m.graph.node:
        node.output[:] = [raw if o == output else o for o in node.output]
        node.input[:] = [raw if i == output else i for i in node.input]
    m.graph.initializer.append(numpy_helper.from_array(constant, output + "_k"))
    m.graph.node.append(helper.make_node(op, [raw, output + "_k"], [output]))
    return m


def with_nan_weight(proto: onnx.ModelProto, which: float = 0.0) -> onnx.ModelProto:
    """A copy with one float weight tensor all NaN: the first, ``which`` of the way through
    the float initializers, or the last (``which`` 1.0)."""
    m = onnx.ModelProto()
    m.CopyFrom(proto)
    floats = [t for t in m.graph.initializer if t.data_type == onnx.TensorProto.FLOAT and np.prod(t.dims) > 1]
    init = floats[min(len(floats) - 1, int(which * len(floats)))]
    arr = numpy_helper.to_array(init).copy()
    arr.reshape(-1)[:] = np.nan
    init.CopyFrom(numpy_helper.from_array(arr, init.name))
    return m


def load(tmp_path, proto, name="hostile.onnx") -> Segmenter:
    path = tmp_path / name
    onnx.save(proto, path)
    return Segmenter(path, device="cpu", calibration=SMALL_CALIBRATION)


def assert_unusable(r: Segmentation, bad_pixels: int | None = None):
    assert not r.usable and r.degraded
    assert MODEL_OUTPUT_INVALID in r.flags
    if bad_pixels is not None:
        assert r.flags[MODEL_OUTPUT_INVALID] == bad_pixels
    assert r.labels.shape == SMALL_SIZE and r.labels.dtype == np.uint8 and not r.labels.any()
    assert r.confidence.shape == SMALL_SIZE and r.confidence.dtype == np.float32
    assert np.isfinite(r.confidence).all() and not r.confidence.any()
    for cost in (r.cost_map(), r.cost_map(void_cost=0), r.cost_map(void_cost=10)):
        assert cost.dtype == np.float32 and np.all(cost == UNKNOWN_COST)
    colour = r.colorize()  # no IndexError
    assert np.all(colour == contract.BASEPROD_CLASSES[0].color)
    r.overlay(np.zeros((*SMALL_SIZE, 3), np.uint8))


def one_line_model_error(fn, match):
    with pytest.raises(ModelError, match=match) as err:
        fn()
    assert "\n" not in str(err.value)
    return str(err.value)


# -- hostile graphs ---------------------------------------------------------------------------


@pytest.mark.parametrize("which", [0.0, 0.5, 1.0])
def test_nan_weights_give_an_unusable_map_and_are_refused_at_warmup(tmp_path, small_proto, scene, which):
    seg = load(tmp_path, with_nan_weight(small_proto, which))  # loads: construction runs nothing
    r = seg.segment(scene.rgb, scene.depth, scene.thermal)
    assert_unusable(r)
    assert r.modalities == ("rgb", "depth", "thermal")  # what the network was given
    t = seg.segment_tensor(np.zeros((1, 5, *SMALL_SIZE), np.float32))
    assert_unusable(t)
    assert seg.stats()["frames"]["segmented"] == 2  # still results, still counted
    msg = one_line_model_error(seg.warmup, "refused: at warm-up on the built-in synthetic sample")
    assert "NaN" in msg and "hostile.onnx" in msg


@pytest.mark.parametrize("added", [8, 100, 248])
def test_labels_beyond_the_class_count(tmp_path, small_proto, scene, added):
    seg = load(tmp_path, after_output(small_proto, "labels", "Add", np.array(added, np.uint8)))
    r = seg.segment(scene.rgb, scene.depth, scene.thermal)
    assert_unusable(r, N_PIXELS)  # every label moved to >= 8
    r.save(tmp_path / "map.png")
    r.save(tmp_path / "map.npz")
    npz = np.load(tmp_path / "map.npz")
    assert not npz["usable"] and np.all(npz["cost"] == UNKNOWN_COST)
    assert "labels >= the class count 8" in one_line_model_error(seg.warmup, "breaks the contract")


def test_a_few_bad_labels_make_the_whole_map_unusable(tmp_path, small_proto, scene, good):
    bump = np.zeros((1, *SMALL_SIZE), np.uint8)
    bump[0, 3, 5] = bump[0, 40, 100] = bump[0, 71, 0] = 200
    seg = load(tmp_path, after_output(small_proto, "labels", "Add", bump))
    r = seg.segment(scene.rgb, scene.depth, scene.thermal)
    assert_unusable(r, 3)
    ok = good.segment(scene.rgb, scene.depth, scene.thermal)
    assert ok.usable and ok.flags == {}


def test_confidence_above_one(tmp_path, small_proto, scene, good):
    seg = load(tmp_path, after_output(small_proto, "confidence", "Mul", np.array(2.0, np.float32)))
    r = seg.segment(scene.rgb, scene.depth, scene.thermal)
    expected = int(np.count_nonzero(good.segment(scene.rgb, scene.depth, scene.thermal).confidence > 0.5))
    assert expected > 0
    assert_unusable(r, expected)
    assert "outside [0, 1]" in one_line_model_error(seg.warmup, "confidence")


@pytest.mark.parametrize("value,what", [(-1.0, "outside"), (np.inf, "inf"), (np.nan, "NaN")])
def test_one_bad_confidence_pixel(tmp_path, small_proto, scene, value, what):
    k = np.ones((1, *SMALL_SIZE), np.float32)
    k[0, 10, 20] = value
    seg = load(tmp_path, after_output(small_proto, "confidence", "Mul", k))
    r = seg.segment_registered(*registered(scene))
    assert_unusable(r, 1)
    assert what in one_line_model_error(seg.warmup, "confidence")


def test_negative_confidence_everywhere(tmp_path, small_proto, scene):
    seg = load(tmp_path, after_output(small_proto, "confidence", "Mul", np.array(-1.0, np.float32)))
    assert_unusable(seg.segment(scene.rgb, scene.depth, None), N_PIXELS)


def test_unusable_map_keeps_the_input_flags_and_deadline(tmp_path, small_proto, scene):
    seg = load(tmp_path, with_nan_weight(small_proto))
    r = seg.segment(scene.rgb, scene.depth, None, deadline_ms=1e-3)
    assert_unusable(r)
    assert r.flags["thermal_absent"] == 1 and r.late and r.flags["late"] == 1


def test_warmup_without_calibration_uses_the_tensor(tmp_path, small_proto, small_onnx):
    path = tmp_path / "nan.onnx"
    onnx.save(with_nan_weight(small_proto), path)
    seg = Segmenter(path, device="cpu")  # 72x104 is not the MaRTA size: no calibration
    assert seg.calibration is None
    one_line_model_error(seg.warmup, "on the built-in warm-up tensor")
    fine = Segmenter(small_onnx, device="cpu")
    assert fine.warmup(2) > 0 and fine.stats()["frames"]["segmented"] == 0


def test_good_model_warms_up_without_counting_frames(good):
    before = good.stats()["frames"]
    assert good.warmup() > 0 and good.warmup(0) > 0
    assert good.stats()["frames"] == before
    with pytest.raises(InputError, match="runs"):
        good.warmup("2")


def test_warmup_tensor_is_deterministic_and_normalised():
    a, b = warmup_tensor(SMALL_SIZE), warmup_tensor(SMALL_SIZE)
    assert a.shape == (1, 5, *SMALL_SIZE) and a.dtype == np.float32 and a.flags.c_contiguous
    assert np.array_equal(a, b) and a.min() >= 0 and a.max() <= 1
    assert all(a[0, c].std() > 0 for c in range(5))  # no constant channel


def test_session_warmup_checks_its_output(tmp_path, small_proto):
    seg = load(tmp_path, after_output(small_proto, "labels", "Add", np.array(50, np.uint8)))
    one_line_model_error(seg.session.warmup, "on a blank input at warm-up")


# -- inputs outside the contract's range ------------------------------------------------------


@pytest.mark.parametrize("value", [3e38, -3e38, 1.0000001, -1e-7, 2.0, 255.0])
def test_tensor_values_outside_unit_range_are_refused(good, value):
    image = np.full((1, 5, *SMALL_SIZE), 0.5, np.float32)
    image[0, 3, 7, 9] = value
    with pytest.raises(InputError, match=r"\[0, 1\]") as err:
        good.segment_tensor(image)
    assert "\n" not in str(err.value)
    with pytest.raises(InputError):
        good.segment_tensor(np.full((1, 5, *SMALL_SIZE), value, np.float32))


@pytest.mark.parametrize("weights", [[1, 3e38, 1], [1, 1, 2], [1, -1, 1], [2, 1, 1], [1, np.inf, 0],
                                     [0, 1, 1], [np.nan, 1, 1], [3e39, 1, 1], "111", [True, "x", 1],
                                     np.array(["a", "b", "c"])])
def test_modality_weights_outside_unit_range_are_refused(good, weights):
    with pytest.raises(InputError, match="modalities must be 3 weights in"):
        good.segment_tensor(np.zeros((1, 5, *SMALL_SIZE), np.float32), weights)


def test_edge_of_the_range_is_accepted(good):
    for fill in (0.0, 1.0):
        r = good.segment_tensor(np.full((1, 5, *SMALL_SIZE), fill, np.float32))
        assert r.usable and r.flags == {} and np.isfinite(r.confidence).all()
    half = good.segment_tensor(warmup_tensor(SMALL_SIZE), np.array([1, 0.5, 0], np.float32))
    assert half.usable and half.modalities == ("rgb", "depth")


# -- the check itself -------------------------------------------------------------------------


def outputs(h=4, w=5):
    return np.ones((1, h, w), np.uint8), np.full((1, h, w), 0.5, np.float32)


def test_output_fault_unit():
    labels, conf = outputs()
    assert output_fault(labels, conf, 8, (1, 4, 5)) is None
    assert output_fault(labels, np.zeros_like(conf), 8, (1, 4, 5)) is None  # [0, 1] inclusive
    assert output_fault(labels, np.ones_like(conf), 8, (1, 4, 5)) is None
    assert output_fault(np.full_like(labels, 7), conf, 8, (1, 4, 5)) is None
    bad_l = labels.copy()
    bad_l[0, 1, 1] = 8
    bad_c = conf.copy()
    bad_c[0, 1, 1] = np.nan  # the same pixel: counted once
    bad_c[0, 2, 2] = np.inf
    bad_c[0, 3, 3] = -0.0001
    f = output_fault(bad_l, bad_c, 8, (1, 4, 5))
    assert f.pixels == 3
    assert f.reason == "1 labels >= the class count 8 (up to 8); confidence 1 NaN, 1 inf, 1 outside [0, 1]"
    for lab, con in [(labels[0], conf), (labels, conf[0]), (labels.astype(np.int64), conf),
                     (labels, conf.astype(np.float64)), (None, conf), (labels.tolist(), conf),
                     (np.ones((1, 5, 4), np.uint8), conf)]:
        f = output_fault(lab, con, 8, (1, 4, 5))
        assert f.pixels == 20 and "the contract says (1, 4, 5)" in f.reason


def test_unusable_constructor():
    flags = {"thermal_absent": 1}
    r = Segmentation.unusable(SMALL_SIZE, contract.BASEPROD_CLASSES, ("rgb",), flags, 12)
    assert r.flags == {"thermal_absent": 1, MODEL_OUTPUT_INVALID: 12}
    assert_unusable(r, 12)


def test_output_check_is_cheap_on_the_model_size():
    """Three reductions: well under a millisecond at 720x900 on this 2-core machine (the
    published network takes about 1.2 s a frame); bound generously for a shared CI box."""
    rng = np.random.default_rng(0)
    labels = rng.integers(0, N_CLASSES, (1, 720, 900), dtype=np.uint8)
    conf = rng.uniform(0.2, 1.0, (1, 720, 900)).astype(np.float32)
    best = min(_timed(lambda: output_fault(labels, conf, N_CLASSES, (1, 720, 900))) for _ in range(20))
    assert best < 0.02, best


def _timed(fn) -> float:
    t0 = time.perf_counter()
    assert fn() is None
    return time.perf_counter() - t0


def registered(scene):
    from omniunet_edge.registration import Registrar

    reg = Registrar(SMALL_CALIBRATION)
    d = scene.depth.astype(np.float64)
    return np.ascontiguousarray(reg.crop(scene.rgb)), reg.crop(d), reg.register(scene.thermal, d)
