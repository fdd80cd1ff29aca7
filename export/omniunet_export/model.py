"""OmniUnet, re-implemented to reproduce the published network exactly.

Paper: "OmniUnet: A Multimodal Network for Unstructured Terrain Segmentation on Planetary
Rovers Using RGB, Depth, and Thermal Imagery". The published network is a Video-Swin
style 3-D Swin transformer (five stages) with summed per-modality tokenizers, followed by a
U-Net decoder of transposed convolutions.

What was adapted, and why it is still exact:

* The published code runs on a one-frame "video" ``(B, C, 1, H, W)``. The time axis has
  length 1 everywhere, so its window shrinks to 1 and its shift to 0; every tensor here is
  4-D ``(B, H, W, C)`` instead. The tokenizers keep their ``Conv3d`` parameters (the
  checkpoint's keys and shapes) but run a ``Conv2d`` with the first time slice of the kernel:
  the published code zero-pads time 1 -> 2, so the second slice only ever multiplies zeros.
* The random ``nn.Linear`` head that the published forward creates anew in every call is
  dropped; it has no trained weights.

Quirks kept on purpose (see reference-model.md): windows shrink to the grid when the grid
is not larger; the relative-position bias of an N-token window uses ``index[:N, :N]`` of the
full 16x7x7 index even when the window is not 7x7; padded tokens attend un-masked; patch
merging concatenates in the order (0,0), (1,0), (0,1), (1,1); the decoder pads by
``diff // 2`` with Python's floor division, so a negative difference crops the left/top.

All shape arithmetic is on Python ints from static shapes, so an export at a fixed input
size has constant pads and reshapes and no ``Shape`` node.

The model has one forward path, for every input size: PyTorch eager runs and the torch
baseline of the export's verification both use it, and it keeps no state of an input size.
The fixed-size rewrites of the export (a constant relative-position bias per block, the
pad/roll/window partition and its inverse as two gathers) live in :mod:`wrapper`, which
applies them to an export-time view of the model and leaves the model as it was.

Long because it is one network in timm's order (pure window functions, then modules from
leaf to root, encoder to decoder), read top to bottom against the published code.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from omniunet_edge.contract import MODALITIES, MODALITY_CHANNELS

LN_EPS = 1e-5


@dataclass(frozen=True)
class OmniUnetConfig:
    """Architecture hyper-parameters; the defaults are the published ones."""

    n_classes: int = 8
    #: Sensors with a tokenizer, RGB first; extra tokenizer i serves ``modalities[i + 1]``.
    modalities: tuple[str, ...] = MODALITIES
    embed_dim: int = 64
    depths: tuple[int, ...] = (2, 2, 2, 18, 2)
    num_heads: tuple[int, ...] = (4, 8, 16, 32, 64)
    window_size: tuple[int, int, int] = (16, 7, 7)
    mlp_ratio: float = 4.0
    patch_size: int = 4

    def __post_init__(self) -> None:
        if len(self.depths) != len(self.num_heads):
            raise ValueError(f"depths {self.depths} and num_heads {self.num_heads} differ in length")
        if not self.modalities or self.modalities[0] != "rgb" or len(set(self.modalities)) != len(self.modalities):
            raise ValueError(f"modalities must start with 'rgb' and not repeat, got {self.modalities}")
        if any(m not in MODALITIES for m in self.modalities):
            raise ValueError(f"unknown modality in {self.modalities}; known: {MODALITIES}")

    @property
    def dims(self) -> tuple[int, ...]:
        return tuple(self.embed_dim * 2**i for i in range(len(self.depths)))


# ---------------------------------------------------------------------------------------
# Pure tensor functions
# ---------------------------------------------------------------------------------------


def window_sizes(grid: tuple[int, int], window: tuple[int, int], shift: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """Published ``get_window_size``: an axis no larger than its window takes the grid size
    as window and loses its shift."""
    ws = tuple(g if g <= w else w for g, w in zip(grid, window))
    ss = tuple(0 if g <= w else s for g, w, s in zip(grid, window, shift))
    return ws, ss  # type: ignore[return-value]


def window_partition(x: torch.Tensor, window: tuple[int, int]) -> torch.Tensor:
    """(B, Hp, Wp, C) -> (B * nW, wh * ww, C), windows in row-major order."""
    b, h, w, c = x.shape
    wh, ww = window
    x = x.view(b, h // wh, wh, w // ww, ww, c).permute(0, 1, 3, 2, 4, 5)  # B, nH, nW, wh, ww, C
    return x.reshape(-1, wh * ww, c)


def window_reverse(windows: torch.Tensor, window: tuple[int, int], b: int, h: int, w: int) -> torch.Tensor:
    """(B * nW, wh * ww, C) -> (B, Hp, Wp, C); inverse of :func:`window_partition`."""
    wh, ww = window
    x = windows.view(b, h // wh, w // ww, wh, ww, -1).permute(0, 1, 3, 2, 4, 5)  # B, nH, wh, nW, ww, C
    return x.reshape(b, h, w, -1)


@lru_cache(maxsize=64)
def _shift_mask_np(hp: int, wp: int, window: tuple[int, int], shift: tuple[int, int]) -> np.ndarray:
    img = np.zeros((hp, wp), dtype=np.float32)
    cnt = 0
    for hs in (slice(-window[0]), slice(-window[0], -shift[0]), slice(-shift[0], None)):
        for ws in (slice(-window[1]), slice(-window[1], -shift[1]), slice(-shift[1], None)):
            img[hs, ws] = cnt
            cnt += 1
    nh, nw = hp // window[0], wp // window[1]
    labels = img.reshape(nh, window[0], nw, window[1]).transpose(0, 2, 1, 3).reshape(nh * nw, -1)
    diff = labels[:, None, :] - labels[:, :, None]  # nW, N, N
    return np.where(diff != 0, np.float32(-100.0), np.float32(0.0)).astype(np.float32)


def shift_mask(hp: int, wp: int, window: tuple[int, int], shift: tuple[int, int]) -> torch.Tensor:
    """Published ``compute_mask`` on the padded (Hp, Wp) grid: (nW, N, N), -100 between
    tokens of different shift regions, else 0. A constant for a fixed input size."""
    return torch.from_numpy(_shift_mask_np(hp, wp, window, shift))


def full_relative_position_index(window: tuple[int, int, int]) -> torch.Tensor:
    """The published (Wd*Wh*Ww, Wd*Wh*Ww) index into the bias table, for the full window."""
    coords = torch.stack(torch.meshgrid(*(torch.arange(s) for s in window), indexing="ij"))
    flat = coords.flatten(1)  # 3, N
    rel = (flat[:, :, None] - flat[:, None, :]).permute(1, 2, 0).contiguous()  # N, N, 3
    rel[:, :, 0] += window[0] - 1
    rel[:, :, 1] += window[1] - 1
    rel[:, :, 2] += window[2] - 1
    rel[:, :, 0] *= (2 * window[1] - 1) * (2 * window[2] - 1)
    rel[:, :, 1] *= 2 * window[2] - 1
    return rel.sum(-1)


# ---------------------------------------------------------------------------------------
# Modules, leaf to root
# ---------------------------------------------------------------------------------------


class PatchEmbed(nn.Module):
    """One modality's tokenizer: pad to a multiple of the patch, patchify, LayerNorm without
    affine parameters. Keeps the published Conv3d parameters (kernel 2x4x4)."""

    def __init__(self, in_chans: int, embed_dim: int, patch: int) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv3d(in_chans, embed_dim, kernel_size=(2, patch, patch), stride=(2, patch, patch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c, H, W) -> (B, ⌈H/4⌉, ⌈W/4⌉, C)."""
        _, _, h, w = x.shape
        pad_w, pad_h = -w % self.patch, -h % self.patch
        if pad_w or pad_h:
            x = F.pad(x, (0, pad_w, 0, pad_h))
        # The time axis is zero-padded 1 -> 2 in the published code: kernel slice 1 sees zeros.
        x = F.conv2d(x, self.proj.weight[:, :, 0], self.proj.bias, stride=self.patch)
        x = x.permute(0, 2, 3, 1)  # B, h, w, C
        return F.layer_norm(x, (x.shape[-1],), eps=LN_EPS)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class WindowAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int, window: tuple[int, int, int]) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        rows = (2 * window[0] - 1) * (2 * window[1] - 1) * (2 * window[2] - 1)
        self.relative_position_bias_table = nn.Parameter(torch.zeros(rows, num_heads))
        self.register_buffer("relative_position_index", full_relative_position_index(window))
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def relative_bias(self, n: int) -> torch.Tensor:
        """(heads, N, N) bias of an N-token window: the published ``index[:N, :N]`` slice."""
        idx = self.relative_position_index[:n, :n].reshape(-1)
        return self.relative_position_bias_table[idx].reshape(n, n, -1).permute(2, 0, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """(B*nW, N, C) windows -> same shape; ``mask`` is (nW, N, N) or None."""
        return self.attend(x, self.relative_bias(x.shape[1]), mask)

    def attend(self, x: torch.Tensor, bias: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The attention of :meth:`forward` with the (heads, N, N) relative bias given (the
        fixed-size export passes it as a constant, see :class:`wrapper.FixedSizeBlock`)."""
        bw, n, c = x.shape
        qkv = self.qkv(x).reshape(bw, n, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # B*nW, heads, N, hd
        attn = (q * self.scale) @ k.transpose(-2, -1)
        attn = attn + bias.unsqueeze(0)
        if mask is not None:
            nw = mask.shape[0]
            attn = attn.view(bw // nw, nw, self.num_heads, n, n) + mask.unsqueeze(1).unsqueeze(0)
            attn = attn.view(-1, self.num_heads, n, n)
        attn = attn.softmax(dim=-1)
        x = (attn @ v).transpose(1, 2).reshape(bw, n, c)
        return self.proj(x)


class SwinBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, window: tuple[int, int, int], shifted: bool, mlp_ratio: float) -> None:
        super().__init__()
        self.window = (window[1], window[2])
        self.shift = (window[1] // 2, window[2] // 2) if shifted else (0, 0)
        self.norm1 = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = WindowAttention(dim, num_heads, window)
        self.norm2 = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """(B, H, W, C) -> (B, H, W, C); ``mask`` is the layer's shift mask."""
        b, h, w, c = x.shape
        ws, ss = window_sizes((h, w), self.window, self.shift)
        shifted = any(s > 0 for s in ss)
        y = self.norm1(x)
        pad_b, pad_r = -h % ws[0], -w % ws[1]
        if pad_b or pad_r:
            y = F.pad(y, (0, 0, 0, pad_r, 0, pad_b))  # padded tokens attend un-masked
        hp, wp = h + pad_b, w + pad_r
        if shifted:
            y = torch.roll(y, shifts=(-ss[0], -ss[1]), dims=(1, 2))
        y = self.attn(window_partition(y, ws), mask if shifted else None)
        y = window_reverse(y, ws, b, hp, wp)
        if shifted:
            y = torch.roll(y, shifts=(ss[0], ss[1]), dims=(1, 2))
        if pad_b or pad_r:
            y = y[:, :h, :w, :]
        x = x + y
        return x + self.mlp(self.norm2(x))


class PatchMerging(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)
        self.norm = nn.LayerNorm(4 * dim, eps=LN_EPS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, W, C) -> (B, ⌈H/2⌉, ⌈W/2⌉, 2C)."""
        _, h, w, _ = x.shape
        if h % 2 or w % 2:
            x = F.pad(x, (0, 0, 0, w % 2, 0, h % 2))
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
        return self.reduction(self.norm(x))


class SwinStage(nn.Module):
    """Published ``BasicLayer``: blocks alternating plain/shifted, then optional merging.
    Returns the blocks' output (the skip feature, no norm) and the merged tokens."""

    def __init__(self, dim: int, depth: int, num_heads: int, window: tuple[int, int, int], mlp_ratio: float, downsample: bool) -> None:
        super().__init__()
        self.window = (window[1], window[2])
        self.shift = (window[1] // 2, window[2] // 2)
        self.blocks = nn.ModuleList(
            SwinBlock(dim, num_heads, window, shifted=i % 2 == 1, mlp_ratio=mlp_ratio) for i in range(depth)
        )
        self.downsample = PatchMerging(dim) if downsample else None

    def window_geometry(self, h: int, w: int) -> tuple[tuple[int, int], tuple[int, int], int, int]:
        """Window, shift and padded grid (Hp, Wp) of this stage for an (h, w) token grid."""
        ws, ss = window_sizes((h, w), self.window, self.shift)
        return ws, ss, -(-h // ws[0]) * ws[0], -(-w // ws[1]) * ws[1]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        _, h, w, _ = x.shape
        ws, ss, hp, wp = self.window_geometry(h, w)
        mask = shift_mask(hp, wp, ws, ss).to(x.device) if any(s > 0 for s in ss) else None
        for blk in self.blocks:
            x = blk(x, mask)
        return x, (self.downsample(x) if self.downsample is not None else None)


class SwinTrunk(nn.Module):
    def __init__(self, cfg: OmniUnetConfig) -> None:
        super().__init__()
        self.patch_embed = PatchEmbed(3, cfg.embed_dim, cfg.patch_size)
        for i, _ in enumerate(cfg.modalities[1:]):
            self.add_module(f"add_patch_embed_{i}", PatchEmbed(1, cfg.embed_dim, cfg.patch_size))
        n = len(cfg.depths)
        self.layers = nn.ModuleList(
            SwinStage(cfg.dims[i], cfg.depths[i], cfg.num_heads[i], cfg.window_size, cfg.mlp_ratio, downsample=i < n - 1)
            for i in range(n)
        )
        # Feeds only the published pooled output, which the segmentation never uses.
        self.norm = nn.LayerNorm(cfg.dims[-1], eps=LN_EPS)
        self._extra = tuple((MODALITIES.index(m), MODALITY_CHANNELS[m][0]) for m in cfg.modalities[1:])

    def tokenizers(self) -> list[tuple[PatchEmbed, int, slice]]:
        """(tokenizer, index into the modality weights, input channels) per tokenizer."""
        out = [(self.patch_embed, 0, slice(0, 3))]
        for i, (weight_idx, ch) in enumerate(self._extra):
            out.append((getattr(self, f"add_patch_embed_{i}"), weight_idx, slice(ch, ch + 1)))
        return out

    def embed(self, image: torch.Tensor, modalities: torch.Tensor | None) -> torch.Tensor:
        """(B, 5, H, W), (3,) -> (B, h, w, C): the tokenizers' outputs, weighted and summed."""
        x = None
        for embed, weight_idx, channels in self.tokenizers():
            tok = embed(image[:, channels])
            if modalities is not None:
                tok = tok * modalities[weight_idx]
            x = tok if x is None else x + tok
        assert x is not None
        return x

    def forward(self, image: torch.Tensor, modalities: torch.Tensor | None) -> list[torch.Tensor]:
        """(B, 5, H, W), (3,) -> the stage features, each (B, C_i, h_i, w_i)."""
        return self.stages(self.embed(image, modalities))

    def stages(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, h, w, C) tokens -> the stage features, each (B, C_i, h_i, w_i)."""
        feats = []
        for layer in self.layers:
            feat, x = layer(x)
            feats.append(feat.permute(0, 3, 1, 2))  # B, C, h, w
        return feats


class DoubleConv(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.double_conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.GELU(),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.GELU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.double_conv(x)


class Up(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.up = nn.ConvTranspose2d(cin, cin // 2, kernel_size=2, stride=2)
        self.conv = DoubleConv(cin, cout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.up(x)
        dy, dx = skip.shape[2] - x.shape[2], skip.shape[3] - x.shape[3]
        # Python floor division, as published: dx = -1 crops the left column.
        x = F.pad(x, [dx // 2, dx - dx // 2, dy // 2, dy - dy // 2])
        return self.conv(torch.cat([skip, x], dim=1))


class OutConv(nn.Module):
    def __init__(self, cin: int, n_classes: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, n_classes, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


def _published_modalities(max_channels: int, extra_modality: str | None) -> tuple[str, ...]:
    """The sensors of the published ``max_channels`` argument (3: RGB, 4: RGB + one, 5: all)."""
    if max_channels == 3 or max_channels == 5:
        if extra_modality is not None:
            raise ValueError(f"extra_modality is only for max_channels=4, got max_channels={max_channels}")
        return MODALITIES[:1] if max_channels == 3 else MODALITIES
    if max_channels == 4:
        if extra_modality not in MODALITIES[1:]:
            raise ValueError(f"max_channels=4 needs extra_modality 'depth' or 'thermal', got {extra_modality!r}")
        return ("rgb", extra_modality)
    raise ValueError(f"max_channels must be 3, 4 or 5 (R, G, B [, D] [, T]), got {max_channels!r}")


class OmniUnet(nn.Module):
    """The published OmniUnet. Module order follows the published ``state_dict``.

    Build it from a config, ``OmniUnet(OmniUnetConfig(n_classes=25, modalities=("rgb",)))``,
    or with the published code's arguments, ``OmniUnet(max_channels=5, n_classes=8)``
    (``max_channels=4`` needs ``extra_modality="depth"`` or ``"thermal"``: the weights cannot
    tell which sensor the one extra tokenizer was trained on).
    """

    def __init__(self, cfg: OmniUnetConfig | None = None, *, max_channels: int | None = None,
                 n_classes: int | None = None, extra_modality: str | None = None) -> None:
        super().__init__()
        if cfg is not None and (max_channels is not None or n_classes is not None or extra_modality is not None):
            raise ValueError("give either an OmniUnetConfig or the published arguments (max_channels, n_classes)")
        if cfg is None:
            cfg = OmniUnetConfig(n_classes=8 if n_classes is None else n_classes,
                                 modalities=_published_modalities(5 if max_channels is None else max_channels,
                                                                  extra_modality))
        self.cfg = cfg
        dims = cfg.dims
        for k in range(1, len(dims)):
            cin = dims[-k]
            self.add_module(f"up{k}", Up(cin, cin // 2))
        self.outc = OutConv(dims[0], cfg.n_classes)
        self.trunk = SwinTrunk(cfg)

    def forward(self, image: torch.Tensor, modalities: torch.Tensor | None = None) -> torch.Tensor:
        """Args:
            image: (B, 5, H, W) float32, R, G, B, D, T normalised to [0, 1].
            modalities: (3,) float32 weights of the RGB, depth and thermal tokens; None is
                the published forward (every tokenizer the checkpoint has, weight 1).

        Returns:
            (B, n_classes, ⌈H/4⌉, ⌈W/4⌉) float32 logits.
        """
        return self.decode(self.trunk(image, modalities))

    def decode(self, feats: list[torch.Tensor]) -> torch.Tensor:
        """Stage features, shallow to deep -> (B, n_classes, h_1, w_1) logits."""
        x = feats[-1]
        for k in range(1, len(feats)):
            x = getattr(self, f"up{k}")(x, feats[-1 - k])
        return self.outc(x)


def token_grids(height: int, width: int, n_stages: int, patch: int = 4) -> list[tuple[int, int]]:
    """The (h, w) token grid of every stage for an (H, W) input."""
    h, w = -(-height // patch), -(-width // patch)
    grids = []
    for _ in range(n_stages):
        grids.append((h, w))
        h, w = -(-h // 2), -(-w // 2)
    return grids


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
