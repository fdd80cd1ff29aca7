"""Constructor settings are checked once, at construction, with the setting's name in a
one-line error; a calibration may be given as a path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from omniunet_edge.errors import CalibrationError, InputError, ModelError, ProviderError
from omniunet_edge.providers import CUDAConfig, TensorRTConfig
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.session import ModelSession

from ..conftest import SMALL_CALIBRATION

BAD_SETTINGS = {
    "depth_scale": ["0.001", 0, 0.0, -0.001, math.nan, math.inf, True, None, [0.001]],
    "stats_window": [-1, 0, 1.5, "10", True, None],
    "threads": ["2", 0, -1, 2.5, True, 10**6, math.nan],
    "bgr": ["yes", "False", 1, 0, None, 1.0],
    "sampling": [3, "nearest", None, "FLOOR", b"floor"],
    "deadline_ms": [0, -5, math.nan, "10", True],
    "device": [None, 3, ["cpu"], b"cpu"],
    "calibration": [42, {"crop": [28, 132]}, [1, 2], 1.5],
    "tensorrt": ["fp16", {"fp16": True}, 1],
    "cuda": [{}, "0", 0],
}


def one_line(exc_type, fn, match=None):
    with pytest.raises(exc_type, match=match) as err:
        fn()
    msg = str(err.value)
    assert msg and "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("name,value", [(k, v) for k, vs in BAD_SETTINGS.items() for v in vs],
                         ids=lambda x: repr(x)[:20])
def test_bad_settings_are_refused_at_construction(small_onnx, name, value):
    msg = one_line(InputError, lambda: Segmenter(small_onnx, **{"device": "cpu", "calibration": SMALL_CALIBRATION,
                                                                 name: value}))
    assert name in msg


@pytest.mark.parametrize("value", [None, 3, 3.5, ["m.onnx"], b"m.onnx"])
def test_model_path_of_the_wrong_type(value):
    assert "model_path" in one_line(ModelError, lambda: Segmenter(value, device="cpu"))
    one_line(ModelError, lambda: ModelSession(value, "cpu"))


def test_model_path_that_cannot_be_a_path():
    one_line(ModelError, lambda: Segmenter("a\0b.onnx", device="cpu"))
    one_line(ModelError, lambda: Segmenter("", device="cpu"), match="not a regular file")


def test_unknown_device_string_is_still_a_provider_error(small_onnx):
    one_line(ProviderError, lambda: Segmenter(small_onnx, device="gpu"), match="device must be one of")


def test_good_settings_of_other_numeric_types(small_onnx):
    s = synthetic_scene(SMALL_CALIBRATION)
    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, depth_scale=np.float32(0.001),
                    threads=np.int64(1), bgr=np.bool_(False), stats_window=np.int32(5), sampling="bilinear",
                    deadline_ms=np.float32(1e6), tensorrt=TensorRTConfig(), cuda=CUDAConfig())
    assert isinstance(seg.depth_scale, float) and seg.bgr is False
    z16 = np.round(s.depth * 1000).astype(np.uint16)
    r = seg.segment(s.rgb, z16, s.thermal)
    assert r.usable and r.flags == {}
    assert Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, depth_scale=1).depth_scale == 1.0


def test_bad_sampling_is_refused_without_a_calibration(small_onnx):
    """Before, sampling was only looked at by the registrar, which a Segmenter without a
    calibration never builds."""
    one_line(InputError, lambda: Segmenter(small_onnx, device="cpu", sampling="cubic"), match="sampling")


@pytest.mark.parametrize("as_path", [str, lambda p: p])
def test_calibration_path_is_loaded(small_onnx, tmp_path, as_path):
    path = tmp_path / "rig.json"
    SMALL_CALIBRATION.save(path)
    seg = Segmenter(small_onnx, device="cpu", calibration=as_path(path))
    assert seg.calibration == SMALL_CALIBRATION
    s = synthetic_scene(SMALL_CALIBRATION)
    assert seg.segment(s.rgb, s.depth, s.thermal).flags == {}


def test_bad_calibration_path(small_onnx, tmp_path):
    one_line(CalibrationError, lambda: Segmenter(small_onnx, device="cpu", calibration=str(tmp_path / "none.json")),
             match="cannot read calibration")
    (tmp_path / "list.json").write_text("[1, 2]")
    one_line(CalibrationError, lambda: Segmenter(small_onnx, device="cpu", calibration=tmp_path / "list.json"))


def test_session_settings(small_onnx):
    for bad in ("2", 0, True, 2000):
        one_line(InputError, lambda bad=bad: ModelSession(small_onnx, "cpu", threads=bad), match="threads")
    one_line(InputError, lambda: ModelSession(small_onnx, None), match="device")
    one_line(InputError, lambda: ModelSession(small_onnx, "cpu", cuda="0"), match="cuda")
    assert ModelSession(small_onnx, "cpu", threads=1).size == SMALL_CALIBRATION.output_size
