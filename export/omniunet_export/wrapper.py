"""Export-only graph around :class:`OmniUnet`: fixed input size, in-graph resize and argmax.

Kept apart from the model (as segment-anything does) so the network stays the published
one, with its one forward path, and the graph contract of :mod:`omniunet_edge.contract` is
produced in one place:

* :func:`fixed_size_view`: an export-time view of the model for one input size. It shares
  the model's parameters and buffers (nothing is copied) and replaces every block by a
  :class:`FixedSizeBlock`, which holds the block's relative-position bias as a (heads, N, N)
  constant instead of the 784x784 int64 index and a gather, and runs the pad/roll/window
  partition and its inverse as two gathers (:func:`window_gather_indices`). The values are
  the model's bit for bit. The model itself is left as it was, so nothing is undone after
  an export; the view reads the weights when it is built.
* :class:`SegmentationGraph`: that view, then the bicubic resize, argmax and confidence.
"""

from __future__ import annotations

import copy
import itertools

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from omniunet_edge.contract import OUTPUT_STRIDE

from .model import OmniUnet, SwinBlock, token_grids, window_sizes


def window_gather_indices(h: int, w: int, window: tuple[int, int], shift: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pad + roll + :func:`~model.window_partition` of an (h, w) token grid as one gather,
    and the inverse (:func:`~model.window_reverse` + roll back + crop) as another.

    ``forward[k]`` is the token that window slot ``k`` (windows row-major, tokens row-major
    inside a window) holds, as an index into the h*w tokens with one zero token appended at
    index h*w for the padding. ``inverse[t]`` is the window slot of token ``t``. Both are
    exact copies, so the result equals the published pad/roll/partition bit for bit.
    """
    wh, ww = window
    hp, wp = -(-h // wh) * wh, -(-w // ww) * ww
    nh, nw = hp // wh, wp // ww
    # Window slot k -> its (row, col) on the rolled, padded grid.
    wi, wj, a, b = np.meshgrid(np.arange(nh), np.arange(nw), np.arange(wh), np.arange(ww), indexing="ij")
    rr, cc = (wi * wh + a).ravel(), (wj * ww + b).ravel()
    # torch.roll(y, -s): rolled[i] = padded[(i + s) % n].
    pr, pc = (rr + shift[0]) % hp, (cc + shift[1]) % wp
    forward = np.where((pr < h) & (pc < w), pr * w + pc, h * w).astype(np.int64)
    inverse = np.empty(h * w, dtype=np.int64)
    real = forward < h * w
    inverse[forward[real]] = np.nonzero(real)[0]
    return forward, inverse


class FixedSizeBlock(nn.Module):
    """A :class:`~model.SwinBlock` at one (h, w) token grid, as the fixed-size export runs it:
    the relative-position bias is a constant and pad/roll/partition and their inverse are two
    gathers. Holds the block's own sub-modules under their names, so the graph's weights keep
    the model's names."""

    def __init__(self, block: SwinBlock, h: int, w: int) -> None:
        super().__init__()
        self.norm1, self.attn, self.norm2, self.mlp = block.norm1, block.attn, block.norm2, block.mlp
        self.grid = (h, w)
        ws, ss = window_sizes((h, w), block.window, block.shift)
        self.tokens = ws[0] * ws[1]
        self.shifted = any(s > 0 for s in ss)
        with torch.no_grad():
            bias = block.attn.relative_bias(self.tokens).detach().clone()
        fwd, inv = window_gather_indices(h, w, ws, ss)
        self.register_buffer("gather_forward", torch.from_numpy(fwd), persistent=False)
        self.register_buffer("gather_inverse", torch.from_numpy(inv), persistent=False)
        self.register_buffer("fixed_bias", bias, persistent=False)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """(B, h, w, C) -> (B, h, w, C), as :meth:`SwinBlock.forward <model.SwinBlock.forward>`."""
        b, h, w, c = x.shape
        if (h, w) != self.grid:
            raise ValueError(f"block fixed to a {self.grid[0]}x{self.grid[1]} token grid got {h}x{w}")
        y = self.norm1(x).reshape(b, h * w, c)
        y = torch.cat([y, y.new_zeros(b, 1, c)], dim=1)  # the padding token
        y = y[:, self.gather_forward].reshape(-1, self.tokens, c)
        y = self.attn.attend(y, self.fixed_bias, mask if self.shifted else None)
        y = y.reshape(b, -1, c)[:, self.gather_inverse].reshape(b, h, w, c)
        x = x + y
        return x + self.mlp(self.norm2(x))


def fixed_size_view(model: OmniUnet, height: int, width: int) -> OmniUnet:
    """An export-time view of ``model`` for (height, width) inputs: a copy of its module tree
    that shares its parameters and buffers, every block replaced by a :class:`FixedSizeBlock`
    of its stage's token grid. ``model`` is not changed; the view's constants (the biases) are
    those of the weights at the time of the call."""
    shared = {id(t): t for t in itertools.chain(model.parameters(), model.buffers())}
    view = copy.deepcopy(model, shared)
    grids = token_grids(height, width, len(view.trunk.layers), view.cfg.patch_size)
    for stage, (h, w) in zip(view.trunk.layers, grids):
        for i, block in enumerate(stage.blocks):
            stage.blocks[i] = FixedSizeBlock(block, h, w)
    return view


class SegmentationGraph(nn.Module):
    """(image, modalities) -> (logits, labels, confidence), as the contract states, at one
    input size; runs :func:`fixed_size_view` of ``model`` (``model`` is not changed)."""

    def __init__(self, model: OmniUnet, height: int, width: int) -> None:
        super().__init__()
        self.model = fixed_size_view(model, height, width)
        self.height = height
        self.width = width

        h, w = -(-height // OUTPUT_STRIDE), -(-width // OUTPUT_STRIDE)
        self.register_buffer("resize_rows", torch.from_numpy(bicubic_matrix(h, height)), persistent=False)
        self.register_buffer("resize_cols", torch.from_numpy(bicubic_matrix(w, width).T.copy()), persistent=False)

    def forward(self, image: torch.Tensor, modalities: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits = self.model(image, modalities)  # 1, C, ⌈H/4⌉, ⌈W/4⌉
        # The published prediction scripts: bicubic (a = -0.75), align_corners=False, as two
        # small matrix products (rows, then columns): the same weights as F.interpolate,
        # and about 40x faster under ONNX Runtime's CPU provider than its cubic Resize.
        full = self.resize_rows @ (logits @ self.resize_cols)  # 1, C, H, W
        top, labels = full.max(dim=1)  # 1, H, W
        # Max softmax probability without the softmax: 1 / sum(exp(logit - max)).
        confidence = 1.0 / torch.exp(full - top.unsqueeze(1)).sum(dim=1)
        return logits, labels.to(torch.uint8), confidence


def bicubic_matrix(n_in: int, n_out: int, a: float = -0.75) -> np.ndarray:
    """(n_out, n_in) float32 weights of PyTorch's 1-D bicubic upsampling with
    ``align_corners=False``: source ``(i + 0.5) * n_in / n_out - 0.5``, four taps with the
    cubic-convolution coefficients (A = -0.75), indices clamped to the edge. Computed in
    float32 as ATen does."""
    f = np.float32
    scale = f(n_in) / f(n_out)
    dst = np.arange(n_out, dtype=f)
    src = scale * (dst + f(0.5)) - f(0.5)
    i0 = np.floor(src)
    t = (src - i0).astype(f)
    A = f(a)

    def near(x):  # |x| <= 1
        return ((A + f(2)) * x - (A + f(3))) * x * x + f(1)

    def far(x):  # 1 < |x| < 2
        return ((A * x - f(5) * A) * x + f(8) * A) * x - f(4) * A

    coeffs = np.stack([far(t + f(1)), near(t), near(f(1) - t), far(f(2) - t)], axis=1).astype(f)
    m = np.zeros((n_out, n_in), dtype=np.float64)
    rows = np.arange(n_out)
    for k in range(4):
        idx = np.clip(i0.astype(np.int64) - 1 + k, 0, n_in - 1)
        np.add.at(m, (rows, idx), coeffs[:, k])  # clamped taps on the same edge pixel add up
    return m.astype(np.float32)


def reference_postprocess(logits: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The published argmax map of (1, C, h, w) logits: (H, W) uint8."""
    full = F.interpolate(logits, size=(height, width), mode="bicubic", align_corners=False)
    return full.argmax(dim=1)[0].to(torch.uint8)
