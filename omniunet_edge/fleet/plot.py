"""``campaign.png``: one row per input (its name, its segmented frames, a bar of its class
areas in the classes' own colours; a grey bar and the status for an input that was not
relabelled), the campaign's totals on top and the class legend below. Drawn with OpenCV
(the runtime draws no plots with matplotlib: tests/test_layout.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..files import FileRefused, write_atomic

#: Rows drawn; the rest are counted in a last line (campaign.json has them all).
MAX_ROWS = 300
ROW_H, LABEL_W, COUNT_W, BAR_W, MARGIN = 18, 260, 90, 520, 10
FONT, SCALE = cv2.FONT_HERSHEY_SIMPLEX, 0.42
INK, GREY, RED = (20, 20, 20), (200, 200, 200), (200, 40, 40)


def _text(img, text: str, x: int, y: int, color=INK) -> None:
    cv2.putText(img, text, (x, y), FONT, SCALE, color, 1, cv2.LINE_AA)


def _fit(text: str, width: int) -> str:
    while text and cv2.getTextSize(text, FONT, SCALE, 1)[0][0] > width:
        text = text[:-2] + "~" if len(text) > 2 else ""
    return text


def campaign_image(summary: dict, classes: list[dict]) -> np.ndarray:
    """The figure as an RGB uint8 array."""
    rows = summary["inputs"][:MAX_ROWS]
    legend_rows = (len(classes) + 3) // 4
    h = MARGIN * 3 + ROW_H * (2 + len(rows) + (len(summary["inputs"]) > MAX_ROWS) + legend_rows + 1)
    w = MARGIN * 2 + LABEL_W + COUNT_W + BAR_W
    img = np.full((h, w, 3), 255, np.uint8)
    t = summary["totals"]
    status = ", ".join(f"{k} {v}" for k, v in sorted(summary["status"].items()))
    _text(img, _fit(f"campaign: {t['inputs']} inputs ({status}); {t['segmented']} frames segmented", w - 2 * MARGIN),
          MARGIN, MARGIN + 12)
    _text(img, _fit(f"model sha256 {summary['model_sha256'][:16]}...  class areas per input", w - 2 * MARGIN),
          MARGIN, MARGIN + 12 + ROW_H)
    colour = {c["name"]: tuple(int(v) for v in c["color"]) for c in classes}
    y = MARGIN * 2 + 2 * ROW_H
    for r in rows:
        _text(img, _fit(r["name"], LABEL_W - 8), MARGIN, y + 13)
        seg = r.get("counts", {}).get("segmented")
        _text(img, "-" if seg is None else str(seg), MARGIN + LABEL_W, y + 13)
        x0 = MARGIN + LABEL_W + COUNT_W
        fr = r.get("class_fractions") or {}
        if r["status"] == "ok" and sum(fr.values()) > 0:
            x = x0
            for c in classes:
                dx = int(round(fr.get(c["name"], 0.0) * BAR_W))
                if dx:
                    cv2.rectangle(img, (x, y + 3), (min(x0 + BAR_W, x + dx) - 1, y + ROW_H - 3),
                                  colour[c["name"]], -1)
                x += dx
        else:
            cv2.rectangle(img, (x0, y + 3), (x0 + BAR_W - 1, y + ROW_H - 3), GREY, -1)
            _text(img, r["status"], x0 + 6, y + 13, RED if r["status"] != "ok" else INK)
        y += ROW_H
    if len(summary["inputs"]) > MAX_ROWS:
        _text(img, f"... and {len(summary['inputs']) - MAX_ROWS} more inputs (campaign.json)", MARGIN, y + 13)
        y += ROW_H
    y += MARGIN
    per = (w - 2 * MARGIN) // 4
    for k, c in enumerate(classes):
        cx, cy = MARGIN + (k % 4) * per, y + (k // 4) * ROW_H
        cv2.rectangle(img, (cx, cy + 3), (cx + 12, cy + ROW_H - 3), colour[c["name"]], -1)
        cv2.rectangle(img, (cx, cy + 3), (cx + 12, cy + ROW_H - 3), INK, 1)
        _text(img, _fit(c["name"], per - 20), cx + 18, cy + 13)
    return img


def write_plot(summary: dict, path: Path, classes: list[dict]) -> str:
    """Write the figure (atomically); its file name, or why it was not written."""
    try:
        ok, data = cv2.imencode(".png", np.ascontiguousarray(campaign_image(summary, classes)[..., ::-1]))
        if not ok:
            return "not written: the PNG encoder failed"
        write_atomic(path, data.tobytes())
    except FileRefused as exc:
        return f"not written: {path} {exc.reason}"
    return path.name
