"""Independent, seeded weight sets of any :class:`~.model.OmniUnetConfig`, for measuring
what lowering (INT8, FP16) does on weights nobody tuned it on.

No trained OmniUnet weights are published. The project's own untrained weights (PyTorch's
default init, :func:`exporter.untrained_model`) and the fixture's rule weights
(:func:`reference.rule_state_dict`) are what the precision gates were developed on; these
builders are other rules:

* ``timm``: timm's Swin init. ``trunc_normal_(std=.02)`` for every Linear weight and every
  relative-position bias table, Linear biases 0, LayerNorm weight 1 and bias 0; convolutions
  (tokenizers, decoder) keep PyTorch's default ``kaiming_uniform_(a=sqrt(5))`` as timm leaves
  them; BatchNorm weight 1, bias 0.
* ``kaiming``: ``kaiming_normal_`` (fan_in, as PyTorch computes it) for every weight of two
  or more dimensions (Linear, Conv, ConvTranspose, the bias tables); biases ``N(0, 0.02)``;
  norm gains 1, norm biases 0.
* ``outlier``: ``timm`` plus the large-magnitude outlier channels of trained transformers. In
  each stage a few channels of the residual stream (the same indices in every block of the
  stage) are made outliers: in about half the blocks, chosen by the seed, the rows of
  ``attn.proj`` and ``mlp.fc2`` writing those channels (weight and bias) and the gains of
  ``norm1``/``norm2`` at them are scaled by factors drawn from 20..50. The residual stream and
  the LayerNorm outputs feeding qkv and fc1 then carry a few channels 20-50x larger than the
  rest, which a per-tensor activation scale has to cover.

In every set the decoder's BatchNorm running statistics are then measured, as training leaves
them, on two seeded frames (:func:`fit_batchnorm`: the fixture's pattern re-weighted per
channel, plus noise). With the init's mean 0 / variance 1 the decoder's activations shrink
layer by layer and the label map is one class: 99.9 % of the pixels with timm's rule on the
reduced network, which would make label agreement meaningless.

Each builder takes ``(cfg=None, seed=0)`` (None: the published architecture) and returns a
state_dict with the model's keys, order, shapes and dtypes; integer buffers
(``relative_position_index``, ``num_batches_tracked``) are the model's own. Only
:class:`torch.Generator` objects seeded from ``seed`` draw: the global RNG is left as it was,
so the same seed gives the same tensors in any process.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from .model import OmniUnet, OmniUnetConfig, SwinBlock

StateDict = dict[str, torch.Tensor]

#: Outlier factor range and the fraction of blocks that get outliers (``outlier`` set).
OUTLIER_SCALE = (20.0, 50.0)
OUTLIER_BLOCK_FRACTION = 0.5
#: Input size of the frames BatchNorm statistics are fitted on (:func:`fit_batchnorm`).
FIT_SIZE = (64, 96)


def _model(cfg: OmniUnetConfig | None) -> OmniUnet:
    """The architecture; its default init draws from the global RNG, which is restored (every
    value is then overwritten from the builder's own generator)."""
    with torch.random.fork_rng(devices=[]):
        return OmniUnet(cfg).eval()


def _default_conv_init(w: torch.Tensor, b: torch.Tensor | None, g: torch.Generator) -> None:
    """PyTorch's ``_ConvNd.reset_parameters``, drawn from ``g``."""
    nn.init.kaiming_uniform_(w, a=math.sqrt(5), generator=g)
    if b is not None:
        fan_in, _ = nn.init._calculate_fan_in_and_fan_out(w)
        bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0
        nn.init.uniform_(b, -bound, bound, generator=g)


@torch.no_grad()
def fit_batchnorm(model: OmniUnet, seed: int, size: tuple[int, int] = FIT_SIZE, frames: int = 2) -> None:
    """Set every BatchNorm's running statistics from ``frames`` seeded inputs of ``size``
    (the fixture's pattern, randomly re-weighted per channel, plus noise), as training
    leaves them measured on data. Integer buffers are left as they were."""
    from .reference import rule_input

    g = torch.Generator().manual_seed(seed + 7_919)
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    if not bns:
        return
    counters = {id(m): m.num_batches_tracked.clone() for m in bns}
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the frames
        m.train()
    base = torch.from_numpy(rule_input(*size))
    for _ in range(frames):
        w = 0.5 + torch.rand(1, base.shape[1], 1, 1, generator=g)
        x = (base * w + 0.1 * torch.randn(base.shape, generator=g)).clamp(0, 1)
        model(x)
    for m in bns:
        m.momentum = 0.1
        m.eval()
        m.num_batches_tracked.copy_(counters[id(m)])


def _state(model: OmniUnet, seed: int, fit_bn: bool) -> StateDict:
    if fit_bn:
        fit_batchnorm(model, seed)
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@torch.no_grad()
def _timm_model(cfg: OmniUnetConfig | None, seed: int) -> OmniUnet:
    g = torch.Generator().manual_seed(seed)
    model = _model(cfg)
    for m in model.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02, generator=g)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose2d)):
            _default_conv_init(m.weight, m.bias, g)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
            m.running_mean.zero_()
            m.running_var.fill_(1.0)
        if hasattr(m, "relative_position_bias_table"):
            nn.init.trunc_normal_(m.relative_position_bias_table, std=0.02, generator=g)
    return model


