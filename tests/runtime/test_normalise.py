"""Normalisation formulas (pipeline.md) and the flags for degraded frames."""

from __future__ import annotations

import numpy as np

from omniunet_edge.normalise import normalise


def frames(seed=0, h=24, w=32):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(-1.0, 14.0, (h, w))
    thermal = rng.uniform(-20.0, 70.0, (h, w))
    return rgb, depth, thermal


def test_published_formulas():
    rgb, depth, thermal = frames()
    n = normalise(rgb, depth, thermal)
    assert n.image.dtype == np.float32 and n.image.shape == (1, 5, 24, 32)
    np.testing.assert_array_equal(n.image[0, :3], np.moveaxis(rgb, -1, 0) / np.float32(255))
    d = np.clip(depth, 0, 10)
    np.testing.assert_array_equal(n.image[0, 3], ((d - d.min()) / (d.max() - d.min())).astype(np.float32))
    t = np.clip(thermal, 0, 50)
    np.testing.assert_array_equal(n.image[0, 4], ((t - t.min()) / (t.max() - t.min())).astype(np.float32))
    assert n.modalities.tolist() == [1, 1, 1] and n.flags == {} and n.used == ("rgb", "depth", "thermal")


def test_bgr_input_is_reordered():
    rgb, depth, thermal = frames()
    assert np.array_equal(normalise(rgb[..., ::-1].copy(), depth, thermal, bgr=True).image, normalise(rgb, depth, thermal).image)


def test_constant_depth_is_a_zero_channel_flagged_and_switched_off():
    rgb, _, thermal = frames()
    n = normalise(rgb, np.full((24, 32), 3.0), thermal)
    assert np.all(n.image[0, 3] == 0) and not np.isnan(n.image).any()
    assert n.flags == {"depth_constant": 1}
    assert n.modalities.tolist() == [1, 0, 1]


def test_nonfinite_pixels_are_missing_and_counted():
    rgb, depth, thermal = frames()
    thermal[0, :5] = np.nan
    thermal[1, 0] = np.inf
    n = normalise(rgb, depth, thermal)
    assert n.flags == {"thermal_nonfinite_pixels": 6}
    assert not np.isnan(n.image).any()
    assert np.all(n.image[0, 4, 0, :5] == 0) and n.image[0, 4, 1, 0] == 0
    finite = np.clip(thermal[np.isfinite(thermal)], 0, 50)
    t = np.clip(thermal[5, 5], 0, 50)
    assert n.image[0, 4, 5, 5] == np.float32((t - finite.min()) / (finite.max() - finite.min()))
    assert n.modalities.tolist() == [1, 1, 1]


def test_all_missing_thermal_is_switched_off():
    rgb, depth, _ = frames()
    n = normalise(rgb, depth, np.full((24, 32), np.nan))
    assert n.flags == {"thermal_nonfinite_pixels": 24 * 32}
    assert n.modalities.tolist() == [1, 1, 0] and np.all(n.image[0, 4] == 0)


def test_absent_sensor_and_model_without_tokenizer():
    rgb, depth, thermal = frames()
    n = normalise(rgb, None, thermal)
    assert n.flags == {"depth_absent": 1} and n.used == ("rgb", "thermal")
    m = normalise(rgb, depth, thermal, model_modalities=("rgb", "thermal"))
    assert m.flags == {"depth_not_in_model": 1} and m.used == ("rgb", "thermal")


def test_constant_rgb_is_flagged():
    _, depth, thermal = frames()
    n = normalise(np.zeros((24, 32, 3), np.uint8), depth, thermal)
    assert n.flags == {"rgb_constant": 1}
