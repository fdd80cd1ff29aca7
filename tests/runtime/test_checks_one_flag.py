"""One fault, one flag (omniunet_edge.checks): each whole-frame fault gives exactly one flag,
named for the sensor whose frame has it, and a frame unusable as a whole (every pixel
missing, constant, in another unit) switches its sensor off the same way for depth and
thermal. Before: Kelvin thermal was flagged and kept (or dropped as thermal_constant),
millimetre depth gave three flags, and an all-NaN depth frame reported thermal_constant."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge.checks import sensor_faults, switched_off
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION,
                     stream=False)  # unrelated frames, one scene again and again: not a stuck camera


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(SMALL_CALIBRATION, seed=3)


def _holes(d):
    d = d.astype(np.float64).copy()
    d[::3, ::2] = 0.0  # RealSense holes: the clamped millimetre channel would be the hole mask
    return d


# (sensor, fault, frame maker, the one flag)
UNUSABLE = [
    ("thermal", "kelvin", lambda s: s.thermal.astype(np.float64) + 273.15, {"thermal_likely_kelvin": 1}),
    ("depth", "millimetres", lambda s: s.depth.astype(np.float64) * 1000.0, {"depth_likely_millimetres": 1}),
    ("depth", "millimetres with holes", lambda s: _holes(s.depth) * 1000.0, {"depth_likely_millimetres": 1}),
    ("thermal", "all NaN", lambda s: np.full(s.thermal.shape, np.nan), {"thermal_frame_nonfinite_pixels": None}),
    ("depth", "all NaN", lambda s: np.full(s.depth.shape, np.nan), {"depth_frame_nonfinite_pixels": None}),
    ("thermal", "constant", lambda s: np.full(s.thermal.shape, 21.0), {"thermal_frame_constant": 1}),
    ("depth", "all holes (zero)", lambda s: np.zeros(s.depth.shape), {"depth_frame_constant": 1}),
]


@pytest.mark.parametrize("sensor,fault,make,expected", UNUSABLE, ids=[u[1] + " " + u[0] for u in UNUSABLE])
def test_an_unusable_frame_gives_one_flag_and_switches_its_sensor_off(seg, scene, sensor, fault, make, expected):
    frames = {"depth": scene.depth, "thermal": scene.thermal}
    frames[sensor] = make(scene)
    expected = {k: (frames[sensor].size if v is None else v) for k, v in expected.items()}
    r = seg.segment(scene.rgb, frames["depth"], frames["thermal"])
    if sensor == "depth":  # thermal is registered through depth: its own state, one flag, never thermal_constant
        expected["thermal_unregistrable_without_depth"] = 1
    assert r.flags == expected, r.flags
    assert sensor not in r.modalities and (sensor == "thermal" or "thermal" not in r.modalities)
    # switched off exactly as if the sensor had sent nothing (the network saw no trace of it)
    without = seg.segment(scene.rgb, None if sensor == "depth" else frames["depth"],
                          None if sensor == "thermal" else frames["thermal"])
    assert np.array_equal(r.labels, without.labels) and np.array_equal(r.confidence, without.confidence)


@pytest.mark.parametrize("sensor,fault,make,expected", UNUSABLE, ids=[u[1] + " " + u[0] for u in UNUSABLE])
def test_the_same_rule_on_registered_frames(seg, scene, sensor, fault, make, expected):
    """Registered frames: thermal does not depend on depth there, so only the faulty sensor goes."""
    reg = Registrar(SMALL_CALIBRATION)
    d = scene.depth.astype(np.float64)
    frames = {"depth": reg.crop(d), "thermal": reg.register(scene.thermal, d)}
    raw = make(scene)
    bad = reg.crop(raw) if sensor == "depth" else np.full(seg.size, np.nan) if np.isnan(raw).all() \
        else np.full(seg.size, 21.0) if fault == "constant" else reg.register(raw, d)
    frames[sensor] = bad
    rgb = np.ascontiguousarray(reg.crop(scene.rgb))
    r = seg.segment_registered(rgb, frames["depth"], frames["thermal"])
    expected = {k: (bad.size if v is None else v) for k, v in expected.items()}
    assert r.flags == expected, r.flags
    other = "thermal" if sensor == "depth" else "depth"
    assert r.modalities == tuple(m for m in ("rgb", "depth", "thermal") if m != sensor) and other in r.modalities


def test_millimetre_depth_is_one_fault_not_also_implausible():
    d = synthetic_scene(SMALL_CALIBRATION, seed=1).depth.astype(np.float64) * 1000.0
    faults = sensor_faults("depth", d)
    assert faults == {"depth_likely_millimetres": 1}
    assert switched_off("depth", faults, d.size) == "depth_likely_millimetres"


def test_switched_off_names_the_reason_and_keeps_partial_faults():
    assert switched_off("thermal", {"thermal_likely_kelvin": 1}, 10) == "thermal_likely_kelvin"
    assert switched_off("depth", {"depth_frame_nonfinite_pixels": 10}, 10) == "depth_frame_nonfinite_pixels"
    assert switched_off("thermal", {"thermal_frame_constant": 1}, 10) == "thermal_frame_constant"
    # some pixels missing or out of range: the frame is still used
    assert switched_off("depth", {"depth_frame_nonfinite_pixels": 9, "depth_frame_implausible_pixels": 1}, 10) is None
    assert switched_off("thermal", {}, 10) is None


def test_partial_faults_still_run_the_sensor(seg, scene):
    t = scene.thermal.astype(np.float64).copy()
    t[::7, ::5] = np.nan
    r = seg.segment(scene.rgb, scene.depth, t)
    assert r.flags["thermal_frame_nonfinite_pixels"] == int(np.isnan(t).sum())
    assert r.modalities == ("rgb", "depth", "thermal")