def timm_state_dict(cfg: OmniUnetConfig | None = None, seed: int = 0, *, fit_bn: bool = True) -> StateDict:
    """timm's Swin init (see the module docstring), seeded."""
    return _state(_timm_model(cfg, seed), seed, fit_bn)


@torch.no_grad()
def kaiming_state_dict(cfg: OmniUnetConfig | None = None, seed: int = 0, *, fit_bn: bool = True) -> StateDict:
    """``kaiming_normal_`` (fan_in) for every weight of two or more dimensions, seeded."""
    g = torch.Generator().manual_seed(seed)
    model = _model(cfg)
    for name, p in model.named_parameters():
        leaf = name.rsplit(".", 1)[-1]
        if p.dim() >= 2:
            nn.init.kaiming_normal_(p, mode="fan_in", nonlinearity="relu", generator=g)
        elif leaf == "bias":
            nn.init.normal_(p, std=0.02, generator=g)
        else:  # LayerNorm / BatchNorm gains
            nn.init.ones_(p)
    for m in model.modules():
        if isinstance(m, (nn.LayerNorm, nn.BatchNorm2d)):
            nn.init.zeros_(m.bias)
    return _state(model, seed, fit_bn)


@torch.no_grad()
def outlier_state_dict(cfg: OmniUnetConfig | None = None, seed: int = 0, *, channels: int = 2,
                       scale: tuple[float, float] = OUTLIER_SCALE,
                       block_fraction: float = OUTLIER_BLOCK_FRACTION) -> StateDict:
    """``timm`` weights with ``channels`` outlier channels per stage (see the module
    docstring): in a seeded ``block_fraction`` of the blocks (at least one per stage), the
    ``attn.proj``/``mlp.fc2`` rows and ``norm1``/``norm2`` gains of those channels are
    scaled by factors drawn uniformly from ``scale``."""
    model = _timm_model(cfg, seed)
    g = torch.Generator().manual_seed(seed + 1_000_003)
    lo, hi = scale
    for stage in model.trunk.layers:
        blocks: list[SwinBlock] = list(stage.blocks)
        dim = blocks[0].norm1.weight.numel()
        idx = torch.randperm(dim, generator=g)[: min(channels, dim)]
        n_pick = max(1, round(block_fraction * len(blocks)))
        picked = torch.randperm(len(blocks), generator=g)[:n_pick].tolist()
        for b in sorted(picked):
            blk = blocks[b]
            factors = lo + (hi - lo) * torch.rand(4, len(idx), generator=g)
            blk.attn.proj.weight[idx] *= factors[0, :, None]
            blk.attn.proj.bias[idx] *= factors[0]
            blk.mlp.fc2.weight[idx] *= factors[1, :, None]
            blk.mlp.fc2.bias[idx] *= factors[1]
            blk.norm1.weight[idx] *= factors[2]
            blk.norm2.weight[idx] *= factors[3]
    return _state(model, seed, fit_bn=True)


#: The weight sets by name: ``WEIGHT_SETS[name](cfg, seed) -> state_dict``.
WEIGHT_SETS: dict[str, Callable[..., StateDict]] = {
    "timm": timm_state_dict,
    "kaiming": kaiming_state_dict,
    "outlier": outlier_state_dict,
}


def weight_set(name: str, cfg: OmniUnetConfig | None = None, seed: int = 0) -> StateDict:
    """The ``name`` weight set (one of :data:`WEIGHT_SETS`) of ``cfg``, seeded."""
    try:
        build = WEIGHT_SETS[name]
    except KeyError:
        raise ValueError(f"unknown weight set {name!r}; known: {', '.join(WEIGHT_SETS)}") from None
    return build(cfg, seed)
