"""Frames recorded into an export (omniunet_edge.recorded) and what ``device="auto"`` makes of
them: reduced precisions judged on them, never on one seeded frame, and a recorded choice
that loads OpenVINO alone."""

from __future__ import annotations

import hashlib
import importlib.util
import io
import json
from dataclasses import replace

import numpy as np
import pytest

from omniunet_edge import contract, recorded
from omniunet_edge.backends import choice, open_backend
from omniunet_edge.backends.onnxrt import OnnxRuntimeBackend
from omniunet_edge.contract import ModelInfo
from omniunet_edge.engines import read_metadata
from omniunet_edge.errors import ExportError, ModelError
from tests.conftest import SMALL_SIZE, write_frames

needs_openvino = pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="OpenVINO is not installed here")


@pytest.fixture(scope="module")
def exported(tmp_path_factory, small_config):
    """The reduced architecture, untrained, exported with three recorded frames."""
    from omniunet_export.exporter import export_onnx

    root = tmp_path_factory.mktemp("rec")
    frames = write_frames(root / "frames", (80, 81, 82))
    h, w = SMALL_SIZE
    return export_onnx(None, root / "m.onnx", height=h, width=w, untrained=True, untrained_config=small_config,
                       verify=False, evidence_frames=frames)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _info(path):
    return ModelInfo.from_metadata(read_metadata(path))


def test_the_export_records_frames_and_the_fp32_labels(exported):
    info = _info(exported)
    side = exported.with_name("m.evidence.npz")
    assert info.evidence == {"file": "m.evidence.npz", "sha256": hashlib.sha256(side.read_bytes()).hexdigest(),
                             "frames": 3, "source": f"evidence frames {exported.parent / 'frames'}"}
    rec, why = recorded.load(exported, info)
    assert why == "" and len(rec) == 3 and rec.images.dtype == np.float16 and rec.labels.shape == (3, *SMALL_SIZE)
    # the labels are the FP32 graph's on the rounded inputs: ONNX Runtime CPU gives them back exactly
    judged = recorded.judge(OnnxRuntimeBackend(exported, "cpu"), rec, contract.PARITY_MIN_AGREEMENT)
    assert judged.per_frame == (1.0, 1.0, 1.0) and judged.passed
    assert judged.figures() == "100.00 % of labels equal to FP32's on 3 recorded frames (worst 100.00 %; needs 99.9 %)"


def _rewrite(exported, tmp_path, **arrays):
    """A copy of the recorded file with ``arrays`` replaced, and the info that names it."""
    info = _info(exported)
    with np.load(exported.with_name("m.evidence.npz")) as z:
        data = {k: z[k] for k in z.files}
    data.update(arrays)
    buf = io.BytesIO()
    np.savez(buf, **{k: v for k, v in data.items() if v is not None})
    model = tmp_path / "m.onnx"
    (tmp_path / "x.npz").write_bytes(buf.getvalue())
    ev = {**info.evidence, "file": "x.npz", "sha256": hashlib.sha256(buf.getvalue()).hexdigest()}
    return model, replace(info, evidence=ev)


