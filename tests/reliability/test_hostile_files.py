"""Hostile and broken files: each is refused with the project's error type and a one-line
reason, never a crash or a hang."""

from __future__ import annotations

import dataclasses

import json
import os
import subprocess
import sys

import onnx
import pytest

from omniunet_edge import contract
from omniunet_edge.calibration import MARTA, Calibration
from omniunet_edge.errors import CalibrationError, ModelError
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION
from .conftest import log_event


def refused(exc_type, fn, *args, match: str | None = None, **kwargs) -> str:
    """Call ``fn``; it must raise ``exc_type`` (matching ``match``) with a one-line message."""
    with pytest.raises(exc_type, match=match) as err:
        fn(*args, **kwargs)
    msg = str(err.value)
    assert msg and "\n" not in msg and len(msg) <= 600, msg
    test = os.environ.get("PYTEST_CURRENT_TEST", "?").split("::")[-1].split(" ")[0]
    log_event("hostile", test=test, error=exc_type.__name__, message=msg)
    return msg


def with_meta(model: onnx.ModelProto, **changes: str | None) -> onnx.ModelProto:
    """A copy of ``model`` with metadata entries replaced (value) or removed (None)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    meta = {p.key: p.value for p in m.metadata_props}
    for key, value in changes.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    del m.metadata_props[:]
    onnx.helper.set_model_props(m, meta)
    return m


@pytest.fixture(scope="module")
def small_proto(small_onnx) -> onnx.ModelProto:
    return onnx.load(str(small_onnx))


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.1, 0.5, 0.9, 0.999])
def test_truncated_onnx(tmp_path, small_onnx, fraction):
    data = small_onnx.read_bytes()
    path = tmp_path / "cut.onnx"
    path.write_bytes(data[: int(len(data) * fraction)])
    msg = refused(ModelError, Segmenter, path, device="cpu", calibration=SMALL_CALIBRATION)
    if fraction in (0.5, 0.9):  # cut inside the weights: ONNX Runtime cannot parse it; what to do is said
        assert msg.endswith("(the file is not a complete ONNX graph: truncated or corrupt; copy it again from where"
                            " it was made, or export it again with omniunet-export)"), msg


def test_garbage_empty_and_directory(tmp_path):
    (tmp_path / "junk.onnx").write_bytes(os.urandom(4096))
    assert "cannot load" in refused(ModelError, Segmenter, tmp_path / "junk.onnx", device="cpu")
    (tmp_path / "empty.onnx").write_bytes(b"")
    refused(ModelError, Segmenter, tmp_path / "empty.onnx", device="cpu")
    (tmp_path / "dir.onnx").mkdir()
    refused(ModelError, Segmenter, tmp_path / "dir.onnx", device="cpu", match="not a regular file")


def _relu_model(opset: int) -> onnx.ModelProto:
    """A foreign one-node model stamped with ``opset`` (never the onnx package's default, which
    moves with its releases: onnx 1.24 stamps 29, newer than onnxruntime 1.32 loads)."""
    x = onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])
    y = onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])
    g = onnx.helper.make_graph([onnx.helper.make_node("Relu", ["x"], ["y"])], "g", [x], [y])
    return onnx.helper.make_model(g, opset_imports=[onnx.helper.make_opsetid("", opset)], ir_version=8)


@pytest.mark.parametrize("opset", [13, 29, 99])
@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_not_an_omniunet_export(tmp_path, opset, backend):
    """A foreign model is refused from its metadata, before an engine parses the graph: the
    same line whether the engine could load its opset (13) or not (29, 99)."""
    if backend == "openvino":
        pytest.importorskip("openvino")
    onnx.save(_relu_model(opset), tmp_path / "relu.onnx")
    msg = refused(ModelError, Segmenter, tmp_path / "relu.onnx", device="cpu", backend=backend,
                  match="not an OmniUnet export")
    assert msg.startswith("not an OmniUnet export: metadata lacks omniunet.contract_version"), msg


def test_an_export_stamped_with_a_too_new_opset(tmp_path, small_proto):
    """An OmniUnet export whose graph claims an opset onnxruntime does not load: one line that
    names the opset and what to do, not ONNX Runtime's page of text."""
    m = onnx.ModelProto()
    m.CopyFrom(small_proto)
    for o in m.opset_import:
        if o.domain in ("", "ai.onnx"):
            o.version = 99
    onnx.save(m, tmp_path / "new.onnx")
    msg = refused(ModelError, Segmenter, tmp_path / "new.onnx", device="cpu")
    assert "stamped with ONNX opset 99" in msg and f"--opset {contract.DEFAULT_OPSET}" in msg, msg


