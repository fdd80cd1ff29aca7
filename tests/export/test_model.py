"""The PyTorch network against the published one: keys, quirks, recorded outputs."""

from __future__ import annotations

import numpy as np
import pytest
torch = pytest.importorskip("torch")
import torch.nn.functional as F

from omniunet_export.model import (
    OmniUnet,
    PatchEmbed,
    count_parameters,
    full_relative_position_index,
    shift_mask,
    window_partition,
    window_reverse,
    window_sizes,
)
from omniunet_export.reference import rule_input
from omniunet_export.wrapper import reference_postprocess

from ..conftest import FIXTURE_SIZES, manifest, reference_labels, reference_logits


def test_state_dict_equals_manifest_keys_order_shapes_dtypes():
    sd = OmniUnet().state_dict()
    ref = manifest()
    assert list(sd) == list(ref)
    for key, spec in ref.items():
        assert list(sd[key].shape) == spec["shape"], key
        assert str(sd[key].dtype).removeprefix("torch.") == spec["dtype"], key


def test_parameter_count_is_published():
    assert round(count_parameters(OmniUnet()) / 1e6, 1) == 103.0


@pytest.mark.parametrize("size", FIXTURE_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_eager_matches_recorded_reference(reference_model, size):
    h, w = size
    logits = reference_model(torch.from_numpy(rule_input(h, w)))
    np.testing.assert_allclose(logits.numpy(), reference_logits(h, w), rtol=1e-3, atol=1e-3)
    labels = reference_postprocess(logits, h, w).numpy()
    assert np.mean(labels == reference_labels(h, w)) >= 0.999


def test_conv2d_on_first_kernel_slice_equals_published_conv3d():
    torch.manual_seed(0)
    embed = PatchEmbed(3, 64, 4)
    x = torch.rand(1, 3, 30, 42)  # neither side a multiple of 4
    ours = embed(x)
    # Published: pad W, then H, to multiples of 4; the time axis 1 -> 2 with zeros; Conv3d.
    video = F.pad(x, (0, 2, 0, 2)).unsqueeze(2)
    video = F.pad(video, (0, 0, 0, 0, 0, 1))
    ref = embed.proj(video)  # 1, 64, 1, 8, 11
    ref = F.layer_norm(ref[:, :, 0].permute(0, 2, 3, 1), (64,), eps=1e-5)
    assert ours.shape == (1, 8, 11, 64)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


def test_window_shrinks_and_loses_shift_per_axis():
    assert window_sizes((6, 8), (7, 7), (3, 3)) == ((6, 7), (0, 3))
    assert window_sizes((4, 5), (7, 7), (3, 3)) == ((4, 5), (0, 0))
    assert window_sizes((7, 7), (7, 7), (3, 3)) == ((7, 7), (0, 0))


def test_window_partition_round_trip_and_order():
    x = torch.arange(2 * 14 * 21 * 3, dtype=torch.float32).reshape(2, 14, 21, 3)
    windows = window_partition(x, (7, 7))
    assert windows.shape == (2 * 2 * 3, 49, 3)
    torch.testing.assert_close(windows[1].reshape(7, 7, 3), x[0, :7, 7:14])  # row-major windows
    torch.testing.assert_close(window_reverse(windows, (7, 7), 2, 14, 21), x)


def test_shift_mask_marks_cross_region_pairs():
    mask = shift_mask(14, 14, (7, 7), (3, 3))
    assert mask.shape == (4, 49, 49)
    assert torch.all(mask[0] == 0)  # the top-left window lies in one region
    assert set(mask.unique().tolist()) == {-100.0, 0.0}
    last = mask[3].reshape(7, 7, 7, 7)
    assert last[0, 0, 0, 0] == 0 and last[0, 0, 6, 6] == -100  # (0,0) and (6,6) straddle both cuts
    # Shift 0 on an axis: that axis adds no cut.
    only_w = shift_mask(6, 14, (6, 7), (0, 3)).reshape(2, 6, 7, 6, 7)
    assert torch.all(only_w[:, :, 0, :, 0] == 0)


def test_relative_index_slice_is_the_published_quirk():
    full = full_relative_position_index((16, 7, 7))
    assert full.shape == (784, 784) and int(full.max()) == 5238
    torch.testing.assert_close(OmniUnet().trunk.layers[0].blocks[0].attn.relative_position_index, full)
    # A 4x5 window (N=20) takes the first 20 rows of the 16x7x7 layout: token 7 is (h=1, w=0)
    # in that layout, not (h=1, w=2) as a true 4x5 index would have it.
    coords = torch.stack(torch.meshgrid(torch.arange(16), torch.arange(7), torch.arange(7), indexing="ij")).flatten(1)
    assert coords[:, 7].tolist() == [0, 1, 0]
    assert int(full[0, 7]) == 15 * 13 * 13 + 5 * 13 + 6


def test_decoder_floor_division_crops_left_column():
    # 128x160: stage 5 (2x3) upsamples to 4x6 against a 4x5 skip: dx = -1 -> crop left.
    from omniunet_export.model import Up

    up = Up(8, 4)
    torch.manual_seed(0)
    deep, skip = torch.rand(1, 8, 2, 3), torch.rand(1, 4, 4, 5)
    x = up.up(deep)
    seen = {}
    up.conv.register_forward_hook(lambda m, i, o: seen.setdefault("in", i[0]))
    up(deep, skip)
    torch.testing.assert_close(seen["in"][:, 4:], x[:, :, :, 1:])


def test_single_modality_paths_equal_published(reference_model):
    image = torch.from_numpy(rule_input(128, 160))
    trunk = reference_model.trunk
    published = {
        (1.0, 0.0, 0.0): trunk.patch_embed(image[:, 0:3]),
        (0.0, 1.0, 0.0): trunk.add_patch_embed_0(image[:, 3:4]),
        (0.0, 0.0, 1.0): trunk.add_patch_embed_1(image[:, 4:5]),
    }
    for weights, tokens in published.items():
        ours = reference_model(image, torch.tensor(weights))
        ref = reference_model.decode(trunk.stages(tokens))
        assert torch.equal(ours, ref), weights
    # (1, 1, 1) is the published RGB-D-T forward.
    assert torch.equal(reference_model(image, torch.ones(3)), reference_model(image))


@pytest.mark.parametrize("size", [(72, 104), (128, 160), (100, 76)])
def test_fixed_size_window_gathers_are_bit_exact(small_config, small_state_dict, torch, size):
    """The export's fixed-size view replaces pad/roll/partition (and the inverse) by gathers
    and the relative bias by a constant: the logits are equal bit for bit, shifted and plain
    blocks, padded grids included."""
    from omniunet_export.model import OmniUnet
    from omniunet_export.wrapper import FixedSizeBlock, fixed_size_view

    m = OmniUnet(small_config).eval()
    m.load_state_dict(small_state_dict)
    x = torch.from_numpy(np.random.default_rng(1).random((1, 5, *size), dtype=np.float32))
    plain = m(x)
    view = fixed_size_view(m, *size)
    blocks = [blk for st in view.trunk.layers for blk in st.blocks]
    assert blocks and all(isinstance(blk, FixedSizeBlock) and blk.gather_forward is not None for blk in blocks)
    assert any(blk.shifted for blk in blocks) and any(blk.gather_forward.numel() > blk.gather_inverse.numel()
                                                      for blk in blocks)  # shifted and padded grids occur
    gathered = view(x)
    assert torch.equal(plain, gathered)
    # The view shares the weights and leaves the model's blocks alone.
    assert view.trunk.layers[0].blocks[0].attn.qkv.weight is m.trunk.layers[0].blocks[0].attn.qkv.weight
    assert not any(isinstance(mod, FixedSizeBlock) for mod in m.modules())
    assert torch.equal(m(x), plain)


def test_window_gather_indices_invert_each_other():
    from omniunet_export.wrapper import window_gather_indices

    fwd, inv = window_gather_indices(6, 10, (6, 7), (0, 3))  # W padded 10 -> 14, shifted by 3
    assert fwd.shape == (6 * 14,) and inv.shape == (60,)
    assert np.array_equal(fwd[inv], np.arange(60))  # every token comes back from its slot
    assert np.count_nonzero(fwd == 60) == 6 * 4  # the padding slots read the zero token


def test_fixed_size_block_refuses_another_grid(small_model, torch):
    from omniunet_export.wrapper import fixed_size_view

    view = fixed_size_view(small_model, 72, 104)
    with pytest.raises(ValueError, match="fixed to a 18x26 token grid got 16x16"):
        view(torch.zeros(1, 5, 64, 64))


def test_published_constructor_arguments(torch):
    """OmniUnet(max_channels=5, n_classes=8) as in the published code builds the same network
    as the config; 3 and 4 channels have the tokenizers the published code gives them."""
    from omniunet_export.model import OmniUnet, OmniUnetConfig

    small = dict(embed_dim=16, depths=(1, 1), num_heads=(1, 1))
    assert OmniUnet(max_channels=5, n_classes=8).cfg == OmniUnetConfig()
    assert OmniUnet(max_channels=3, n_classes=25).cfg.modalities == ("rgb",)
    assert OmniUnet(max_channels=4, extra_modality="thermal").cfg.modalities == ("rgb", "thermal")
    keys = set(OmniUnet(OmniUnetConfig(**small, modalities=("rgb", "depth"))).state_dict())
    assert "trunk.add_patch_embed_0.proj.weight" in keys and not any("add_patch_embed_1" in k for k in keys)
    with pytest.raises(ValueError, match="needs extra_modality"):
        OmniUnet(max_channels=4)
    with pytest.raises(ValueError, match="must be 3, 4 or 5"):
        OmniUnet(max_channels=6)
    with pytest.raises(ValueError, match="either an OmniUnetConfig"):
        OmniUnet(OmniUnetConfig(), n_classes=8)
