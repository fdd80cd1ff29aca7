"""The report of an evaluation: the text table beside the paper's figures, CSV, JSON and the
confusion-matrix PNG (the figures themselves are :mod:`.metrics`')."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..contract import TerrainClass
from ..errors import InputError
from .metrics import METRICS, READINGS, Evaluation

#: The paper's reported figures (OmniUnet paper, table II and text; pipeline.md), in percent.
#: Keys are the indices of the published BASEPROD table; the paper calls 5 "Gravel", 7 "Bush".
PAPER = {
    "baseprod": {
        "images": 190, "modalities": "RGB-D-T",
        "total_pa": 80.37, "mean_pa": 46.59, "mean_iou": 38.77,
        "class_pa": {0: 90.48, 1: 77.44, 2: 39.04, 3: 28.30, 4: 26.57, 5: 51.83, 6: 18.40, 7: 40.68},
    },
    "rugd": {"images": 1487, "modalities": "RGB", "total_pa": 92.58, "mean_pa": 39.72, "mean_iou": 34.90},
}



def paper_table(classes: Sequence[TerrainClass]) -> tuple[str, dict] | None:
    """The paper's figures for this class table: BASEPROD (8 classes) or RUGD (25)."""
    if len(classes) == 8:
        return "baseprod", PAPER["baseprod"]
    if len(classes) == 25:
        return "rugd", PAPER["rugd"]
    return None


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:6.2f}"


def format_report(ev: Evaluation) -> str:
    """Per-class PA, IoU, Dice, precision and recall under both readings, and the totals,
    beside the paper's figures where it has them."""
    paper = paper_table(ev.classes)
    pname, pvals = paper if paper else (None, {})
    lines = [f"{len(ev.ids)} images" + (f"; paper: {pname}, {pvals['images']} images, {pvals['modalities']}" if paper else "")]
    for reading in READINGS:
        r = ev.reading(reading)
        lines.append("")
        lines.append(f"[{reading}]" + ("  (the published evaluation script)" if reading == "void_excluded"
                                        else "  (the paper table's arithmetic)"))
        header = f"{'class':<16}{'PA':>8}{'IoU':>8}{'Dice':>8}{'prec':>8}{'recall':>8}{'images':>8}"
        if pvals.get("class_pa"):
            header += f"{'paper PA':>10}"
        lines.append(header)
        for c in ev.classes:
            row = r["classes"].get(c.name)
            if row is None:
                continue
            line = f"{c.name:<16}" + "".join(f"{_pct(row[k]):>8}" for k in METRICS) + f"{row['images']:>8}"
            if pvals.get("class_pa"):
                line += f"{pvals['class_pa'].get(c.index, float('nan')):>10.2f}"
            lines.append(line)
        for key, label in (("total_pa", "total PA"), ("mean_pa", "mean PA"), ("mean_iou", "mean IoU")):
            line = f"{label:<16}{_pct(r[key]):>8}"
            if key in pvals:
                line += f"   paper {pvals[key]:.2f}"
            lines.append(line)
        lines.append(f"{'pooled PA':<16}{_pct(r['total_pa_pooled']):>8}")
    return "\n".join(lines)


def write_csv(ev: Evaluation, path: Path) -> None:
    """One row per reading and class: PA, IoU, Dice, precision, recall in percent, and the
    number of images the figure averages; then the totals."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["reading", "class", "index", *METRICS, "images"])
        for reading in READINGS:
            r = ev.reading(reading)
            for c in ev.classes:
                row = r["classes"].get(c.name)
                if row is None:
                    continue
                w.writerow([reading, c.name, c.index,
                            *("" if row[k] is None else f"{100 * row[k]:.4f}" for k in METRICS), row["images"]])
            for key in ("total_pa", "total_pa_pooled", "mean_pa", "mean_iou"):
                w.writerow([reading, key, "", "" if r[key] is None else f"{100 * r[key]:.4f}", "", "", "", "", ""])


def confusion_png(ev: Evaluation, path: Path, cell: int = 44) -> Path:
    """The summed confusion matrix, each row normalised by its ground-truth pixels (so the
    diagonal is each class's PA), as a labelled PNG."""
    conf = ev.total_confusion.astype(np.float64)
    rows = conf.sum(axis=1, keepdims=True)
    norm = np.divide(conf, rows, out=np.zeros_like(conf), where=rows > 0)
    n = len(ev.classes)
    label_w = 12 + 9 * max(len(c.name) for c in ev.classes)
    top = 40
    img = np.full((top + n * cell + 30, label_w + n * cell + 10, 3), 255, np.uint8)
    heat = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)  # BGR
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    for i in range(n):
        y = top + i * cell
        cv2.putText(img, ev.classes[i].name, (6, y + cell // 2 + 4), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, str(i), (label_w + i * cell + cell // 2 - 4, top - 8), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
        for j in range(n):
            x = label_w + j * cell
            img[y:y + cell - 1, x:x + cell - 1] = heat[i, j]
            if rows[i, 0] > 0:
                ink = (0, 0, 0) if norm[i, j] > 0.6 else (255, 255, 255)
                cv2.putText(img, f"{100 * norm[i, j]:.0f}", (x + 6, y + cell // 2 + 4), font, scale, ink, 1, cv2.LINE_AA)
    cv2.putText(img, "rows: ground truth, columns: prediction (column = class index); % of the row",
                (6, top + n * cell + 20), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"confusion, {len(ev.ids)} images", (6, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise InputError(f"cannot write {path}")
    return path


def write_outputs(ev: Evaluation, *, json_path: Path | None = None, csv_path: Path | None = None,
                  confusion_path: Path | None = None, extra: dict | None = None) -> None:
    if json_path:
        json_path.write_text(json.dumps({**(extra or {}), **ev.to_dict()}, indent=2) + "\n")
    if csv_path:
        write_csv(ev, csv_path)
    if confusion_path:
        confusion_png(ev, confusion_path)