@pytest.mark.parametrize("head, kind", [
    (b"\x89PNG\r\n\x1a\n", "a PNG image"), (b"\xff\xd8\xff\xe0", "a JPEG image"),
    (b"\x93NUMPY\x01\x00", "a NumPy array file"), (b"SQLite format 3\x00", "an SQLite database"),
])
def test_a_file_of_another_kind_given_as_the_model(tmp_path, head, kind):
    path = tmp_path / "model.onnx"
    path.write_bytes(head + os.urandom(2048))
    msg = refused(ModelError, Segmenter, path, device="cpu")
    assert msg.startswith(f"model file {path} is {kind}"), msg
    assert "not an ONNX model" in msg and "truncated or corrupt" not in msg


def test_future_contract_version(tmp_path, small_proto):
    onnx.save(with_meta(small_proto, **{contract.KEY_CONTRACT: "2"}), tmp_path / "v2.onnx")
    msg = refused(ModelError, Segmenter, tmp_path / "v2.onnx", device="cpu", match="contract version 2")
    assert "Re-export" in msg


def test_size_does_not_match_calibration(small_onnx):
    refused(ModelError, Segmenter, small_onnx, device="cpu", calibration=MARTA,
            match="72x104 but the calibration crops frames to 720x900")


def test_crop_does_not_match_calibration(small_onnx):
    """Same size, another crop: the model was exported for another rig; both crops named."""
    other = dataclasses.replace(SMALL_CALIBRATION, crop=(0, 104))
    msg = refused(ModelError, Segmenter, small_onnx, device="cpu", calibration=other, match="registration crop")
    assert "[28, 132]" in msg and "[0, 104]" in msg


def test_metadata_crop_of_another_width(tmp_path, small_proto):
    onnx.save(with_meta(small_proto, **{contract.KEY_REGISTRATION_CROP: '{"columns": [200, 1100]}'}), tmp_path / "c.onnx")
    refused(ModelError, Segmenter, tmp_path / "c.onnx", device="cpu", match="does not keep 104 columns")


def test_no_recorded_crop_accepts_any_rig_of_the_size(tmp_path, small_proto):
    onnx.save(with_meta(small_proto, **{contract.KEY_REGISTRATION_CROP: '{"columns": null}'}), tmp_path / "n.onnx")
    other = dataclasses.replace(SMALL_CALIBRATION, crop=(0, 104))
    assert Segmenter(tmp_path / "n.onnx", device="cpu", calibration=other).calibration.crop == (0, 104)


@pytest.mark.parametrize("key", contract.REQUIRED_KEYS)
def test_missing_metadata_key(tmp_path, small_proto, key):
    onnx.save(with_meta(small_proto, **{key: None}), tmp_path / "m.onnx")
    refused(ModelError, Segmenter, tmp_path / "m.onnx", device="cpu", match=f"not an OmniUnet export: metadata lacks {key}")


