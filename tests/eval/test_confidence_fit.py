"""The confidence fit's arithmetic (omniunet_edge.confidence) on synthetic logits: the
temperature search finds a known temperature, the ECE of a calibrated set is ~0 and of an
overconfident one is not, the unknown rule, the out-of-distribution fit."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge import confidence as cf
from omniunet_edge.contract import TEMPERATURE_RANGE


def sampled(rng, n: int, c: int, temperature: float):
    """Logits whose classes are drawn from softmax(logits / temperature): that temperature
    is the true one."""
    logits = rng.normal(0, 3, (n, c))
    p = cf.softmax(logits, temperature, axis=1)
    target = (p.cumsum(axis=1) > rng.random((n, 1))).argmax(axis=1)
    return logits, target


@pytest.mark.parametrize("true_t", [0.5, 1.0, 2.5])
def test_temperature_fit_recovers_a_known_temperature(true_t):
    logits, target = sampled(np.random.default_rng(1), 40000, 6, true_t)
    t = cf.fit_temperature(logits, target)
    assert abs(t - true_t) / true_t < 0.05, t
    assert cf.nll(logits, target, t) <= cf.nll(logits, target, true_t) + 1e-9


def test_temperature_stays_in_its_range():
    logits = np.array([[10.0, 0.0]] * 50)  # always right: the sharper the better, down to the floor
    t = cf.fit_temperature(logits, np.zeros(50, int))
    assert TEMPERATURE_RANGE[0] <= t < 0.5
    wrong = cf.fit_temperature(logits, np.ones(50, int))  # always wrong: as flat as allowed
    assert wrong == pytest.approx(TEMPERATURE_RANGE[1], rel=1e-3)
    with pytest.raises(ValueError, match="N >= 1"):
        cf.fit_temperature(np.zeros((0, 3)), np.zeros(0, int))


def test_ece_of_a_calibrated_set_is_near_zero_and_of_an_overconfident_one_is_not():
    rng = np.random.default_rng(2)
    conf = rng.uniform(0.2, 1.0, 200000)
    correct = rng.random(conf.size) < conf  # right exactly as often as it says
    rel = cf.Reliability()
    rel.add(conf, correct)
    assert rel.ece() < 0.005
    over = cf.Reliability()
    over.add(np.minimum(1.0, conf + 0.15), correct)  # says 15 points more than it is
    assert over.ece() > 0.1
    assert sum(b["pixels"] for b in rel.table()) == conf.size and len(rel.table()) == cf.ECE_BINS


def test_ece_skips_the_pixels_not_counted():
    rel = cf.Reliability()
    conf = np.array([[0.9, 0.9], [0.9, 0.9]])
    correct = np.array([[True, False], [True, True]])
    rel.add(conf, correct, counted=np.array([[True, False], [True, True]]))  # the wrong one is void
    assert rel.pixels == 3 and rel.ece() == pytest.approx(0.1)


def test_unknown_threshold_is_the_top_of_the_highest_bin_right_less_than_half_the_time():
    rng = np.random.default_rng(3)
    conf = rng.uniform(0, 1, 100000)
    correct = rng.random(conf.size) < np.where(conf < 0.62, 0.3, 0.9)
    # 0.60-0.65 mixes both: right 0.3 of the time below 0.62, 0.9 above: 0.54 overall.
    assert cf.fit_unknown_below(conf, correct) == pytest.approx(0.60)
    assert cf.fit_unknown_below(conf, np.ones(conf.size, bool)) == 0.0
    # A bin with too few pixels does not count.
    few = np.full(cf.UNKNOWN_MIN_PIXELS - 1, 0.92)
    assert cf.fit_unknown_below(np.concatenate([conf, few]),
                                np.concatenate([np.ones(conf.size, bool), np.zeros(few.size, bool)])) == 0.0


def test_ood_threshold_is_the_largest_leave_one_out_score():
    rng = np.random.default_rng(4)
    f = rng.normal(0, 1, (20, 5))
    mean, std, threshold = cf.fit_ood(f)
    loo = []
    for i in range(20):
        rest = np.delete(f, i, axis=0)
        loo.append(np.max(np.abs(f[i] - rest.mean(0)) / np.maximum(rest.std(0), cf.OOD_STD_FLOOR)))
    assert threshold == pytest.approx(max(loo))
    np.testing.assert_allclose(mean, f.mean(0))
    with pytest.raises(ValueError, match="at least 3 frames"):
        cf.fit_ood(f[:2])


def test_bilinear_taps_are_opencvs_resize():
    import cv2

    grid = np.random.default_rng(5).random((5, 7)).astype(np.float32)
    idx, w = cf.bilinear_taps((18, 27), grid.shape)
    mine = (grid.ravel()[idx] * w).sum(axis=1).reshape(18, 27)
    np.testing.assert_allclose(mine, cv2.resize(grid, (27, 18), interpolation=cv2.INTER_LINEAR), atol=1e-6)
