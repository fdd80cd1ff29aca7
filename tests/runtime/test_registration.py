"""Registration against a deliberately slow per-pixel oracle written from pipeline.md."""

from __future__ import annotations

import math

import numpy as np
import pytest

from omniunet_edge.calibration import MARTA, Calibration, Intrinsics
from omniunet_edge.errors import CalibrationError, InputError
from omniunet_edge.registration import Registrar, depth_to_metres

from ..conftest import SMALL_CALIBRATION


def oracle(cal: Calibration, thermal: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """The published per-pixel loop, then the crop."""
    d_, t_ = cal.depth, cal.thermal
    r_ = cal.rotation
    tx, ty, tz = cal.translation
    out = np.zeros((d_.height, d_.width), dtype=thermal.dtype)
    for r in range(d_.height):
        for c in range(cal.crop[0], cal.crop[1]):  # the rest is cropped away
            d = float(depth[r, c])
            x = (c - d_.cx) * d / d_.fx
            y = (r - d_.cy) * d / d_.fy
            z = d
            if cal.has_rotation:
                x, y, z = (r_[0][0] * x + r_[0][1] * y + r_[0][2] * z + tx,
                           r_[1][0] * x + r_[1][1] * y + r_[1][2] * z + ty,
                           r_[2][0] * x + r_[2][1] * y + r_[2][2] * z + tz)
            else:
                x, y, z = x + tx, y + ty, z + tz
            if z <= 0 or math.isnan(z):
                continue
            u = x * t_.fx / z + t_.cx
            v = y * t_.fy / z + t_.cy
            if 1 <= u <= t_.width and 1 <= v <= t_.height:
                out[r, c] = thermal[math.floor(v), math.floor(u)]
    return out[:, cal.crop[0]:cal.crop[1]]


def random_frames(cal: Calibration, seed: int):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 12.0, (cal.depth.height, cal.depth.width))
    depth[rng.random(depth.shape) < 0.05] = 0.0  # RealSense "no depth"
    depth[rng.random(depth.shape) < 0.01] = np.nan
    thermal = rng.uniform(-10.0, 60.0, (cal.thermal.height, cal.thermal.width)).astype(np.float32)
    return thermal, depth


@pytest.mark.parametrize("seed", range(4))
def test_floor_equals_oracle_on_random_frames(seed):
    thermal, depth = random_frames(SMALL_CALIBRATION, seed)
    ours = Registrar(SMALL_CALIBRATION).register(thermal, depth)
    ref = oracle(SMALL_CALIBRATION, thermal, depth)
    assert ours.dtype == thermal.dtype and ours.shape == (72, 104)
    assert np.array_equal(ours, ref)
    assert 0 < np.count_nonzero(ours) < ours.size  # some pixels in view, some not


def test_floor_equals_oracle_full_marta_frame():
    thermal, depth = random_frames(MARTA, 7)
    assert np.array_equal(Registrar(MARTA).register(thermal, depth), oracle(MARTA, thermal, depth))


def test_with_rotation_equals_oracle():
    a = math.radians(2.0)
    rot = ((math.cos(a), -math.sin(a), 0.0), (math.sin(a), math.cos(a), 0.0), (0.0, 0.0, 1.0))
    cal = Calibration(SMALL_CALIBRATION.depth, SMALL_CALIBRATION.thermal, rot, SMALL_CALIBRATION.translation, SMALL_CALIBRATION.crop)
    thermal, depth = random_frames(cal, 3)
    assert np.array_equal(Registrar(cal).register(thermal, depth), oracle(cal, thermal, depth))


def test_row_and_column_zero_never_sampled_and_zero_depth_is_out_of_view():
    thermal, depth = random_frames(MARTA, 1)
    thermal[0, :] = 1e6
    thermal[:, 0] = 1e6
    out = Registrar(MARTA).register(thermal, depth)
    assert out.max() < 1e6
    assert np.all(out[depth[:, 200:1100] == 0] == 0)


def test_uint16_depth_equals_metres():
    thermal, depth = random_frames(SMALL_CALIBRATION, 2)
    z16 = np.nan_to_num(depth * 1000).round().astype(np.uint16)
    reg = Registrar(SMALL_CALIBRATION)
    assert np.array_equal(reg.register(thermal, depth_to_metres(z16)), reg.register(thermal, z16 * 0.001))
    with pytest.raises(InputError, match="uint16"):
        depth_to_metres(z16.astype(np.int32))


def test_bilinear_reproduces_a_linear_ramp():
    cal = SMALL_CALIBRATION
    cols = np.arange(cal.thermal.width, dtype=np.float64)
    thermal = np.tile(2.0 * cols + 3.0, (cal.thermal.height, 1))
    depth = np.full((cal.depth.height, cal.depth.width), 3.0)
    reg = Registrar(cal, sampling="bilinear")
    out = reg.register(thermal, depth)
    u, _, valid = reg.project(depth)
    inner = valid & (u > 1.5) & (u < cal.thermal.width - 1.5)
    np.testing.assert_allclose(out[inner], 2.0 * (u[inner] - 0.5) + 3.0, rtol=1e-12)
    assert np.all(out[~valid] == 0)


def test_unknown_sampling():
    with pytest.raises(InputError, match="sampling"):
        Registrar(MARTA, sampling="nearest")


def test_calibration_round_trip(tmp_path):
    path = tmp_path / "cal.json"
    SMALL_CALIBRATION.save(path)
    assert Calibration.load(path) == SMALL_CALIBRATION
    assert MARTA.output_size == (720, 900)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(rotation=((1.0, 0.1, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))), "orthonormal"),
        (dict(crop=(200, 1400)), "crop"),
        (dict(depth=Intrinsics(-1.0, 1.0, 0.0, 0.0, 10, 10)), "positive"),
        (dict(thermal=Intrinsics(1.0, 1.0, float("nan"), 0.0, 10, 10)), "finite"),
    ],
)
def test_bad_calibration(kwargs, match):
    with pytest.raises(CalibrationError, match=match):
        Calibration(**kwargs)


def test_malformed_calibration_file(tmp_path):
    (tmp_path / "a.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="cannot read"):
        Calibration.load(tmp_path / "a.json")
    (tmp_path / "b.json").write_text('{"depth": {}}')
    with pytest.raises(CalibrationError, match="malformed"):
        Calibration.load(tmp_path / "b.json")