GARBLED = {
    contract.KEY_CONTRACT: ["one", "", "1.5"],
    contract.KEY_INPUT_SIZE: ["[72]", "72x104", "[1e400, 104]", "[-72, 104]", "[0, 104]", "null", "[" * 100000],
    contract.KEY_CLASSES: ["[]", "{}", "[1, 2]", '[{"index": 1, "name": "x", "color": [0, 0, 0], "cost": 1}]',
                           '[{"index": 0, "name": "x", "color": [0, 0, 999], "cost": 1}]',
                           '[{"index": 0, "name": "x", "color": [0, 0, 0], "cost": "cheap"}]', "not json"],
    contract.KEY_MODALITIES: ['["depth"]', '["rgb", "lidar"]', '"rgb"', '["rgb", "rgb"]', "7"],
    contract.KEY_NORMALISATION: ["{}", '{"rgb_scale": 0, "depth_clamp_m": [0, 10], "thermal_clamp_c": [0, 50],'
                                 ' "per_image_minmax": true}',
                                 '{"rgb_scale": 255, "depth_clamp_m": [10, 0], "thermal_clamp_c": [0, 50],'
                                 ' "per_image_minmax": true}',
                                 '{"rgb_scale": 255, "depth_clamp_m": [0, NaN], "thermal_clamp_c": [0, 50],'
                                 ' "per_image_minmax": true}'],
    contract.KEY_REGISTRATION_CROP: ["[200, 1100]", '{"columns": [1]}', "{}", '{"columns": [true, 105]}',
                                     '{"columns": ["28", "132"]}', '{"columns": [28.9, 132.2]}'],
    contract.KEY_UNTRAINED: ["maybe", ""],
    contract.KEY_PRECISION: ["int4"],
}


@pytest.mark.parametrize("key,value", [(k, v) for k, vs in GARBLED.items() for v in vs],
                         ids=lambda x: x[:24] if isinstance(x, str) else x)
def test_garbled_metadata(tmp_path, small_proto, key, value):
    onnx.save(with_meta(small_proto, **{key: value}), tmp_path / "g.onnx")
    refused(ModelError, Segmenter, tmp_path / "g.onnx", device="cpu", calibration=SMALL_CALIBRATION)


@pytest.mark.parametrize("key", [contract.KEY_REFUSED_ENGINES, contract.KEY_PRECISION])
def test_ten_megabytes_of_metadata_give_a_short_refusal(tmp_path, small_proto, key):
    """A 10 MB metadata value (it gave a 10 MB ModelError): the refusal names the key and
    quotes 200 characters of the value, with its length."""
    value = json.dumps(["x" * 10_000_000]) if key == contract.KEY_REFUSED_ENGINES else "x" * 10_000_000
    onnx.save(with_meta(small_proto, **{key: value}), tmp_path / "big.onnx")
    msg = refused(ModelError, Segmenter, tmp_path / "big.onnx", device="cpu", calibration=SMALL_CALIBRATION)
    repr_chars = 10_000_004 if key == contract.KEY_REFUSED_ENGINES else 10_000_002  # ['x...'] and 'x...'
    assert key in msg and len(msg) < 1024 and f"... ({repr_chars} chars)" in msg, msg


def test_metadata_lies_about_the_graph(tmp_path, small_proto):
    lie = {contract.KEY_INPUT_SIZE: "[720, 900]", contract.KEY_REGISTRATION_CROP: '{"columns": [200, 1100]}'}
    onnx.save(with_meta(small_proto, **lie), tmp_path / "lie.onnx")
    refused(ModelError, Segmenter, tmp_path / "lie.onnx", device="cpu", match="signature")


@pytest.mark.parametrize("location", ["missing.bin", "../../../../etc/passwd", "/etc/passwd"])
def test_external_data_elsewhere(tmp_path, small_proto, location):
    """Weights pointed at a missing file, or at a file outside the model's folder: refused."""
    m = onnx.ModelProto()
    m.CopyFrom(small_proto)
    onnx.external_data_helper.convert_model_to_external_data(m, location="weights.bin", size_threshold=4096)
    for t in m.graph.initializer:
        for e in t.external_data:
            if e.key == "location":
                e.value = location
    (tmp_path / "ext.onnx").write_bytes(m.SerializeToString())  # onnx.save would refuse the location
    refused(ModelError, Segmenter, tmp_path / "ext.onnx", device="cpu", match="cannot load")