def test_no_evidence_is_a_reason_never_a_crash(exported, tmp_path):
    info = _info(exported)
    assert recorded.load(exported, replace(info, evidence=None)) == (
        None, "the export of m.onnx recorded no frames (export it with --evidence-frames DIR)")
    assert recorded.load(tmp_path / "m.onnx", info) == (None, f"its recorded frames {tmp_path / 'm.evidence.npz'}"
                                                               " does not exist")
    (tmp_path / "m.evidence.npz").write_bytes(exported.with_name("m.evidence.npz").read_bytes()[:-10] + b"0" * 10)
    assert recorded.load(tmp_path / "m.onnx", info) == (
        None, f"its recorded frames {tmp_path / 'm.evidence.npz'} are not the ones the export wrote (sha256 differs)")
    with np.load(exported.with_name("m.evidence.npz")) as z:
        image = z["image"]
    same = np.repeat(image[:1], 3, axis=0)
    assert recorded.load(*_rewrite(exported, tmp_path, image=same))[1].endswith("carry no information: the 3 frames"
                                                                                " are identical")
    flat = image.copy()
    flat[:, 4] = 0.5  # thermal constant in every frame
    assert recorded.load(*_rewrite(exported, tmp_path, image=flat))[1].endswith(
        "carry no information: thermal is constant in every frame")
    nan = image.copy()
    nan[1, 0, 0, 0] = np.nan
    assert "non-finite inputs" in recorded.load(*_rewrite(exported, tmp_path, image=nan))[1]
    assert "expected float16[3, 5, 72, 104]" in recorded.load(*_rewrite(exported, tmp_path, image=image[:, :, :10]))[1]
    assert "hold ['image', 'modalities'], not" in recorded.load(*_rewrite(exported, tmp_path, labels=None))[1]
    model, info2 = _rewrite(exported, tmp_path)
    (tmp_path / "x.npz").write_bytes(b"PK not a zip")
    info2 = replace(info2, evidence={**info2.evidence, "sha256": hashlib.sha256(b"PK not a zip").hexdigest()})
    assert "cannot be read" in recorded.load(model, info2)[1]


@pytest.mark.parametrize("ev, field", [
    ({"file": "../x.npz", "sha256": "0" * 64, "frames": 2, "source": "s"}, "file must be a file name"),
    ({"file": "x.npz", "sha256": "XYZ", "frames": 2, "source": "s"}, "sha256 must be 64 lowercase hex digits"),
    ({"file": "x.npz", "sha256": "0" * 64, "frames": 9, "source": "s"}, "frames must be an integer 1..4"),
    ({"file": "x.npz", "sha256": "0" * 64, "frames": True, "source": "s"}, "frames must be an integer 1..4"),
    ({"file": "x.npz", "sha256": "0" * 64, "frames": 2}, "must be an object with exactly file, sha256, frames, source"),
    ({"file": "x.npz", "sha256": "0" * 64, "frames": 2, "source": "a\nb"}, "source must be one line of text"),
])
def test_the_metadata_field_is_validated(exported, ev, field):
    meta = {**read_metadata(exported), contract.KEY_EVIDENCE: json.dumps(ev)}
    with pytest.raises(ModelError, match=f"^metadata omniunet.evidence {field}"):
        ModelInfo.from_metadata(meta)


def test_identical_evidence_frames_are_refused_before_any_work(tmp_path, small_config):
    from omniunet_export.exporter import export_onnx

    frames = write_frames(tmp_path / "same", (5, 5, 5))
    h, w = SMALL_SIZE
    with pytest.raises(ExportError) as err:
        export_onnx(None, tmp_path / "m.onnx", height=h, width=w, untrained=True, untrained_config=small_config,
                    verify=False, evidence_frames=frames)
    assert str(err.value).startswith(f"evidence frames: {frames}: ")
    assert "identical" in str(err.value) and str(err.value).endswith("or no --evidence-frames")
    assert not (tmp_path / "m.onnx").exists() and not (tmp_path / "m.evidence.npz").exists()


def _times(fast):
    def measure(backends, runs=choice.CHOICE_RUNS):
        return {n: ([5.0] * runs if n == fast else [20.0] * runs) for n in backends}
    return measure


