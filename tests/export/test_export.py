"""The exported ONNX file: parity with the recorded reference, graph contract, verification."""

from __future__ import annotations

import os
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
from omniunet_export.output_path import check_out_path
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
    assert info.crop is None  # no built-in rig crops frames to 128x160 (it used to claim MaRTA's 900 columns)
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
    assert "--untrained" in proc.stdout and "--int8-frames" in proc.stdout


def test_checkpoint_error_is_typed_through_export(tmp_path):
    with pytest.raises(CheckpointError):
        export_onnx({"x": torch.zeros(1)}, tmp_path / "m.onnx")


def test_export_leaves_the_model_unchanged(tmp_path, small_config, small_state_dict, monkeypatch):
    """The fixed-size rewrites go to an export-time view: the model export_onnx worked on
    has no extra buffers or modules afterwards, the same state_dict, and still runs (the
    same computation, bit for bit) at another input size."""
    from omniunet_export.model import OmniUnet

    seen = []
    real = exporter._export_proto
    monkeypatch.setattr(exporter, "_export_proto", lambda model, *a: seen.append(model) or real(model, *a))
    export_onnx(small_state_dict, tmp_path / "m.onnx", height=64, width=96)
    (model,) = seen
    fresh = OmniUnet(small_config).eval()
    fresh.load_state_dict(small_state_dict)
    x = torch.from_numpy(np.random.default_rng(2).random((1, 5, 72, 104), dtype=np.float32))
    # Also after a second export of the same object, at another size.
    for _ in range(2):
        assert [n for n, _ in model.named_buffers()] == [n for n, _ in fresh.named_buffers()]
        assert [(n, type(m)) for n, m in model.named_modules()] == [(n, type(m)) for n, m in fresh.named_modules()]
        assert not any(hasattr(m, a) for m in model.modules() for a in ("fixed_bias", "gather_forward"))
        sd = model.state_dict()
        assert list(sd) == list(small_state_dict)
        assert all(torch.equal(sd[k], v) for k, v in small_state_dict.items())
        assert not model.training
        assert torch.equal(model(x, torch.ones(3)), fresh(x, torch.ones(3)))
        real(model, 72, 104, contract.DEFAULT_OPSET)