# -- checkpoints --------------------------------------------------------------------------


def test_pickle_with_code_is_refused_without_running_it(tmp_path, small_state_dict):
    torch = pytest.importorskip("torch")
    from omniunet_edge.errors import CheckpointError
    from omniunet_export.checkpoint import load_checkpoint

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": small_state_dict, "extra": Payload()}, evil)
    refused(CheckpointError, load_checkpoint, evil, match="refused")
    assert not marker.exists()
    # The CLI: exit status 1, one line on stderr, still no code run.
    proc = subprocess.run([sys.executable, "-m", "omniunet_export.cli", str(evil), "-o", str(tmp_path / "x.onnx")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and not marker.exists() and not (tmp_path / "x.onnx").exists()
    assert [line for line in proc.stderr.splitlines() if line.startswith("omniunet-export:")] == [
        line for line in proc.stderr.splitlines() if "refused" in line]


# -- calibration files --------------------------------------------------------------------


def _cal_file(tmp_path, edit) -> object:
    d = SMALL_CALIBRATION.to_dict()
    edit(d)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(d))
    return path


CALIBRATIONS = {
    "missing thermal": (lambda d: d.pop("thermal"), "missing field 'thermal'"),
    "missing fx": (lambda d: d["depth"].pop("fx"), "missing field 'fx'"),
    "missing crop": (lambda d: d.pop("crop_columns"), "missing field 'crop_columns'"),
    "fx zero": (lambda d: d["depth"].update(fx=0), "focal lengths must be positive"),
    "fy negative": (lambda d: d["thermal"].update(fy=-5.0), "focal lengths must be positive"),
    "cx NaN": (lambda d: d["thermal"].update(cx=float("nan")), "must be a finite number"),
    "fx inf": (lambda d: d["depth"].update(fx=float("inf")), "must be a finite number"),
    "fx string": (lambda d: d["depth"].update(fx="912"), "must be a finite number"),
    "fx true": (lambda d: d["depth"].update(fx=True), "must be a finite number"),
    "width zero": (lambda d: d["depth"].update(width=0), "size must be positive integers"),
    "crop beyond frame": (lambda d: d.update(crop_columns=[28, 161]), "crop columns must satisfy"),
    "crop reversed": (lambda d: d.update(crop_columns=[132, 28]), "crop columns must satisfy"),
    "crop negative": (lambda d: d.update(crop_columns=[-1, 104]), "crop columns must satisfy"),
    "crop one number": (lambda d: d.update(crop_columns=[28]), "malformed calibration"),
    "translation NaN": (lambda d: d.update(translation_m=[0, float("nan"), 0]), "translation must be 3 finite"),
    "rotation skewed": (lambda d: d.update(rotation=[[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]), "not orthonormal"),
    "depth a list": (lambda d: d.update(depth=[1, 2, 3]), "malformed calibration"),
}


@pytest.mark.parametrize("case", list(CALIBRATIONS))
def test_broken_calibration_file(tmp_path, case):
    edit, match = CALIBRATIONS[case]
    refused(CalibrationError, Calibration.load, _cal_file(tmp_path, edit), match=match)


def test_unreadable_calibration_file(tmp_path):
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00garbage")
    refused(CalibrationError, Calibration.load, tmp_path / "bin.json", match="cannot read calibration")
    (tmp_path / "list.json").write_text("[1, 2]")
    refused(CalibrationError, Calibration.load, tmp_path / "list.json", match="JSON object")
    (tmp_path / "deep.json").write_text("[" * 100000)
    refused(CalibrationError, Calibration.load, tmp_path / "deep.json")
    refused(CalibrationError, Calibration.load, tmp_path / "missing.json", match="cannot read calibration")
