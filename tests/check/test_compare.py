"""The per-frame figures and their summary, on hand-made arrays (pure numpy)."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge.check.compare import compare_frame, percentile, summarise


def frame(ref_labels, labels, ref_conf=None, conf=None, ref_logits=None, logits=None, **kw):
    ref_labels = np.asarray(ref_labels, np.uint8)[None]
    labels = np.asarray(labels, np.uint8)[None]
    shape = ref_labels.shape
    ref_conf = np.full(shape, 0.5, np.float32) if ref_conf is None else np.asarray(ref_conf, np.float32)[None]
    conf = np.full(shape, 0.5, np.float32) if conf is None else np.asarray(conf, np.float32)[None]
    ref_logits = np.zeros((1, 3, 1, 2), np.float32) if ref_logits is None else ref_logits
    return compare_frame(kw.pop("source", "sample"), kw.pop("id", "f"), 3, ref_labels=ref_labels, ref_conf=ref_conf,
                         ref_logits=ref_logits, labels=labels, conf=conf,
                         logits=np.zeros((1, 3, 1, 2), np.float32) if logits is None else logits)


def test_agreement_and_per_class_are_of_the_reference_labels():
    f = frame([[0, 0, 1, 1], [2, 2, 2, 2]], [[0, 1, 1, 1], [2, 2, 0, 2]])
    assert f.agreement == pytest.approx(6 / 8)
    assert f.class_pixels == [2, 2, 4] and f.class_agreed == [1, 2, 3]
    assert f.max_dlogit == 0.0 and f.conf_drift_mean == 0.0 and f.nonfinite == {"confidence": 0, "logits": 0}


def test_non_finite_values_are_counted_never_turned_into_figures():
    logits = np.zeros((1, 3, 1, 2), np.float32)
    logits[0, 0, 0, 0] = np.nan
    logits[0, 1, 0, 1] = 2.5
    f = frame([[0, 1]], [[0, 1]], ref_conf=[[0.9, 0.8]], conf=[[np.inf, 0.5]], logits=logits)
    assert f.nonfinite == {"confidence": 1, "logits": 1}
    assert f.max_dlogit == pytest.approx(2.5)  # over the finite logits only
    assert f.conf_drift_mean == pytest.approx(0.3) and f.conf_drift_max == pytest.approx(0.3)
    all_nan = frame([[0, 1]], [[0, 1]], conf=[[np.nan, np.nan]], logits=np.full((1, 3, 1, 2), np.nan, np.float32))
    assert all_nan.max_dlogit is None and all_nan.conf_drift_mean is None and all_nan.conf_drift_max is None


def test_labels_out_of_range_count_in_no_class():
    f = frame([[0, 7]], [[0, 7]])
    assert f.agreement == 1.0 and f.class_pixels == [1, 0, 0]


def test_summary_pools_classes_and_averages_frames_as_the_gate_does():
    a = frame([[0, 0, 0, 0]], [[0, 0, 0, 1]], id="a")  # 0.75
    b = frame([[1, 1, 2, 2]], [[1, 1, 2, 2]], id="b", source="frames")  # 1.0
    s = summarise([a, b], ["void", "x", "y"])
    assert s["agreement"] == {"frames": 2, "mean": pytest.approx(0.875), "worst": 0.75}
    assert s["agreement_by_source"]["sample"]["mean"] == 0.75 and s["agreement_by_source"]["frames"]["mean"] == 1.0
    assert s["per_class"]["void"] == {"reference_pixels": 4, "agreed": 3, "agreement": 0.75}
    assert s["per_class"]["y"]["agreement"] == 1.0
    assert s["nonfinite_frames"] == 0 and s["contract_fault_frames"] == 0
    empty = summarise([], ["void"])
    assert empty["agreement"]["mean"] is None and empty["per_class"]["void"]["agreement"] is None


def test_percentile():
    assert percentile([], 50) is None
    assert percentile([1.0, 2.0, 3.0], 50) == 2.0
    assert percentile(list(range(101)), 99) == pytest.approx(99.0)