def test_cli_int8_frames_and_deprecated_calibration_alias(tmp_path, capsys):
    new = cli.build_parser().parse_args(["--untrained", "--int8-frames", str(tmp_path)])
    assert capsys.readouterr().err == ""
    old = cli.build_parser().parse_args(["--untrained", "--calibration", str(tmp_path), "--calibration", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert vars(old) == vars(new) and new.int8_frames == tmp_path
    assert len(err) == 1 and "--calibration is deprecated" in err[0] and "--int8-frames" in err[0]
    assert "deprecated alias of --int8-frames" in " ".join(cli.build_parser().format_help().split())


def test_cli_passes_int8_frames_to_the_export(tmp_path, capsys, monkeypatch):
    calls = []

    def fake_export(checkpoint, out, **kwargs):
        calls.append(kwargs)
        out.write_bytes(b"")
        return out

    monkeypatch.setattr(exporter, "export_onnx", fake_export)
    for flag in ("--int8-frames", "--calibration"):
        args = ["--untrained", "--precision", "int8", flag, str(tmp_path), "-o", str(tmp_path / "q.onnx")]
        assert cli.main(args) == 0
    assert [c["int8_frames"] for c in calls] == [tmp_path, tmp_path]
    assert "calibration" not in calls[0]
    assert capsys.readouterr().err.count("deprecated") == 1


def test_export_onnx_calibration_keyword_is_a_deprecated_alias(tmp_path, small_state_dict, monkeypatch):
    lowered = []
    frames = tmp_path / "frames"  # the model is written beside the frames, never into them
    frames.mkdir()
    monkeypatch.setattr(exporter, "_lower", lambda path, info, precision, h, w, frames, *a: lowered.append(frames))
    monkeypatch.setattr(exporter, "_record", lambda tmp, out, info, directory, h, w, what: (None, info))  # empty folder
    from omniunet_export import precision

    monkeypatch.setattr(precision, "check_int8_frames", lambda directory, h, w: (2, None))  # an empty folder, passed on
    with pytest.warns(DeprecationWarning, match="int8_frames"):
        export_onnx(small_state_dict, tmp_path / "m.onnx", height=64, width=64, precision="int8", verify=False,
                    calibration=frames)
    export_onnx(small_state_dict, tmp_path / "m.onnx", height=64, width=64, precision="int8", verify=False,
                int8_frames=frames)
    assert lowered == [frames, frames]
    with pytest.warns(DeprecationWarning), pytest.raises(TypeError, match="not both"):
        export_onnx(small_state_dict, tmp_path / "m.onnx", int8_frames=tmp_path, calibration=frames)


def test_export_says_what_it_is_doing(small_state_dict, tmp_path, caplog):
    """A 20 s to 2 min export prints each phase as it starts, not only when it is done."""
    import logging

    from omniunet_export.exporter import export_onnx

    with caplog.at_level(logging.INFO, logger="omniunet_export"):
        export_onnx(small_state_dict, tmp_path / "m.onnx", height=64, width=64)
    messages = [r.getMessage() for r in caplog.records]
    starts = [next(i for i, m in enumerate(messages) if m.startswith(p)) for p in ("exporting the 64x64 graph",
                                                                                 "exported 64x64 in", "verifying:")]
    assert starts == sorted(starts)


def test_architecture_name():
    from omniunet_export.exporter import architecture_name
    from omniunet_export.model import OmniUnetConfig

    from omniunet_edge.sample import SMALL_ARCHITECTURE

    assert architecture_name(OmniUnetConfig()) == "published"
    assert architecture_name(OmniUnetConfig(**SMALL_ARCHITECTURE)) == "small"
    assert architecture_name(OmniUnetConfig(embed_dim=32)) == "custom"
    assert architecture_name(OmniUnetConfig(n_classes=5)) == "published"  # the classes are not the architecture


def _bad_outputs(tmp_path):
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"never read")
    (tmp_path / "folder.onnx").mkdir()
    os.mkfifo(tmp_path / "fifo.onnx")
    (tmp_path / "to_folder.onnx").symlink_to(tmp_path / "folder.onnx")
    frames = tmp_path / "frames"
    (frames / "imgs").mkdir(parents=True)
    (tmp_path / "ckpt_link.onnx").symlink_to(ckpt)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    (tmp_path / "file").write_text("x")
    return ckpt, frames, [
        (tmp_path / "model.pt", "must end in .onnx"),
        (tmp_path / "folder.onnx", "exists and is a folder"),
        (tmp_path / "fifo.onnx", "exists and is not a regular file"),
        (tmp_path / "to_folder.onnx", "exists and is a folder"),
        (tmp_path / "ckpt_link.onnx", "is the checkpoint itself"),
        (frames / "imgs" / "m.onnx", "inside the --int8-frames folder"),
        (tmp_path / "file" / "m.onnx", "is not a folder"),
    ] + ([] if os.geteuid() == 0 else [(ro / "m.onnx", "not writable")])


def test_outputs_that_cannot_be_written_or_overwrite_an_input_are_refused_first(tmp_path, capsys, monkeypatch):
    """Before the checkpoint is read (it is not even a checkpoint here) and before any export
    work: one line, exit 1, the input untouched."""
    ckpt, frames, cases = _bad_outputs(tmp_path)
    monkeypatch.setattr(exporter, "load_checkpoint", lambda *a, **k: pytest.fail("read the checkpoint first"))
    for out, says in cases:
        rc = cli.main([str(ckpt), "-o", str(out), "--precision", "int8", "--int8-frames", str(frames)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1 and says in err[0], (out, err)
        with pytest.raises(ExportError, match=says.replace("-", r"\-")):
            check_out_path(out, ckpt, frames)
    assert ckpt.read_bytes() == b"never read" and (tmp_path / "fifo.onnx").is_fifo()
    assert check_out_path(tmp_path / "new" / "deeper" / "m.onnx", ckpt, frames).name == "m.onnx"


def test_keep_fp32_writes_the_verified_reference_beside_the_lowered_file(tmp_path, small_state_dict):
    """--keep-fp32: the reduced-precision export also keeps its verified FP32 graph (what
    omniunet-check --reference needs) instead of a second export of the same checkpoint."""
    from omniunet_edge.engines import read_metadata

    h, w = SMALL_SIZE
    out, ref = tmp_path / "m_fp16.onnx", tmp_path / "ref" / "m.onnx"
    export_onnx(small_state_dict, out, height=h, width=w, precision="fp16", keep_fp32=ref)
    assert ModelInfo.from_metadata(read_metadata(out)).precision == "fp16"
    kept = ModelInfo.from_metadata(read_metadata(ref))
    assert kept.precision == "fp32" and (kept.height, kept.width) == (h, w)
    assert not [p for p in tmp_path.rglob("*.partial")]
    plain = export_onnx(small_state_dict, tmp_path / "plain.onnx", height=h, width=w)
    frame = {contract.INPUT_IMAGE: np.random.default_rng(0).normal(size=(1, 5, h, w)).astype(np.float32),
             contract.INPUT_MODALITIES: np.ones(3, np.float32)}
    a, b = (ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).run(None, frame) for p in (ref, plain))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    with pytest.raises(ExportError, match="keep_fp32 is for a reduced precision"):
        export_onnx(small_state_dict, tmp_path / "x.onnx", height=h, width=w, keep_fp32=tmp_path / "y.onnx")
    with pytest.raises(ExportError, match="is the output itself"):
        export_onnx(small_state_dict, out, height=h, width=w, precision="fp16", keep_fp32=out)