@needs_openvino
def test_auto_judges_reduced_precisions_on_the_recorded_frames(exported, cache, monkeypatch):
    """bf16 and f16 are tried where the device offers them and judged on the recorded frames;
    the fastest that passes is taken and recorded with its precision and its evidence; a later
    load builds OpenVINO alone (no ONNX Runtime session) from the blobs its gate verified."""
    offered = [p for p in ("bf16", "f16") if choice.offers("CPU", p)]
    if not offered:
        pytest.skip("this CPU's OpenVINO offers no reduced precision")
    tried = []
    real = choice.measure

    def measure(backends, runs=choice.CHOICE_RUNS):
        tried.append(sorted(backends))
        return _times(f"openvino-{offered[0]}")(backends, runs)

    monkeypatch.setattr(choice, "measure", measure)
    b = open_backend(exported, "auto")
    sel = b.selection
    if f"openvino-{offered[0]}" in sel["refused"]:  # this host's kernels missed the gate: the refusal is the figure
        assert sel["refused"][f"openvino-{offered[0]}"].startswith(f"backend 'openvino' ({offered[0]}) refused")
        return
    assert f"openvino-{offered[0]}" in tried[0] and "onnxruntime" in tried[0]
    assert b.name == "openvino" and b.precision == offered[0] and sel["precision"] == offered[0]
    assert b.parity.gate == "recorded" and b.parity.frames == 3 and b.parity.label_agreement >= 0.995
    assert sel["recorded_frames"] == f"3 frames recorded by the export (evidence frames {exported.parent / 'frames'})" \
                                     " in m.evidence.npz"
    assert sel["reason"].startswith(f"openvino-{offered[0]} was faster: fastest run 5.0 ms against 20.0 ms of 5"
                                    f" ({offered[0]}: ")
    monkeypatch.setattr(choice, "measure", lambda *a, **k: pytest.fail("measured again"))
    monkeypatch.setattr(OnnxRuntimeBackend, "__init__", lambda *a, **k: pytest.fail("made an ONNX Runtime session"))
    again = open_backend(exported, "auto")
    assert again.name == "openvino" and again.precision == offered[0] and again.selection["source"] == "record"
    assert again._from_cache and again.parity.to_dict() == b.parity.to_dict()  # the verified compile: no gate run again
    monkeypatch.setattr(choice, "measure", real)


@needs_openvino
def test_without_recorded_frames_auto_stays_at_f32_and_says_so(small_onnx, cache, monkeypatch, caplog):
    tried = []

    def measure(backends, runs=choice.CHOICE_RUNS):
        tried.append(sorted(backends))
        return _times("onnxruntime")(backends, runs)

    monkeypatch.setattr(choice, "measure", measure)
    caplog.set_level("WARNING")
    sel = open_backend(small_onnx, "auto").selection
    assert ("device auto: the export of small.onnx recorded no frames (export it with --evidence-frames DIR); bf16"
            " and f16 are not tried, small.onnx stays at f32") in [r.getMessage() for r in caplog.records]
    assert all(not n.startswith("openvino-") for n in [*sum(tried, []), *sel["refused"]])
    assert sel["reduced"] == ("staying at f32: the export of small.onnx recorded no frames (export it with"
                              " --evidence-frames DIR)")
    assert sel["recorded_frames"] is None


@needs_openvino
def test_reduced_false_keeps_auto_at_f32(exported, cache, monkeypatch):
    from omniunet_edge.providers import OpenVINOConfig

    monkeypatch.setattr(choice, "measure", _times("openvino-bf16"))
    open_backend(exported, "auto")  # a record that may have taken bf16 ...
    monkeypatch.setattr(choice, "measure", _times("onnxruntime"))
    sel = open_backend(exported, "auto", openvino=OpenVINOConfig(reduced=False)).selection
    assert sel["source"] == "measured"  # ... is never reused with reduced=False: its own record
    assert sel["reduced"] == "reduced precisions not tried (OpenVINOConfig.reduced=False)"
    assert set(sel["figures"]) <= {"onnxruntime", "openvino"} and sel["host"]["openvino_reduced"] is False


def test_the_figures_each_gate_needs():
    assert recorded.need_for("f32", qdq=False) == contract.PARITY_MIN_AGREEMENT
    assert recorded.need_for("bf16", qdq=False) == recorded.need_for("f16", qdq=False) == contract.MIN_AGREEMENT["fp16"]
    # one INT8 rule: any engine, any hint, the contract's figure against FP32 (the export's ENGINE_TARGET)
    assert recorded.need_for("f32", qdq=True) == contract.MIN_AGREEMENT["int8"] == 0.99
