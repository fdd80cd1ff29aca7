"""The criteria and thresholds, the verdict and the report's JSON (pure data)."""

from __future__ import annotations

import json

import pytest

from omniunet_edge.check.compare import compare_frame
from omniunet_edge.check.verdict import (
    FAILED,
    FIT,
    MIN_AGREEMENT,
    NOT_CHECKED,
    NOT_FIT,
    NOT_MEASURED,
    NOT_VERIFIED,
    PASSED,
    CheckReport,
    effective_precision,
    judge,
)
from omniunet_edge.providers import CPU, CUDA, TENSORRT


def summary(mean=1.0, nonfinite=None, ref_nonfinite=None, faults=0):
    return {"agreement": {"frames": 4, "mean": mean, "worst": mean}, "nonfinite": nonfinite or {},
            "reference_nonfinite": ref_nonfinite or {}, "nonfinite_frames": 1 if nonfinite else 0,
            "contract_fault_frames": faults}


def crits(s=None, **kw):
    args = dict(precision="fp32", primary=CPU, fallback=None, fallback_known=False, latency_p99_ms=10.0,
                budget_ms=None)
    args.update(kw)
    return {c.name: c for c in judge(s or summary(), **args)}


def test_thresholds_are_the_export_gates():
    precision = pytest.importorskip("omniunet_export.precision")
    assert {k: MIN_AGREEMENT[k] for k in precision.MIN_AGREEMENT} == precision.MIN_AGREEMENT
    assert MIN_AGREEMENT == {"fp32": 0.999, "fp16": 0.995, "int8": 0.99}


def test_effective_precision():
    assert effective_precision("fp32", CPU) == "fp32"
    assert effective_precision("fp32", CUDA) == "fp32"
    assert effective_precision("fp32", TENSORRT) == "fp16"  # TensorRT with FP16 on runs it in FP16
    assert effective_precision("fp32", TENSORRT, trt_fp16=False) == "fp32"
    assert effective_precision("int8", TENSORRT) == "int8" and effective_precision("fp16", CPU) == "fp16"


@pytest.mark.parametrize("precision,mean,status", [
    ("fp32", 0.999, PASSED), ("fp32", 0.9989, FAILED), ("fp16", 0.995, PASSED), ("fp16", 0.9949, FAILED),
    ("int8", 0.99, PASSED), ("int8", 0.9899, FAILED)])
def test_agreement_threshold_per_precision(precision, mean, status):
    c = crits(summary(mean), precision=precision)["agreement"]
    assert c.status == status and c.threshold == MIN_AGREEMENT[precision]
    assert f"{precision} threshold" in c.message


def test_fp32_under_tensorrt_is_held_to_fp16():
    c = crits(summary(0.997), precision="fp32", primary=TENSORRT)["agreement"]
    assert c.status == PASSED and c.threshold == 0.995 and "FP32 graph under TensorRT FP16" in c.message


def test_finite_contract_and_latency():
    c = crits(summary(nonfinite={"confidence": 7488, "logits": 0}))
    assert c["finite"].status == FAILED and "non-finite outputs" in c["finite"].message
    assert "7488 in confidence" in c["finite"].message
    assert crits(summary(ref_nonfinite={"logits": 3}))["finite"].status == FAILED
    assert crits(summary(faults=2))["contract"].status == FAILED
    assert crits()["latency"].status == NOT_CHECKED
    assert crits(budget_ms=10.0)["latency"].status == PASSED
    late = crits(budget_ms=0.001)["latency"]
    assert late.status == FAILED and "above the budget 0.001 ms" in late.message
    assert crits(summary(None))["agreement"].status == FAILED


