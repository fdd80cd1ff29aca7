"""The report of an evaluation: the text table beside the paper's figures, CSV, JSON and the
confusion-matrix PNG (the figures themselves are :mod:`.metrics`').

The report names the sensors fed and how many images the network used each in, and says
so when that is not the sensor set of the paper's table it is printed beside. Every file is
written atomically (a temporary file renamed into place).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..contract import TerrainClass
from ..errors import InputError, one_line
from ..files import FileRefused, write_atomic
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


def modality_label(modalities: Sequence[str]) -> str:
    """``("rgb", "depth", "thermal")`` -> ``"RGB-D-T"`` (the paper's notation)."""
    short = {"rgb": "RGB", "depth": "D", "thermal": "T"}
    return "-".join(short[m] for m in ("rgb", "depth", "thermal") if m in set(modalities))


def modality_lines(ev: Evaluation, paper: dict | None) -> list[str]:
    """What the report says about the sensors: fed, used per image, and any mismatch with
    the paper's table."""
    if ev.modalities is None:
        return []
    n = len(ev.ids)
    used = ", ".join(f"{m} {ev.modality_images.get(m, 0)}/{n}" for m in ev.modalities)
    lines = [(f"modalities fed: {modality_label(ev.modalities)} ({', '.join(ev.modalities)});"
              f" used by the network, images: {used}")]
    short = [m for m in ev.modalities if ev.modality_images.get(m, 0) < n]
    if short:
        lines.append("note: " + ", ".join(f"{m} was off in {n - ev.modality_images.get(m, 0)} of {n} images" for m in short)
                     + " (missing file, flagged frame or no tokenizer in the model)")
    if paper is not None and modality_label(ev.modalities) != paper["modalities"]:
        lines.append(f"note: the paper's figures below are {paper['modalities']}; this run fed"
                     f" {modality_label(ev.modalities)}, so they are not the same setting")
    return lines


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:6.2f}"


def format_report(ev: Evaluation) -> str:
    """Per-class PA, IoU, Dice, precision and recall under both readings, and the totals,
    beside the paper's figures where it has them."""
    paper = paper_table(ev.classes)
    pname, pvals = paper if paper else (None, {})
    lines = [f"{len(ev.ids)} images" + (f"; paper: {pname}, {pvals['images']} images, {pvals['modalities']}" if paper else "")]
    lines += modality_lines(ev, pvals if paper else None)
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
    lines.append("")
    lines.append(calibration_line(ev))
    return "\n".join(lines)


def calibration_line(ev: Evaluation) -> str:
    """The confidence's ECE (15 bins, void skipped), and the raw max-softmax's where calibrated."""
    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.4f}"

    line = f"calibration: ECE {f(ev.reliability.ece())} over {ev.reliability.pixels} non-void pixels, 15 bins"
    if ev.temperature is not None:
        line += f"; temperature {ev.temperature:.4g}, raw max-softmax ECE {f(ev.reliability_raw.ece())}"
    else:
        line += " (the graph's raw max-softmax: no confidence fit in the model)"
    return line


def csv_text(ev: Evaluation) -> str:
    """One row per reading and class: PA, IoU, Dice, precision, recall in percent, and the
    number of images the figure averages; then the totals."""
    f = io.StringIO(newline="")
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
    return f.getvalue()


def write_csv(ev: Evaluation, path: Path) -> None:
    """:func:`csv_text` written atomically to ``path``."""
    _write_atomic(Path(path), csv_text(ev).encode())


def _write_atomic(path: Path, data: bytes) -> Path:
    """Write atomically (:func:`omniunet_edge.files.write_atomic`).

    Raises:
        InputError: the folder does not exist, or the write failed.
    """
    try:
        return write_atomic(path, data)
    except FileRefused as exc:
        raise InputError(one_line(f"{path} {exc.reason}")) from None


