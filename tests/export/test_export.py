"""The exported ONNX file: parity with the recorded reference, graph contract, verification."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import onnx
import onnxruntime as ort
import pytest
torch = pytest.importorskip("torch")

from omniunet_edge import contract
from omniunet_edge.contract import ModelInfo, TerrainClass
from omniunet_edge.errors import CheckpointError, ExportError
from omniunet_export import cli, exporter
from omniunet_export.exporter import export_onnx, modality_subsets
from omniunet_export.reference import rule_input
from omniunet_export.wrapper import reference_postprocess

from ..conftest import FIXTURE_SIZES, SMALL_SIZE, reference_labels, reference_logits


def _run(path, image, weights=(1.0, 1.0, 1.0)):
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return sess.run(None, {"image": image, "modalities": np.asarray(weights, np.float32)})


@pytest.mark.parametrize("size", FIXTURE_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_onnx_matches_recorded_reference(reference_onnx, size):
    h, w = size
    logits, labels, confidence = _run(reference_onnx[size], rule_input(h, w))
    np.testing.assert_allclose(logits, reference_logits(h, w), rtol=1e-3, atol=1e-3)
    assert labels.dtype == np.uint8 and labels.shape == (1, h, w)
    assert np.mean(labels[0] == reference_labels(h, w)) >= 0.999
    assert confidence.dtype == np.float32 and np.all((confidence > 1 / 8) & (confidence <= 1))


@pytest.mark.parametrize("size", FIXTURE_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_graph_is_static_and_self_contained(reference_onnx, size):
    path = reference_onnx[size]
    # No .data file beside the models, no partial file left.
    assert sorted(p.name for p in path.parent.iterdir()) == sorted(f"ref_{h}x{w}.onnx" for h, w in FIXTURE_SIZES)
    model = onnx.load(str(path))
    assert not {n.op_type for n in model.graph.node} & {"Shape", "Size"}
    assert all(i.data_location != onnx.TensorProto.EXTERNAL for i in model.graph.initializer)
    h, w = size
    sig = {
        v.name: (onnx.helper.tensor_dtype_to_np_dtype(v.type.tensor_type.elem_type).name,
                 tuple(d.dim_value for d in v.type.tensor_type.shape.dim))
        for v in [*model.graph.input, *model.graph.output]
    }
    assert sig == contract.io_signature(h, w, 8)
    inferred = onnx.shape_inference.infer_shapes(model, strict_mode=True)
    for v in inferred.graph.value_info:
        dims = v.type.tensor_type.shape.dim
        assert all(d.HasField("dim_value") for d in dims), v.name
    onnx.checker.check_model(model, full_check=True)


def reference_model_config():
    from omniunet_export.model import OmniUnetConfig

    return OmniUnetConfig()


def test_metadata_round_trip(reference_onnx, reference_state_dict):
    model = onnx.load(str(reference_onnx[(128, 160)]), load_external_data=False)
    meta = {p.key: p.value for p in model.metadata_props}
    info = ModelInfo.from_metadata(meta)
    assert (info.height, info.width) == (128, 160)
    assert info.classes == contract.BASEPROD_CLASSES
    assert info.modalities == ("rgb", "depth", "thermal")
    assert info.untrained is False
    assert info.checkpoint_sha256 is None  # exported from an in-memory state_dict
    assert info.opset == contract.DEFAULT_OPSET
    assert "omniunet-export" in info.exporter and "torch" in info.exporter
    assert info.normalisation == contract.Normalisation()
    assert info.crop == (200, 1100)
    assert info.precision == "fp32"
    assert exporter.config_from_metadata(info) == reference_model_config()
    assert model.producer_name == contract.PRODUCER_NAME
    assert info.to_metadata() == meta


def test_modality_subsets_match_published_single_paths(small_onnx, small_model):
    h, w = SMALL_SIZE
    image = rule_input(h, w)
    trunk = small_model.trunk
    x = torch.from_numpy(image)
    published = {
        (1.0, 0.0, 0.0): trunk.patch_embed(x[:, 0:3]),
        (0.0, 1.0, 0.0): trunk.add_patch_embed_0(x[:, 3:4]),
        (0.0, 0.0, 1.0): trunk.add_patch_embed_1(x[:, 4:5]),
    }
    for weights, tokens in published.items():
        ref = small_model.decode(trunk.stages(tokens))
        logits, labels, _ = _run(small_onnx, image, weights)
        np.testing.assert_allclose(logits, ref.numpy(), rtol=1e-4, atol=1e-4)
        assert np.mean(labels[0] == reference_postprocess(ref, h, w).numpy()) >= 0.999
    assert len(modality_subsets(contract.MODALITIES)) == 7
    # The sensors' weights change the map: depth-only and thermal-only differ from RGB-D-T.
    full = _run(small_onnx, image)[0]
    assert not np.allclose(full, _run(small_onnx, image, (0.0, 0.0, 1.0))[0])


def test_untrained_export_is_marked(tmp_path, small_config):
    path = export_onnx(None, tmp_path / "u.onnx", height=64, width=64, untrained=True, untrained_config=small_config)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta[contract.KEY_UNTRAINED] == "true"
    assert contract.KEY_CHECKPOINT_SHA256 not in meta


def test_failed_verification_leaves_no_file(tmp_path, small_state_dict, monkeypatch):
    monkeypatch.setattr(exporter, "VERIFY_ATOL", -1.0)  # no difference can pass
    out = tmp_path / "m.onnx"
    with pytest.raises(ExportError, match="disagrees") as err:
        export_onnx(small_state_dict, out, height=64, width=64)
    assert "FAIL" in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_class_file_sets_classes(tmp_path, small_state_dict):
    lines = ["# index name r g b cost"] + [f"{i} c{i} {i} {2 * i} {3 * i} {i + 1}" for i in range(8)]
    (tmp_path / "classes.txt").write_text("\n".join(lines) + "\n")
    path = export_onnx(small_state_dict, tmp_path / "m.onnx", height=64, width=64, classes=tmp_path / "classes.txt", verify=False)
    info = ModelInfo.from_metadata({p.key: p.value for p in onnx.load(str(path)).metadata_props})
    assert info.classes[3] == TerrainClass(3, "c3", (3, 6, 9), 4.0)


def test_class_count_mismatch(tmp_path, small_state_dict):
    (tmp_path / "classes.txt").write_text("0 void 0 0 0\n1 sand 1 2 3\n")
    with pytest.raises(ExportError, match="8 classes but the class table has 2"):
        export_onnx(small_state_dict, tmp_path / "m.onnx", height=64, width=64, classes=tmp_path / "classes.txt")


def test_cli_exports_checkpoint_file(tmp_path, small_state_dict, capsys):
    ckpt = tmp_path / "model.pt"
    torch.save(small_state_dict, ckpt)
    assert cli.main([str(ckpt), "--height", "64", "--width", "96"]) == 0
    out = tmp_path / "model_64x96.onnx"
    assert out.is_file()
    assert f"wrote {out}" in capsys.readouterr().out
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta[contract.KEY_INPUT_SIZE] == "[64, 96]"
    assert len(meta[contract.KEY_CHECKPOINT_SHA256]) == 64


def test_cli_bad_checkpoint_is_one_line_and_exit_1(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert cli.main([str(bad), "-o", str(tmp_path / "x.onnx")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("omniunet-export: checkpoint")
    assert not (tmp_path / "x.onnx").exists()


def test_cli_needs_checkpoint_or_untrained():
    with pytest.raises(SystemExit) as err:
        cli.main([])
    assert err.value.code == 2


def test_cli_help_without_torch():
    code = "import sys; sys.modules['torch'] = None; from omniunet_export import cli; cli.main(['--help'])"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "--untrained" in proc.stdout


def test_checkpoint_error_is_typed_through_export(tmp_path):
    with pytest.raises(CheckpointError):
        export_onnx({"x": torch.zeros(1)}, tmp_path / "m.onnx")
