"""The confidence fit at runtime, on real exports and ONNX Runtime sessions: the calibrated
copy ``omniunet-eval --fit-confidence`` writes (metadata, same graph and labels, a corrupt
field refused), ``unknown`` and its override, the out-of-distribution score on a small
trained model, and the fields in ``--json``, ``/diagnostics`` and the ROS images."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from omniunet_edge.cli import eval as eval_cli
from omniunet_edge.cli import segment as segment_cli
from omniunet_edge.contract import KEY_CONFIDENCE_FIT, ModelInfo
from omniunet_edge.errors import InputError, ModelError
from omniunet_edge.flags import OUT_OF_DISTRIBUTION
from omniunet_edge.onnxfile import metadata, with_metadata
from omniunet_edge.result import UNKNOWN_COST
from omniunet_edge.ros import messages as rm
from omniunet_edge.sample import SMALL_RIG, synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..bench.scripts import load

BENCH = load("confidence_eval")


def fit_copy(model: Path, folder: Path, seeds) -> tuple[Path, dict]:
    data = BENCH.write_set(folder / "cal", seeds)
    out = folder / "calibrated.onnx"
    rc = eval_cli.main(["--model", str(model), "--data", str(data), "--device", "cpu", "--fit-confidence", "-o",
                        str(out), "--json", str(folder / "fit.json"), "--confusion", str(folder / "c.png"),
                        "--no-progress"])
    assert rc == 0
    return out, json.loads((folder / "fit.json").read_text())


@pytest.fixture(scope="module")
def calibrated(small_onnx, tmp_path_factory):
    return fit_copy(small_onnx, tmp_path_factory.mktemp("fit"), range(5000, 5006))


def test_calibrated_copy_carries_the_fit_and_the_same_graph(small_onnx, calibrated):
    path, report = calibrated
    before, after = metadata(small_onnx), metadata(path)
    assert {k: v for k, v in after.items() if k != KEY_CONFIDENCE_FIT} == before
    fit = ModelInfo.from_metadata(after).confidence_fit
    f = report["calibration"]["fit"]
    assert fit.temperature == f["temperature"] and fit.unknown_below == f["unknown_below"]
    assert fit.frames == 6 and fit.ood_threshold == f["ood_threshold"]
    assert Path(path.parent / "c_reliability.png").is_file()
    # The graph itself is byte for byte the same: the original file, then the new entry.
    assert path.read_bytes().startswith(small_onnx.read_bytes())
    raw, cal = Segmenter(small_onnx, device="cpu", calibration=SMALL_RIG), Segmenter(path, device="cpu", calibration=SMALL_RIG)
    s = synthetic_scene(SMALL_RIG)
    a, b = raw.segment(s.rgb, s.depth, s.thermal), cal.segment(s.rgb, s.depth, s.thermal)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.confidence, b.raw_confidence)
    assert b.temperature == fit.temperature and a.temperature is None and a.ood_score is None
    assert b.ood_score is not None and 0 <= b.confidence.min() and b.confidence.max() <= 1


def test_eval_json_has_calibration_on_any_model(calibrated):
    _, report = calibrated
    c = report["calibration"]
    assert set(c) >= {"ece", "ece_uncalibrated", "bins"} and len(c["bins"]) == 15
    assert c["temperature"] is None and c["ece"] == c["ece_uncalibrated"]  # the model had no fit
    assert sum(b["pixels"] for b in c["bins"]) == c["pixels"] > 0


@pytest.mark.parametrize("field, value, message", [
    ("temperature", 0.0, "temperature must be a number in [0.05, 20.0]"),
    ("temperature", float("nan"), "temperature must be a number"),
    ("unknown_below", 1.5, "unknown_below must be a number in [0, 1]"),
    ("ood_std", [0.0] * 24, "ood_std must be 24 finite numbers > 0"),
    ("ood_features", ["x"], "are not this runtime's statistics for 8 classes"),
    ("frames", 0, "frames must be an integer >= 1"),
])
def test_a_corrupt_or_out_of_range_fit_is_refused(calibrated, tmp_path, field, value, message):
    path, _ = calibrated
    fit = json.loads(metadata(path)[KEY_CONFIDENCE_FIT])
    fit[field] = value
    bad = tmp_path / "bad.onnx"
    with bad.open("wb") as f:
        with_metadata(path, f, {KEY_CONFIDENCE_FIT: json.dumps(fit)})
    with pytest.raises(ModelError, match=message.replace("[", r"\[").replace("]", r"\]")):
        Segmenter(bad, device="cpu", calibration=SMALL_RIG)


def test_a_fit_that_is_not_json_or_lacks_a_field_is_refused(calibrated, tmp_path):
    path, _ = calibrated
    fit = json.loads(metadata(path)[KEY_CONFIDENCE_FIT])
    del fit["pixels"]
    for text, message in (("{not json", "malformed OmniUnet metadata"), (json.dumps(fit), "must be an object with exactly")):
        bad = tmp_path / "bad.onnx"
        with bad.open("wb") as f:
            with_metadata(path, f, {KEY_CONFIDENCE_FIT: text})
        with pytest.raises(ModelError, match=message):
            Segmenter(bad, device="cpu", calibration=SMALL_RIG)


def test_unknown_follows_the_fitted_threshold_and_the_callers(calibrated):
    path, _ = calibrated
    fit = ModelInfo.from_metadata(metadata(path)).confidence_fit
    s = synthetic_scene(SMALL_RIG)
    r = Segmenter(path, device="cpu", calibration=SMALL_RIG).segment(s.rgb, s.depth, s.thermal)
    np.testing.assert_array_equal(r.unknown, r.confidence < fit.unknown_below)
    mid = float(np.median(r.confidence))
    o = Segmenter(path, device="cpu", calibration=SMALL_RIG, unknown_below=mid).segment(s.rgb, s.depth, s.thermal)
    np.testing.assert_array_equal(o.unknown, o.confidence < mid)
    assert 0 < o.unknown_fraction < 1 and o.unknown_fraction == pytest.approx(o.unknown.mean())
    cost = o.cost_map()
    assert np.all(cost[o.unknown] == UNKNOWN_COST) and np.all(cost[~o.unknown] < UNKNOWN_COST)
    with pytest.raises(InputError, match=r"unknown_below must be a number in \[0, 1\]"):
        Segmenter(path, device="cpu", calibration=SMALL_RIG, unknown_below=2)


def test_a_model_without_a_fit_has_no_unknown_unless_asked(small_onnx):
    s = synthetic_scene(SMALL_RIG)
    r = Segmenter(small_onnx, device="cpu", calibration=SMALL_RIG).segment(s.rgb, s.depth, s.thermal)
    assert r.unknown is None and r.unknown_fraction == 0.0 and not r.out_of_distribution
    o = Segmenter(small_onnx, device="cpu", calibration=SMALL_RIG, unknown_below=1.0).segment(s.rgb, s.depth, s.thermal)
    assert o.unknown.all() and np.all(o.cost_map() == UNKNOWN_COST)


def test_fit_refuses_too_few_frames(small_onnx, tmp_path, capsys):
    data = BENCH.write_set(tmp_path / "cal", range(5000, 5002))
    rc = eval_cli.main(["--model", str(small_onnx), "--data", str(data), "--device", "cpu", "--fit-confidence",
                        "-o", str(tmp_path / "c.onnx"), "--confusion", str(tmp_path / "c.png"), "--no-progress"])
    assert rc == 1 and "needs at least 3 usable frames, got 2" in capsys.readouterr().err
    assert not (tmp_path / "c.onnx").exists()
    with pytest.raises(SystemExit):
        eval_cli.main(["--model", str(small_onnx), "--data", str(data), "--fit-confidence"])
    assert "--fit-confidence and -o/--output go together" in capsys.readouterr().err


# -- a small model that has learnt something -----------------------------------------------

@pytest.fixture(scope="module")
def trained(tmp_path_factory, torch):
    """The small architecture trained 300 steps on Voronoi scenes, exported and fitted."""
    from omniunet_export.exporter import export_onnx

    folder = tmp_path_factory.mktemp("trained")
    ts = load("train_synthetic")
    ts.train(folder / "v.pt", steps=300, crop=(72, 104), scenes=24, lr=5e-4, seed=3, small=True, family="voronoi")
    sd = torch.load(folder / "v.pt", weights_only=True)
    onnx = export_onnx(sd, folder / "v.onnx", height=72, width=104)
    path, _ = fit_copy(onnx, folder, range(5000, 5016))
    return path


def test_ood_score_is_higher_on_a_shifted_frame_and_flags_it(trained):
    from omniunet_bench.voronoi import voronoi_scene

    seg = Segmenter(trained, device="cpu", calibration=SMALL_RIG, stream=False)
    inside = [seg.segment(s.rgb, s.depth, s.thermal) for s in (voronoi_scene(SMALL_RIG, 7000 + k) for k in range(4))]
    s = synthetic_scene(SMALL_RIG)  # the runtime's own scene: nothing like Voronoi terrain
    shifted = seg.segment(s.rgb, s.depth, s.thermal)
    assert shifted.ood_score > max(r.ood_score for r in inside)
    assert shifted.out_of_distribution and shifted.flags[OUT_OF_DISTRIBUTION] == 1
    assert sum(r.out_of_distribution for r in inside) <= 1
    hot = replace(voronoi_scene(SMALL_RIG, 7000), thermal=voronoi_scene(SMALL_RIG, 7000).thermal + 30)
    assert seg.segment(hot.rgb, hot.depth, hot.thermal).ood_score > inside[0].ood_score


def test_json_diagnostics_and_images_carry_the_fields(trained, tmp_path, capsys):
    cal_file = tmp_path / "small.json"
    SMALL_RIG.save(cal_file)
    assert segment_cli.main(["--model", str(trained), "--device", "cpu", "--calibration", str(cal_file), "-o",
                             str(tmp_path / "m.png"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)  # the built-in sample: the runtime's own scene
    assert summary["out_of_distribution"] is True and summary["ood_score"] > 0
    assert summary["temperature"] > 0 and 0 <= summary["unknown_fraction"] <= 1
    assert summary["flags"][OUT_OF_DISTRIBUTION] == 1
    seg = Segmenter(trained, device="cpu", calibration=SMALL_RIG, stream=False)
    s = synthetic_scene(SMALL_RIG)
    r = seg.segment(s.rgb, s.depth, s.thermal)
    d = rm.diagnostic(r, seg.stats())
    values = dict(d.values)
    assert d.level == 1 and OUT_OF_DISTRIBUTION in d.message
    assert values["out_of_distribution"] == "true" and float(values["ood_score"]) == pytest.approx(r.ood_score, abs=1e-3)
    assert float(values["unknown_fraction"]) == pytest.approx(r.unknown_fraction, abs=1e-5)
    from types import SimpleNamespace

    def blank():
        return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""))

    out = rm.output_images(r, None, blank)
    mask = rm.image_to_array(out[rm.TOPIC_UNKNOWN])
    np.testing.assert_array_equal(mask, r.unknown.astype(np.uint8) * 255)
