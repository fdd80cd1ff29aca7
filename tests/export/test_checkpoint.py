"""Checkpoint variants the published training code (and common wrappers) write, and bad ones."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
torch = pytest.importorskip("torch")

from omniunet_edge.errors import CheckpointError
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