def report(criteria):
    import numpy as np

    z = np.zeros((1, 2, 2), np.uint8)
    c = np.full((1, 2, 2), 0.5, np.float32)
    lg = np.zeros((1, 8, 1, 1), np.float32)
    fig = compare_frame("sample", "synthetic-100", 8, ref_labels=z, ref_conf=c, ref_logits=lg, labels=z, conf=c,
                        logits=None)
    model = {"path": "m.onnx", "precision": "fp32", "size": [2, 2], "untrained": False}
    return CheckReport(model=model, reference={**model, "same_file": True}, device="cpu",
                       providers={"session": [CPU]}, node_assignment={}, frames=[fig],
                       summary={"agreement_by_source": {"sample": {"frames": 1, "mean": 1.0, "worst": 1.0}},
                                "per_class": {}, "max_dlogit": None, "conf_drift_mean": 0.0, "conf_drift_max": 0.0},
                       timing={"session_build_ms": 1.0, "first_run_ms": 1.0, "warm_p50_ms": None, "iterations": 0},
                       memory={"peak_rss_mb": 1.0, "gpu_mb": None, "gpu_note": "n/a"}, host={}, versions={},
                       criteria=criteria, created="2026-01-01T00:00:00+00:00")


def test_verdict_and_round_trip():
    fit = report(list(crits().values()))
    assert fit.fit and fit.verdict == FIT and fit.format().splitlines()[-1] == "verdict: fit to fly"
    bad = report(list(crits(summary(0.5, nonfinite={"confidence": 1}), budget_ms=0.001).values()))
    assert not bad.fit and [c.name for c in bad.failed] == ["agreement", "finite", "latency"]
    last = bad.format().splitlines()[-1]
    assert last.startswith(f"verdict: {NOT_FIT}: agreement:") and "non-finite" in last and "budget" in last
    for r in (fit, bad):
        text = r.to_json()
        d = json.loads(text)
        assert d["verdict"] == r.verdict and d["fit"] == r.fit and len(d["failed"]) == len(r.failed)
        back = CheckReport.from_json(text)
        assert back == r and back.to_dict() == d
    with pytest.raises(ValueError, match="not an omniunet-check report"):
        CheckReport.from_dict({"tool": "other"})


def test_self_reference_untrained_and_unusable_frames():
    """The three ways a check used to say 'fit to fly' without meaning it."""
    own = report(list(crits(self_reference=True).values()))
    assert own.verdict == NOT_VERIFIED and not own.fit and own.exit_code == 3 and not own.failed
    agreement = [c for c in own.criteria if c.name == "agreement"][0]
    # an FP32 export has no other reference to give: the advice is the device's provider, not a file it lacks
    assert agreement.status == NOT_MEASURED and agreement.message.endswith(
        "an FP32 export has no other reference: on this CPU it is the reference itself, so check it on the device's"
        " provider (--device tensorrt on the Jetson)")
    int8 = {c.name: c for c in judge(summary(), precision="int8", primary=CPU, fallback=None, fallback_known=False,
                                     latency_p99_ms=10.0, budget_ms=None, self_reference=True)}["agreement"]
    assert "give --reference FP32.onnx (the export this model came from)" in int8.message
    assert own.format().splitlines()[-1].startswith(f"verdict: {NOT_VERIFIED}: agreement: not measured")
    back = CheckReport.from_json(own.to_json())
    assert back.verdict == NOT_VERIFIED and back.to_dict()["not_measured"] == own.to_dict()["not_measured"]
    untrained = report(list(crits(untrained=True, self_reference=True).values()))
    assert untrained.verdict == NOT_FIT and untrained.exit_code == 1 and untrained.failed[0].name == "trained"
    none = crits(frames={"folder": "/data/f", "used": 0, "skipped": 3, "first_reason": "RGB frame must be ..."})
    assert none["frames"].status == FAILED
    assert none["frames"].message == "none of the 3 frames in /data/f could be used (first: RGB frame must be ...)"
    some = crits(frames={"folder": "/data/f", "used": 2, "skipped": 1, "first_reason": "x"})["frames"]
    assert some.status == PASSED and some.message == "2 frames of /data/f compared; 1 skipped (listed in the report)"
    assert crits()["frames"].status == NOT_CHECKED and crits()["trained"].status == PASSED
    assert report(list(crits().values())).exit_code == 0


