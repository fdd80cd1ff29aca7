"""Export-only graph around :class:`OmniUnet`: fixed input size, in-graph resize and argmax.

Kept apart from the model (as segment-anything does) so the network stays the published
one and the graph contract of :mod:`omniunet_edge.contract` is produced in one place.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .model import OmniUnet


class SegmentationGraph(nn.Module):
    """(image, modalities) -> (logits, labels, confidence), as the contract states."""

    def __init__(self, model: OmniUnet, height: int, width: int) -> None:
        super().__init__()
        self.model = model
        self.height = height
        self.width = width

    def forward(self, image: torch.Tensor, modalities: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits = self.model(image, modalities)  # 1, C, ⌈H/4⌉, ⌈W/4⌉
        # The published prediction scripts: bicubic (a = -0.75), align_corners=False.
        full = F.interpolate(logits, size=(self.height, self.width), mode="bicubic", align_corners=False)
        prob = full.softmax(dim=1)
        confidence, labels = prob.max(dim=1)  # 1, H, W
        return logits, labels.to(torch.uint8), confidence


def reference_postprocess(logits: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The published argmax map of (1, C, h, w) logits: (H, W) uint8."""
    full = F.interpolate(logits, size=(height, width), mode="bicubic", align_corners=False)
    return full.argmax(dim=1)[0].to(torch.uint8)
