"""Side-by-side figures like the paper's: RGB, thermal, prediction and ground truth, with
the class legend."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from ..normalise import Normalised
from ..result import Segmentation

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TITLE_H = 28
_GAP = 6


def _panel(image: NDArray[np.uint8], title: str) -> NDArray[np.uint8]:
    h, w = image.shape[:2]
    out = np.full((h + _TITLE_H, w, 3), 255, np.uint8)
    out[_TITLE_H:] = image
    cv2.putText(out, title, (4, _TITLE_H - 9), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def _thermal_panel(norm: Normalised) -> NDArray[np.uint8]:
    """The thermal channel the network saw, in the inferno colour map; grey if it had none."""
    h, w = norm.image.shape[2:]
    if norm.modalities[2] <= 0:
        grey = np.full((h, w, 3), 128, np.uint8)
        cv2.putText(grey, "no thermal", (8, h // 2), _FONT, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        return grey
    t = np.clip(norm.image[0, 4] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.applyColorMap(t, cv2.COLORMAP_INFERNO)[..., ::-1]


def _legend(result: Segmentation, width: int, present: set[int]) -> NDArray[np.uint8]:
    entries = [c for c in result.classes if c.index in present]
    cols = max(1, width // 170)
    rows = -(-len(entries) // cols)
    out = np.full((rows * 24 + 8, width, 3), 255, np.uint8)
    for k, c in enumerate(entries):
        x, y = 8 + (k % cols) * 170, 8 + (k // cols) * 24
        cv2.rectangle(out, (x, y), (x + 16, y + 16), tuple(int(v) for v in c.color), -1)
        cv2.rectangle(out, (x, y), (x + 16, y + 16), (0, 0, 0), 1)
        cv2.putText(out, f"{c.index} {c.name}", (x + 22, y + 13), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def side_by_side(norm: Normalised, result: Segmentation, ground_truth: NDArray | None = None) -> NDArray[np.uint8]:
    """(H', W', 3) uint8 RGB figure: the RGB and thermal the network saw, its prediction and,
    when given, the ground truth; a legend of the classes that appear below."""
    rgb = np.clip(np.moveaxis(norm.image[0, :3], 0, -1) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    palette = result.palette()
    panels = [_panel(rgb, "RGB"), _panel(_thermal_panel(norm), "thermal"),
              _panel(palette[result.labels], "prediction")]
    present = set(np.unique(result.labels).tolist())
    if ground_truth is not None:
        panels.append(_panel(palette[ground_truth], "ground truth"))
        present |= set(np.unique(ground_truth).tolist())
    gap = np.full((panels[0].shape[0], _GAP, 3), 255, np.uint8)
    row = panels[0]
    for p in panels[1:]:
        row = np.concatenate([row, gap, p], axis=1)
    return np.concatenate([row, _legend(result, row.shape[1], present)], axis=0)


#: The stamp on every image an untrained model's output is drawn into.
UNTRAINED_STAMP = "UNTRAINED MODEL: random weights, this map is meaningless"


def stamp_untrained(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """A copy of an (H, W, 3) RGB image with a red banner across its top saying the model is
    untrained, sized to the image (the text is shortened where the image is narrow)."""
    out = np.ascontiguousarray(image).copy()
    h, w = out.shape[:2]
    text = UNTRAINED_STAMP
    scale = max(0.3, min(1.0, w / 1100))
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    if tw > w - 8:
        text = "UNTRAINED"
        (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    band = min(h, th + base + 8)
    out[:band] = (200, 0, 0)
    cv2.putText(out, text, (4, band - base - 3), _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out
