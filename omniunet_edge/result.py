"""``Segmentation``: one terrain map, how it was made, and what the rover does with it
(colours, overlay, traversal cost, files)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .checks import describe
from .contract import TerrainClass
from .errors import InputError, ModelError


@dataclass
class Segmentation:
    """One terrain map and how it was made."""

    labels: NDArray[np.uint8]  # (H, W) class index
    confidence: NDArray[np.float32]  # (H, W) max softmax probability
    classes: tuple[TerrainClass, ...]
    modalities: tuple[str, ...]  # sensors the network used for this frame
    flags: dict[str, int] = field(default_factory=dict)  # degraded input: name -> pixel count (1: whole frame)
    timings: dict[str, float] = field(default_factory=dict)  # ms per stage
    deadline_ms: float | None = None  # the deadline this frame was given, if any
    late: bool = False  # total time exceeded deadline_ms (also flagged "late")

    @property
    def degraded(self) -> bool:
        """Something about this frame or its timing is flagged."""
        return bool(self.flags)

    def palette(self) -> NDArray[np.uint8]:
        """(C, 3) uint8 RGB colour per class."""
        return np.array([c.color for c in self.classes], dtype=np.uint8)

    def colorize(self) -> NDArray[np.uint8]:
        """(H, W, 3) uint8 RGB map in the class colours."""
        return self.palette()[self.labels]

    def overlay(self, rgb: NDArray[np.uint8], alpha: float = 0.5) -> NDArray[np.uint8]:
        """The map blended over an (H, W, 3) uint8 RGB image: ``alpha`` map, 1 - alpha image."""
        if not 0.0 <= alpha <= 1.0:
            raise InputError(f"alpha must be in [0, 1], got {alpha}")
        if not isinstance(rgb, np.ndarray) or rgb.shape != (*self.labels.shape, 3) or rgb.dtype != np.uint8:
            raise InputError(f"overlay image must be {(*self.labels.shape, 3)} uint8, got {describe(rgb)}")
        return cv2.addWeighted(self.colorize(), alpha, rgb, 1.0 - alpha, 0.0)

    def cost_map(self, void_cost: float | None = None) -> NDArray[np.float32]:
        """(H, W) float32 traversal cost of every pixel, from the class table.

        Args:
            void_cost: cost of class 0 (void/unknown); default the table's.

        Raises:
            ModelError: the model's class table has a class without a cost.
        """
        costs = []
        for c in self.classes:
            cost = void_cost if (c.index == 0 and void_cost is not None) else c.cost
            if cost is None:
                raise ModelError(f"class {c.index} ({c.name}) has no traversal cost in the model's class table")
            costs.append(cost)
        return np.asarray(costs, dtype=np.float32)[self.labels]

    def save(self, path: str | Path) -> Path:
        """``.png``/``.jpg``: the coloured map; ``.npz``: labels, confidence and cost map."""
        p = Path(path)
        if p.suffix.lower() == ".npz":
            arrays = {"labels": self.labels, "confidence": self.confidence}
            if all(c.cost is not None for c in self.classes):
                arrays["cost"] = self.cost_map()
            np.savez_compressed(p, **arrays)
        elif not cv2.imwrite(str(p), self.colorize()[..., ::-1]):
            raise InputError(f"cannot write image {p} (unknown extension or unwritable place)")
        return p
