"""The deterministic weight and input rules of the reference fixture.

No trained OmniUnet weights are published. The fixture in ``tests/data/reference`` holds
outputs of the published implementation on weights and inputs built by these rules, so any
implementation can rebuild them from the key list alone. See that folder's README.

Imports torch only inside :func:`rule_state_dict`, so :func:`rule_input` serves torch-free
callers too (the benchmark's ONNX Runtime worker).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

_UNIT_WEIGHT_SUFFIXES = (
    "norm1.weight",
    "norm2.weight",
    "norm.weight",
    "double_conv.1.weight",
    "double_conv.4.weight",
)


def _base(n: int, j: int) -> np.ndarray:
    i = np.arange(n, dtype=np.float64)
    u = np.sin(12.9898 * i + 78.233 * (j + 1)) * 43758.5453
    return (u - np.floor(u)) * 2 - 1  # pseudo-uniform in [-1, 1)


def rule_value(key: str, j: int, shape: tuple[int, ...]) -> np.ndarray:
    """The float32 value the rule gives key ``key`` at sorted position ``j``."""
    n = int(np.prod(shape)) if shape else 1
    base = _base(n, j).reshape(shape)
    if key.endswith("running_var"):
        value = 1 + 0.25 * (base + 1)
    elif key.endswith("running_mean"):
        value = 0.05 * base
    elif key.endswith(_UNIT_WEIGHT_SUFFIXES):
        value = 1 + 0.1 * base
    elif key.endswith(".bias") or key.endswith("relative_position_bias_table"):
        value = 0.02 * base
    else:
        value = base * np.sqrt(6 / (n // shape[0]))
    return value.astype(np.float32)


def rule_state_dict(template: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rule weights for every floating tensor of ``template`` (a model's ``state_dict``);
    integer buffers keep the values the model computed itself."""
    import torch

    keys = sorted(template)
    out = {}
    for j, key in enumerate(keys):
        t = template[key]
        if t.is_floating_point():
            out[key] = torch.from_numpy(rule_value(key, j, tuple(t.shape)))
        else:
            out[key] = t.clone()
    return {k: out[k] for k in template}


def rule_input(height: int, width: int) -> np.ndarray:
    """The fixture's (1, 5, H, W) float32 input."""
    c = np.arange(5)[:, None, None]
    h = np.arange(height)[None, :, None]
    w = np.arange(width)[None, None, :]
    x = 0.5 + 0.5 * np.sin(0.05 * (c + 1) * h + 0.031 * (c + 2) * w + c)
    return x.astype(np.float32)[None]