def confusion_png(ev: Evaluation, path: Path, cell: int = 44) -> Path:
    """The summed confusion matrix, each row normalised by its ground-truth pixels (so the
    diagonal is each class's PA), as a labelled PNG (or the image type of ``path``'s
    extension), written atomically."""
    return _write_atomic(Path(path), _encode(confusion_image(ev, cell), Path(path)))


def _encode(img: np.ndarray, path: Path) -> bytes:
    try:
        ok, data = cv2.imencode(path.suffix.lower(), img)
    except cv2.error:  # no encoder for the extension
        ok = False
    if not ok:
        raise InputError(f"cannot encode the confusion matrix as {path.suffix or '(no extension)'}: use .png")
    return data.tobytes()


def confusion_image(ev: Evaluation, cell: int = 44) -> np.ndarray:
    """The labelled confusion-matrix image of :func:`confusion_png`, BGR uint8."""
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
    return img


def reliability_image(ev: Evaluation, size: int = 360) -> np.ndarray:
    """The reliability diagram, BGR uint8: per confidence bin (15, void skipped) the
    accuracy of the map's confidence as given (filled bars) and of the graph's raw
    max-softmax (outlined, where the model is calibrated), against the diagonal of perfect
    calibration, with both ECEs."""
    m, top = 44, 36
    w = h = size
    img = np.full((top + h + m, m + w + 16, 3), 255, np.uint8)
    x0, y0 = m, top + h  # the plot's origin (confidence 0, accuracy 0)
    font = cv2.FONT_HERSHEY_SIMPLEX

    def pt(conf: float, acc: float) -> tuple[int, int]:
        return int(round(x0 + conf * w)), int(round(y0 - acc * h))

    cal, raw = ev.reliability.table(), ev.reliability_raw.table()
    for row in cal:
        if row["accuracy"] is not None:
            cv2.rectangle(img, pt(row["lower"], row["accuracy"]), pt(row["upper"], 0), (200, 120, 40), -1)
    if ev.temperature is not None:
        for row in raw:
            if row["accuracy"] is not None:
                cv2.rectangle(img, pt(row["lower"], row["accuracy"]), pt(row["upper"], 0), (40, 40, 200), 1)
    cv2.line(img, pt(0, 0), pt(1, 1), (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, pt(0, 1), pt(1, 0), (0, 0, 0), 1)
    for v in (0.0, 0.5, 1.0):
        cv2.putText(img, f"{v:.1f}", (pt(v, 0)[0] - 10, y0 + 16), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{v:.1f}", (6, pt(0, v)[1] + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "confidence", (x0 + w // 2 - 40, y0 + 34), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    title = f"ECE {pct(ev.reliability.ece())}"
    if ev.temperature is not None:
        title += f" (T {ev.temperature:.3g}; raw {pct(ev.reliability_raw.ece())}, outlined)"
    cv2.putText(img, title, (6, 16), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"accuracy per bin, {ev.reliability.pixels} pixels, void skipped", (6, 30), font, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
    return img


def write_outputs(ev: Evaluation, *, json_path: Path | None = None, csv_path: Path | None = None,
                  confusion_path: Path | None = None, extra: dict | None = None,
                  reliability_path: Path | None = None) -> None:
    """The JSON (``extra`` first, then :meth:`Evaluation.to_dict`), the CSV and the
    confusion PNG, each written atomically. Every file's content is made before the first
    is written, so a failure in the figures leaves no file behind.

    Raises:
        InputError: a folder is missing or a write failed.
    """
    files: list[tuple[Path, bytes]] = []
    if json_path:
        files.append((Path(json_path), (json.dumps({**(extra or {}), **ev.to_dict()}, indent=2) + "\n").encode()))
    if csv_path:
        files.append((Path(csv_path), csv_text(ev).encode()))
    if confusion_path:
        files.append((Path(confusion_path), _encode(confusion_image(ev), Path(confusion_path))))
    if reliability_path:
        files.append((Path(reliability_path), _encode(reliability_image(ev), Path(reliability_path))))
    for path, data in files:
        _write_atomic(path, data)