def test_version_1_reports_still_read():
    r = report(list(crits().values()))
    d = json.loads(r.to_json())
    d["report_version"] = 1
    assert CheckReport.from_dict(d).verdict == FIT
    d["report_version"] = 99
    with pytest.raises(ValueError, match="version 1 or 2"):
        CheckReport.from_dict(d)


def test_trained_says_what_it_checked_and_what_not():
    """The 'trained' criterion reads the UNTRAINED flag and whether the maps carry any
    information: a pass says both, and that whether the maps are right is not judged."""
    passed = crits()["trained"]
    assert passed.status == PASSED
    assert passed.message == ("not marked UNTRAINED in its metadata, and its maps vary on the check's frames (whether"
                              " they are right is not judged: score it with omniunet-eval)")
    assert "trained weights" not in report(list(crits().values())).format()
    assert "its metadata" in report(list(crits().values())).format()
    flat = crits(no_information="the softmax is near uniform (mean confidence 0.150, uniform over 8 classes is 0.125)")
    assert flat["trained"].status == FAILED and flat["trained"].message.startswith(
        "its maps carry no information on the check's frames: the softmax is near uniform (mean confidence 0.150")
    assert crits(untrained=True)["trained"].status == FAILED


def test_the_summary_names_autos_engine_precision_and_evidence():
    """omniunet-check says which engine and precision device="auto" chose and on which frames."""
    from dataclasses import replace

    r = report(list(crits().values()))
    auto = {"chosen": "openvino", "precision": "bf16", "source": "record",
            "reason": "openvino-bf16 was faster: fastest run 900.0 ms against 2400.0 ms of 5",
            "recorded_frames": "4 frames recorded by the export (evidence frames F) in m.evidence.npz",
            "reduced": "bf16/f16 judged on 4 frames recorded by the export (evidence frames F) in m.evidence.npz"}
    text = replace(r, providers={"session": ["OpenVINO:CPU"], "auto_choice": auto}).format().splitlines()
    assert ("  device auto chose openvino at bf16: openvino-bf16 was faster: fastest run 900.0 ms against 2400.0 ms"
            " of 5 (from the record)") in text
    assert "  precision judged on: 4 frames recorded by the export (evidence frames F) in m.evidence.npz" in text
    none = {"chosen": "onnxruntime", "precision": None, "reason": "onnxruntime was faster", "recorded_frames": None,
            "reduced": "staying at f32: the export of m.onnx recorded no frames (export it with --evidence-frames DIR)"}
    text = replace(r, providers={"session": [CPU], "auto_choice": none}).format().splitlines()
    assert "  device auto chose onnxruntime at fp32: onnxruntime was faster" in text
    assert ("  precision judged on: no recorded frames; staying at f32: the export of m.onnx recorded no frames"
            " (export it with --evidence-frames DIR)") in text


def test_an_fp32_graph_openvino_runs_at_bf16_is_held_to_the_fp16_figure():
    """device="auto" took bf16 by the FP16 export's 99.5 % on the recorded frames: the check
    holds that run to the same figure, and says why; f32 stays at 99.9 %."""
    assert effective_precision("fp32", "OpenVINO:CPU", engine_precision="bf16") == "fp16"
    assert effective_precision("fp32", "OpenVINO:CPU", engine_precision="f32") == "fp32"
    assert effective_precision("int8", "OpenVINO:CPU", engine_precision="bf16") == "int8"
    s = summary()
    s["agreement"] = {"mean": 0.997, "worst": 0.996}
    got = crits(s, primary="OpenVINO:CPU", engine_precision="bf16")["agreement"]
    assert got.status == "passed" and got.threshold == 0.995
    assert got.message == ("label agreement with the CPU FP32 reference 99.70 % >= 99.50 % (fp16 threshold (FP32 graph"
                           " run at bf16 by OpenVINO:CPU); worst frame 99.60 %)")
    assert crits(s, primary="OpenVINO:CPU", engine_precision="f32")["agreement"].status == "failed"
