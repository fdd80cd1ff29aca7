"""``Segmentation``: one terrain map, how it was made, and what the rover does with it
(colours, overlay, traversal cost, files).

An unusable map. Where the network's own output broke the contract (a label >= the class
count, a confidence that is NaN/inf or outside [0, 1], an output of the wrong shape or
dtype), the ``Segmenter`` does not hand that output on: it returns :meth:`Segmentation.unusable`,
flagged ``model_output_invalid`` (the number of bad pixels), in which every pixel is label 0
(void/unknown) with confidence 0, :attr:`Segmentation.usable` is False and
:meth:`Segmentation.cost_map` is :data:`UNKNOWN_COST` everywhere, whatever ``void_cost`` says.
A planner that reads only the cost map therefore sees "no information" for the whole frame.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .checks import describe
from .contract import TerrainClass
from .errors import InputError, ModelError, one_line
from .files import FileRefused, write_atomic
from .flags import MODEL_OUTPUT_INVALID

#: Traversal cost of every pixel of an unusable map: ROS costmaps' NO_INFORMATION (255),
#: above their LETHAL_OBSTACLE (254) and every cost of the published class table.
UNKNOWN_COST = 255.0
#: Extensions :meth:`Segmentation.save` writes: the coloured map as an image, or the arrays.
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")
ARRAY_EXTENSIONS = (".npz",)
#: The process umask (read once, at import), for the mode of saved files.


def _number(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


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
    #: (H, W) bool: calibrated confidence below the model's fitted ``unknown_below`` (or the
    #: caller's): the cost map gives these pixels UNKNOWN_COST (:mod:`confidence`). None: no rule.
    unknown: NDArray[np.bool_] | None = None
    #: How far this frame is from the calibration set (:func:`confidence.ood_score`; higher is
    #: further); None where the model carries no confidence fit or the map is unusable.
    ood_score: float | None = None
    #: ``ood_score`` above the fit's threshold (also flagged ``out_of_distribution``).
    out_of_distribution: bool = False
    #: The temperature the confidence was calibrated with; None: the graph's raw max-softmax.
    temperature: float | None = None
    #: The graph's raw max-softmax where ``confidence`` is calibrated (else None: it is ``confidence``).
    raw_confidence: NDArray[np.float32] | None = None
    #: (C, h, w) float32 logits at the output stride, and the frame's out-of-distribution
    #: statistics (:func:`confidence.frame_features`), for the fit; None on an unusable map.
    logits: NDArray[np.float32] | None = None
    ood_features: NDArray[np.float64] | None = None

    @property
    def unknown_fraction(self) -> float:
        """Fraction of the map's pixels that are unknown (1.0 for an unusable map)."""
        if not self.usable:
            return 1.0
        return float(self.unknown.mean()) if self.unknown is not None and self.unknown.size else 0.0

    @classmethod
    def unusable(cls, size: tuple[int, int], classes: tuple[TerrainClass, ...], modalities: tuple[str, ...],
                 flags: dict[str, int], bad_pixels: int) -> Segmentation:
        """The map handed out in place of a network output that broke the contract: label 0
        (void/unknown) and confidence 0 everywhere, flagged ``model_output_invalid`` with
        ``bad_pixels``; its cost map is :data:`UNKNOWN_COST` everywhere."""
        flags[MODEL_OUTPUT_INVALID] = max(1, int(bad_pixels))
        return cls(labels=np.zeros(size, np.uint8), confidence=np.zeros(size, np.float32), classes=classes,
                   modalities=modalities, flags=flags)

    @property
    def usable(self) -> bool:
        """False where the network's output broke the contract (flag ``model_output_invalid``):
        the map is then void with confidence 0 and costs :data:`UNKNOWN_COST` everywhere."""
        return MODEL_OUTPUT_INVALID not in self.flags

    @property
    def degraded(self) -> bool:
        """Something about this frame or its timing is flagged."""
        return bool(self.flags)

    def palette(self) -> NDArray[np.uint8]:
        """(C, 3) uint8 RGB colour per class."""
        return np.array([c.color for c in self.classes], dtype=np.uint8)

    def colorize(self) -> NDArray[np.uint8]:
        """(H, W, 3) uint8 RGB map in the class colours (an unusable map: the void colour)."""
        return self.palette()[self.labels]

    def overlay(self, rgb: NDArray[np.uint8], alpha: float = 0.5) -> NDArray[np.uint8]:
        """The map blended over an (H, W, 3) uint8 RGB image: ``alpha`` map, 1 - alpha image.

        Raises:
            InputError: ``alpha`` is not a number in [0, 1], or the image is not (H, W, 3) uint8.
        """
        if not _number(alpha) or not 0.0 <= alpha <= 1.0:
            raise InputError(f"alpha must be a number in [0, 1], got {alpha!r}")
        if not isinstance(rgb, np.ndarray) or rgb.shape != (*self.labels.shape, 3) or rgb.dtype != np.uint8:
            raise InputError(f"overlay image must be {(*self.labels.shape, 3)} uint8, got {describe(rgb)}")
        return cv2.addWeighted(self.colorize(), float(alpha), np.asarray(rgb), 1.0 - float(alpha), 0.0)

    def cost_map(self, void_cost: float | None = None) -> NDArray[np.float32]:
        """(H, W) float32 traversal cost of every pixel, from the class table; an unknown
        pixel (:attr:`unknown`) costs :data:`UNKNOWN_COST`, and an unusable map (:attr:`usable`
        False) costs it everywhere.

        Args:
            void_cost: cost of class 0 (void/unknown), a finite number >= 0; default the table's.

        Raises:
            InputError: ``void_cost`` is not a finite number >= 0.
            ModelError: the model's class table has a class without a cost.
        """
        if void_cost is not None and (not _number(void_cost) or not (math.isfinite(void_cost) and void_cost >= 0)):
            raise InputError(f"void_cost must be a finite number >= 0 or None, got {void_cost!r}")
        if not self.usable:
            return np.full(self.labels.shape, UNKNOWN_COST, dtype=np.float32)
        costs = []
        for c in self.classes:
            cost = void_cost if (c.index == 0 and void_cost is not None) else c.cost
            if cost is None:
                raise ModelError(f"class {c.index} ({c.name}) has no traversal cost in the model's class table")
            costs.append(cost)
        cost = np.asarray(costs, dtype=np.float32)[self.labels]
        if self.unknown is not None:
            cost[self.unknown] = UNKNOWN_COST
        return cost

    def save(self, path: str | Path) -> Path:
        """``.png``/``.jpg``/``.jpeg``/``.bmp``: the coloured map; ``.npz``: labels,
        confidence, ``usable`` and (where every class has a cost) the cost map.

        The file is written to a temporary name in the same folder and renamed into place,
        so a failure leaves no partial file (and an older file of that name untouched).

        Raises:
            InputError: an unknown extension, a folder that does not exist, or a failed write.
        """
        if not isinstance(path, (str, os.PathLike)):
            raise InputError(f"path must be a str or a Path, got {type(path).__name__}")
        p = Path(path)
        ext = p.suffix.lower()
        if ext not in IMAGE_EXTENSIONS + ARRAY_EXTENSIONS:
            raise InputError(f"cannot save {p.name!r}: unknown extension {ext or '(none)'!r};"
                             f" use one of {', '.join(IMAGE_EXTENSIONS + ARRAY_EXTENSIONS)}")
        folder = p.parent
        if not folder.is_dir():
            raise InputError(f"cannot save {p}: folder {folder} does not exist")
        if p.is_dir():
            raise InputError(f"cannot save {p}: it is a folder")
        if ext in ARRAY_EXTENSIONS:
            arrays = {"labels": self.labels, "confidence": self.confidence, "usable": np.bool_(self.usable)}
            if not self.usable or all(c.cost is not None for c in self.classes):
                arrays["cost"] = self.cost_map()

            def write(f) -> None:
                np.savez_compressed(f, **arrays)
        else:
            ok, data = cv2.imencode(ext, np.ascontiguousarray(self.colorize()[..., ::-1]))
            if not ok:
                raise InputError(f"cannot encode the map as {ext}")

            def write(f) -> None:
                f.write(data.tobytes())
        try:
            write_atomic(p, write)
        except FileRefused as exc:
            raise InputError(one_line(f"cannot save {p}: it {exc.reason}")) from None
        return p
