"""Checkpoint variants the published training code (and common wrappers) write, and bad ones."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import pytest
torch = pytest.importorskip("torch")

from omniunet_edge.errors import CheckpointError
from omniunet_export import checkpoint as ckmod
from omniunet_export.checkpoint import load_checkpoint
from omniunet_export.model import OmniUnet, OmniUnetConfig
from omniunet_export.reference import rule_state_dict

from ..conftest import SMALL


def _save(obj, path: Path) -> Path:
    torch.save(obj, path)
    return path


def _assert_loaded(model: OmniUnet, sd: dict) -> None:
    for key, value in sd.items():
        assert torch.equal(model.state_dict()[key], value), key


def test_plain_state_dict_file(tmp_path, small_state_dict, small_config):
    loaded = load_checkpoint(_save(small_state_dict, tmp_path / "m.pt"))
    assert loaded.model.cfg == small_config
    assert not loaded.model.training
    assert len(loaded.sha256) == 64
    _assert_loaded(loaded.model, small_state_dict)


@pytest.mark.parametrize("wrapper", ["state_dict", "model", "net"])
def test_wrapped_state_dict(tmp_path, small_state_dict, wrapper):
    obj = {wrapper: small_state_dict, "epoch": 12, "optimizer": {"lr": torch.tensor(1e-4)}}
    _assert_loaded(load_checkpoint(_save(obj, tmp_path / "m.pt")).model, small_state_dict)


def test_module_prefix_is_stripped(small_state_dict):
    obj = {"state_dict": {f"module.{k}": v for k, v in small_state_dict.items()}}
    _assert_loaded(load_checkpoint(obj).model, small_state_dict)


def test_published_defaults_are_inferred(reference_state_dict):
    cfg = load_checkpoint(reference_state_dict).model.cfg
    assert cfg == OmniUnetConfig()


def test_n_classes_and_rgb_only_inferred():
    sd = rule_state_dict(OmniUnet(OmniUnetConfig(n_classes=25, modalities=("rgb",), **SMALL)).state_dict())
    assert not any("add_patch_embed" in k for k in sd)
    cfg = load_checkpoint(sd).model.cfg
    assert (cfg.n_classes, cfg.modalities) == (25, ("rgb",))


@pytest.mark.parametrize("extra", ["depth", "thermal"])
def test_four_channel_checkpoint_needs_its_sensor_named(extra):
    sd = rule_state_dict(OmniUnet(OmniUnetConfig(modalities=("rgb", extra), **SMALL)).state_dict())
    assert "trunk.add_patch_embed_0.proj.weight" in sd and "trunk.add_patch_embed_1.proj.weight" not in sd
    with pytest.raises(CheckpointError, match="depth or thermal"):
        load_checkpoint(sd)
    model = load_checkpoint(sd, extra_modality=extra).model
    assert model.cfg.modalities == ("rgb", extra)
    # The one extra tokenizer reads the named sensor's channel of the 5-channel input.
    (_, w_idx, channels) = model.trunk.tokenizers()[1]
    ch = {"depth": 3, "thermal": 4}[extra]
    assert (w_idx, channels) == ({"depth": 1, "thermal": 2}[extra], slice(ch, ch + 1))


def test_missing_key_is_named(small_state_dict):
    sd = dict(small_state_dict)
    del sd["trunk.layers.2.blocks.1.mlp.fc2.bias"]
    with pytest.raises(CheckpointError, match=r"missing keys: trunk\.layers\.2\.blocks\.1\.mlp\.fc2\.bias"):
        load_checkpoint(sd)


def test_unexpected_and_misshaped_keys_are_named(small_state_dict):
    sd = dict(small_state_dict)
    sd["head.weight"] = torch.zeros(3)
    sd["up1.up.bias"] = torch.zeros(7)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(sd)
    msg = str(err.value)
    assert "unexpected keys: head.weight" in msg
    assert "mis-shaped keys: up1.up.bias: checkpoint (7,), model (128,)" in msg


def test_not_an_omniunet(tmp_path):
    with pytest.raises(CheckpointError, match="missing key 'outc.conv.weight'"):
        load_checkpoint({"fc.weight": torch.zeros(2, 2)})


@pytest.mark.parametrize("obj", [[torch.zeros(2)], torch.zeros(3), "weights"], ids=["list", "tensor", "str"])
def test_not_a_dict(tmp_path, obj):
    with pytest.raises(CheckpointError, match="must hold a state_dict"):
        load_checkpoint(_save(obj, tmp_path / "m.pt"))


def test_non_tensor_entry(small_state_dict):
    with pytest.raises(CheckpointError, match="is a str, not a tensor"):
        load_checkpoint({**small_state_dict, "note": "hello"})


def test_truncated_file(tmp_path, small_state_dict):
    path = _save(small_state_dict, tmp_path / "m.pt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(path)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_pickle_with_code_is_refused(tmp_path, small_state_dict):
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": small_state_dict, "extra": _Payload()}, path)
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)


# -- fail closed: every malformed input is one line naming the key or the reason ----------

def _refused(source, match: str, **kwargs) -> str:
    with pytest.raises(CheckpointError, match=match) as err:
        load_checkpoint(source, **kwargs)
    msg = str(err.value)
    assert "\n" not in msg and len(msg) <= 2000, msg
    return msg


def _with(sd: dict, key: str, value) -> dict:
    return {**sd, key: value}


def test_text_file_saved_as_pt(tmp_path):
    (tmp_path / "model.pt").write_text("hello")
    _refused(tmp_path / "model.pt", r"model\.pt is unreadable")


@pytest.mark.parametrize("content", [b"", b"\x80\x02", b"PK\x03\x04" + b"\x00" * 40, b"\x00" * 1000,
                                     b"\x93NUMPY\x01\x00"], ids=["empty", "pickle-head", "zip-head", "zeros", "npy"])
def test_garbage_files(tmp_path, content):
    path = tmp_path / "m.pt"
    path.write_bytes(content)
    _refused(path, "empty" if not content else "unreadable|not a PyTorch|refused")


@pytest.mark.parametrize("fraction", [0.001, 0.1, 0.5, 0.9, 0.999])
def test_truncated_zip_at_any_length(tmp_path, small_state_dict, fraction):
    path = _save(small_state_dict, tmp_path / "m.pt")
    data = path.read_bytes()
    path.write_bytes(data[: max(1, int(len(data) * fraction))])
    _refused(path, "unreadable|not a PyTorch")


def test_zip_that_is_not_a_torch_file(tmp_path):
    with zipfile.ZipFile(tmp_path / "m.pt", "w") as z:
        z.writestr("hello.txt", "hello")
    _refused(tmp_path / "m.pt", "unreadable")


def test_legacy_pickle_and_numpy_file(tmp_path):
    import pickle

    import numpy as np

    (tmp_path / "p.pt").write_bytes(pickle.dumps({"a": 1}, protocol=4))
    _refused(tmp_path / "p.pt", "refused without running it")
    np.save(tmp_path / "w.npy", np.zeros(3))
    _refused(tmp_path / "w.npy", "refused without running it")


def test_directory_fifo_and_device(tmp_path):
    (tmp_path / "d.pt").mkdir()
    _refused(tmp_path / "d.pt", r"not a regular file \(a directory\)")
    os.mkfifo(tmp_path / "f.pt")
    _refused(tmp_path / "f.pt", r"not a regular file \(a FIFO\)")  # without blocking on the FIFO
    (tmp_path / "z.pt").symlink_to("/dev/zero")
    _refused(tmp_path / "z.pt", r"not a regular file \(a device\)")


def test_zero_d_tensor_where_a_weight_belongs(small_state_dict):
    msg = _refused(_with(small_state_dict, "outc.conv.weight", torch.tensor(1.0)), "'outc.conv.weight' has shape")
    assert "4-d" in msg
    _refused(_with(small_state_dict, "trunk.patch_embed.proj.weight", torch.zeros(16)), "5-d")
    key = "trunk.layers.0.blocks.0.attn.relative_position_bias_table"
    _refused(_with(small_state_dict, key, torch.zeros(3)), "2-d")


def test_zero_sized_shapes_do_not_build_a_huge_model(small_state_dict):
    _refused(_with(small_state_dict, "outc.conv.weight", torch.zeros(10**9, 0, 1, 1)), "no elements")
    _refused(_with(small_state_dict, "trunk.patch_embed.proj.weight", torch.zeros(0, 3, 2, 4, 4)), "no elements")


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
def test_sparse_and_other_layouts(tmp_path, small_state_dict):
    bias = small_state_dict["outc.conv.bias"]
    msg = _refused(_with(small_state_dict, "outc.conv.bias", bias.to_sparse()), "'outc.conv.bias' is a torch.sparse_coo")
    assert "dense" in msg
    w = small_state_dict["up1.up.weight"]
    _refused(_with(small_state_dict, "up1.up.weight", w.reshape(w.shape[0], -1).to_sparse_csr()), "sparse_csr")
    path = _save(_with(small_state_dict, "outc.conv.bias", bias.to_sparse()), tmp_path / "sparse.pt")
    _refused(path, "'outc.conv.bias' is a torch.sparse_coo")


@pytest.mark.parametrize("dtype", [torch.complex64, torch.complex128, torch.bool])
def test_complex_and_bool_weights(small_state_dict, dtype):
    bias = small_state_dict["outc.conv.bias"]
    _refused(_with(small_state_dict, "outc.conv.bias", bias.to(dtype)), f"'outc.conv.bias' has dtype {dtype}")


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.uint8])
def test_int_tensor_where_floats_belong(small_state_dict, dtype):
    w = small_state_dict["up1.up.weight"]
    _refused(_with(small_state_dict, "up1.up.weight", w.to(dtype)), "floating-point weights")


def test_float_where_an_integer_buffer_belongs(small_state_dict):
    key = "up1.conv.double_conv.1.num_batches_tracked"
    _refused(_with(small_state_dict, key, torch.tensor(1.5)), "integer buffer")


def test_relative_position_index_must_be_the_windows_own(small_state_dict):
    key = next(k for k in small_state_dict if k.endswith("relative_position_index"))
    bad = small_state_dict[key].clone()
    bad[0, 0] = 10**6
    _refused(_with(small_state_dict, key, bad), "differs from the index the window size")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_weights(small_state_dict, value):
    w = small_state_dict["up1.up.weight"].clone()
    w.view(-1)[:3] = value
    _refused(_with(small_state_dict, "up1.up.weight", w), r"key 'up1.up.weight' holds 3 non-finite values")


def test_non_finite_weights_in_a_file_and_in_half_precision(tmp_path, small_state_dict):
    w = small_state_dict["outc.conv.bias"].clone().half()
    w[0] = float("nan")
    path = _save(_with(small_state_dict, "outc.conv.bias", w), tmp_path / "nan.pt")
    _refused(path, "'outc.conv.bias' holds 1 non-finite values")


def test_float64_beyond_float32(small_state_dict):
    b = small_state_dict["outc.conv.bias"].double()
    b[1] = 1e300
    _refused(_with(small_state_dict, "outc.conv.bias", b), "1 values beyond the float32 range")


def test_half_and_double_weights_still_load(small_state_dict):
    for dtype in (torch.float16, torch.float64, torch.bfloat16):
        sd = {k: v.to(dtype) if v.is_floating_point() else v for k, v in small_state_dict.items()}
        assert load_checkpoint(sd).model.outc.conv.weight.dtype == torch.float32


@pytest.mark.parametrize("obj", [{"a": 1, "b": "x"}, {"w": [torch.zeros(2)]}, {"state_dict": {"a": 3}}],
                         ids=["ints", "list-of-tensors", "wrapped-ints"])
def test_dict_of_non_tensors(obj):
    _refused(obj, "not a tensor")


def test_empty_and_self_referencing_dicts(tmp_path):
    _refused({}, "empty state_dict")
    loop: dict = {}
    loop["model"] = loop
    _refused(loop, "refer to themselves")
    deep: dict = {"x": 1}
    for _ in range(ckmod.MAX_NESTING + 2):
        deep = {"state_dict": deep, "epoch": 1}
    _refused(deep, "nest more than")


def test_wrapped_with_tensor_metadata_beside_it(small_state_dict):
    obj = {"state_dict": small_state_dict, "epoch": torch.tensor(12)}
    _assert_loaded(load_checkpoint(obj).model, small_state_dict)


def test_module_prefix_collision(small_state_dict):
    _refused({**small_state_dict, "module.outc.conv.bias": small_state_dict["outc.conv.bias"]}, "twice")


def test_non_string_key(small_state_dict):
    _refused({**small_state_dict, 3: torch.zeros(1)}, "keys must be strings")


def test_block_gaps_are_named_quickly(small_state_dict):
    import time

    t0 = time.perf_counter()
    _refused(_with(small_state_dict, "trunk.layers.0.blocks.99999999.mlp.fc1.weight", torch.zeros(1)),
             "stage 0 lacks blocks")
    assert time.perf_counter() - t0 < 10


def test_wrong_shape_is_named(small_state_dict):
    _refused(_with(small_state_dict, "up1.up.weight", torch.zeros(2, 2, 2, 2)), r"mis-shaped keys: up1\.up\.weight")


def test_pickle_with_code_stays_one_line(tmp_path, small_state_dict):
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": small_state_dict, "extra": _Payload()}, path)
    msg = _refused(path, "it calls posix.system")
    assert "weights_only=True" in msg


def test_export_cli_refuses_a_text_checkpoint_in_one_line(tmp_path):
    import subprocess
    import sys

    (tmp_path / "model.pt").write_text("hello")
    proc = subprocess.run([sys.executable, "-m", "omniunet_export.cli", str(tmp_path / "model.pt"), "-o",
                           str(tmp_path / "x.onnx")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1 and not (tmp_path / "x.onnx").exists()
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("omniunet-export: ") and "unreadable" in lines[0], proc.stderr
