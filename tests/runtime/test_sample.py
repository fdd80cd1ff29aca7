"""The synthetic scene: its class map lies on its frames, and ``vary`` draws other layouts
without touching the fixed scene the rest of the project uses."""

from __future__ import annotations

import hashlib

import numpy as np

from omniunet_edge.contract import BASEPROD_CLASSES
from omniunet_edge.sample import MARTA, SCENE_CLASSES, SMALL_RIG, synthetic_scene


def _digest(s) -> str:
    h = hashlib.sha256()
    for a in (s.rgb, s.depth, s.thermal):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_the_fixed_scene_is_the_one_it_always_was():
    """Frames of the small rig's scene, seed 0, as the code before the class map made them."""
    assert _digest(synthetic_scene(SMALL_RIG, 0)) == "aac0c6d56235c0f67bdb986e0edf8cca2057b1502a1c320ad82011d702c02cc7"


def test_the_class_map_lies_on_the_frames():
    s = synthetic_scene(SMALL_RIG, 0)
    assert s.labels.shape == s.depth.shape and s.labels.dtype == np.uint8
    names = {c.index: c.name for c in BASEPROD_CLASSES}
    assert [names[SCENE_CLASSES[k]] for k in ("soil", "sand", "rock", "bush")] == ["Compact", "Sandy", "Rock", "Vegetation"]
    rgb = s.rgb.astype(float)
    for region, colour in (("soil", (150, 120, 85)), ("sand", (205, 170, 110)), ("rock", (110, 108, 104)),
                           ("bush", (70, 120, 40))):
        mask = s.labels == SCENE_CLASSES[region]
        assert mask.sum() > 50, region
        np.testing.assert_allclose(rgb[mask].mean(axis=0), colour, atol=2.0, err_msg=region)


def test_sky_is_labelled_void_where_there_is_no_depth():
    s = synthetic_scene(MARTA, 0, vary=True)
    sky = s.depth == 0
    assert sky.any() == (s.labels == SCENE_CLASSES["sky"]).any()
    np.testing.assert_array_equal(s.labels[sky], SCENE_CLASSES["sky"])


def test_vary_draws_a_layout_per_seed():
    a, b, a2 = (synthetic_scene(SMALL_RIG, seed, vary=True) for seed in (3, 4, 3))
    np.testing.assert_array_equal(a.labels, a2.labels)
    assert _digest(a) == _digest(a2)
    assert not np.array_equal(a.labels, b.labels)
    fixed = synthetic_scene(SMALL_RIG, 3)
    assert not np.array_equal(a.labels, fixed.labels)
    # the fixed scene's layout does not depend on the seed, only its noise does
    np.testing.assert_array_equal(fixed.labels, synthetic_scene(SMALL_RIG, 4).labels)
