"""The paper's segmentation metrics on a labelled set, and the runner behind ``omniunet-eval``
(its report and files are :mod:`.report`'s).

Metrics (pipeline.md, "Metrics of the paper"), per image and per class c:

* ``PA_c = TP / (TP + FN)``: pixel accuracy of class c, i.e. its recall;
* ``IoU_c = TP / (TP + FP + FN)``, ``Dice_c = 2 TP / (2 TP + FP + FN)``;
* ``precision_c = TP / (TP + FP)``, ``recall_c = TP / (TP + FN)``.

A class with TP = FP = FN = 0 in an image is left out of that image (it does not occur
there). A ratio whose denominator is 0 is left out too: PA and recall where the image has
no ground-truth pixel of c, precision where nothing was predicted as c. The per-class
figure over a set is the mean over the images where it is defined. Mean PA and mean IoU
are the means of those per-class figures. Total PA is each image's correct / counted
pixels, averaged over the images; the pixel-pooled figure is given too.

Two readings are computed, because the paper's table and the published evaluation script
differ:

* ``void_excluded`` (the published script's ``remove_background``): pixels whose ground
  truth is void (class 0) are not counted, and class 0 has no figures;
* ``void_included`` (the paper table's arithmetic: its mean PA 46.59 is the mean of all
  eight per-class PAs, void among them): every pixel and every class counts.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..confidence import Reliability
from ..contract import TerrainClass
from ..errors import InputError
from ..frames import LabelledSet, read_mask

READINGS = ("void_excluded", "void_included")
METRICS = ("pa", "iou", "dice", "precision", "recall")


def confusion(gt: NDArray, pred: NDArray, n_classes: int) -> NDArray[np.int64]:
    """(C, C) pixel counts, rows ground truth, columns prediction."""
    if gt.shape != pred.shape:
        raise InputError(f"mask {gt.shape} and prediction {pred.shape} differ in shape")
    idx = gt.astype(np.int64).ravel() * n_classes + pred.astype(np.int64).ravel()
    return np.bincount(idx, minlength=n_classes * n_classes).reshape(n_classes, n_classes)


def image_metrics(conf: NDArray[np.int64], reading: str) -> dict:
    """One image's figures from its confusion matrix: per class (NaN where undefined or the
    class does not occur) and the total pixel accuracy."""
    if reading not in READINGS:
        raise ValueError(f"reading must be one of {READINGS}, got {reading!r}")
    m = conf.astype(np.float64)
    first = 1 if reading == "void_excluded" else 0
    if first:
        m = m.copy()
        m[0, :] = 0  # ground-truth void pixels are not counted
    tp = np.diag(m)
    fn = m.sum(axis=1) - tp
    fp = m.sum(axis=0) - tp
    occurs = (tp + fp + fn) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        recall = np.where(tp + fn > 0, tp / (tp + fn), np.nan)
        out = {
            "pa": recall,
            "recall": recall,
            "precision": np.where(tp + fp > 0, tp / (tp + fp), np.nan),
            "iou": np.where(occurs, tp / (tp + fp + fn), np.nan),
            "dice": np.where(occurs, 2 * tp / (2 * tp + fp + fn), np.nan),
        }
    for k in out:
        out[k] = np.where(occurs, out[k], np.nan)
        out[k][:first] = np.nan
    counted = m.sum()
    out["total_pa"] = float(tp.sum() / counted) if counted else float("nan")
    out["correct"], out["counted"] = float(tp.sum()), float(counted)
    return out


@dataclass
class Evaluation:
    """Figures over a set of images, under both readings (fractions, not percent)."""

    classes: tuple[TerrainClass, ...]
    ids: list[str] = field(default_factory=list)
    confusions: list[NDArray[np.int64]] = field(default_factory=list)
    #: The sensors fed to the model (None: not recorded).
    modalities: tuple[str, ...] | None = None
    #: Per sensor, the number of images where the network actually used it (a missing file,
    #: a flagged frame or a model without its tokenizer switches it off).
    modality_images: dict[str, int] = field(default_factory=dict)
    #: Confidence against correctness over the non-void pixels (:class:`~omniunet_edge.confidence.Reliability`):
    #: the map's confidence as the model gives it (calibrated where the model carries a fit),
    #: and the graph's raw max-softmax; the temperature applied (None: none).
    reliability: Reliability = field(default_factory=Reliability)
    reliability_raw: Reliability = field(default_factory=Reliability)
    temperature: float | None = None
    #: The fit made on this set (``--fit-confidence``), as :meth:`Fitted.to_dict`; None: none.
    confidence_fit: dict | None = None

    def add_confidence(self, gt: NDArray, result) -> None:
        """One map's confidence against its correctness, void ground truth skipped."""
        counted = gt != 0
        correct = result.labels == gt
        self.reliability.add(result.confidence, correct, counted)
        raw = result.raw_confidence if result.raw_confidence is not None else result.confidence
        self.reliability_raw.add(raw, correct, counted)
        if result.temperature is not None:
            self.temperature = result.temperature

    def calibration(self) -> dict:
        """``{ece, ece_uncalibrated, bins, ...}``: the expected calibration error (15 bins,
        void skipped) of the confidence as given and of the raw max-softmax, the bins of the
        reliability diagram, the temperature and the pixels counted."""
        return {"ece": self.reliability.ece(), "ece_uncalibrated": self.reliability_raw.ece(),
                "bins": self.reliability.table(), "bins_uncalibrated": self.reliability_raw.table(),
                "temperature": self.temperature, "pixels": self.reliability.pixels,
                **({"fit": self.confidence_fit} if self.confidence_fit is not None else {})}

    def add(self, image_id: str, gt: NDArray, pred: NDArray, used: Iterable[str] | None = None) -> None:
        self.ids.append(image_id)
        self.confusions.append(confusion(gt, pred, len(self.classes)))
        for m in used or ():
            self.modality_images[m] = self.modality_images.get(m, 0) + 1

    @property
    def total_confusion(self) -> NDArray[np.int64]:
        return np.sum(self.confusions, axis=0) if self.confusions else np.zeros((len(self.classes),) * 2, np.int64)

    def reading(self, reading: str) -> dict:
        """Per-class figures (mean over the images where defined, with the image count),
        mean PA, mean IoU, total PA (mean over images) and pooled total PA."""
        if not self.confusions:
            raise InputError("no images were evaluated")
        per_image = [image_metrics(c, reading) for c in self.confusions]
        per_class = {}
        for c in self.classes:
            if reading == "void_excluded" and c.index == 0:
                continue
            row = {}
            for k in METRICS:
                values = np.array([im[k][c.index] for im in per_image])
                defined = ~np.isnan(values)
                row[k] = float(values[defined].mean()) if defined.any() else None
            row["images"] = int(sum(~np.isnan(im["iou"][c.index]) for im in per_image))
            per_class[c.name] = row

        def mean_of(key: str) -> float | None:
            vals = [r[key] for r in per_class.values() if r[key] is not None]
            return float(np.mean(vals)) if vals else None

        totals = [im["total_pa"] for im in per_image if not np.isnan(im["total_pa"])]
        counted = sum(im["counted"] for im in per_image)
        return {
            "classes": per_class,
            "mean_pa": mean_of("pa"),
            "mean_iou": mean_of("iou"),
            "mean_dice": mean_of("dice"),
            "total_pa": float(np.mean(totals)) if totals else None,
            "total_pa_pooled": sum(im["correct"] for im in per_image) / counted if counted else None,
        }

    def to_dict(self) -> dict:
        return {
            "images": len(self.ids),
            **({"modalities": list(self.modalities),
                "modality_images": {m: self.modality_images.get(m, 0) for m in self.modalities}}
               if self.modalities is not None else {}),
            "ids": self.ids,
            "classes": [{"index": c.index, "name": c.name} for c in self.classes],
            "readings": {r: self.reading(r) for r in READINGS},
            "confusion": self.total_confusion.tolist(),
            "calibration": self.calibration(),
        }


def evaluate(
    seg,
    data: Path,
    *,
    split: Path | None = None,
    modalities: Iterable[str] = ("rgb", "depth", "thermal"),
    limit: int | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
    fit_samples=None,
) -> Evaluation:
    """Segment every image of a labelled set with ``seg`` (a Segmenter) and score it.

    Args:
        modalities: sensors to feed; a sensor left out, or whose file is missing, is
            given as absent, so the model runs on the rest (RUGD: ``("rgb",)``).
        progress: wraps the id list (a progress bar).
        fit_samples: a :class:`~omniunet_edge.eval.calibrate.FitSamples` to keep each frame's
            share of a confidence fit in (``--fit-confidence``).

        limit: the first ``limit`` images (>= 1) only.

    Raises:
        InputError: the layout, a file or a mask is wrong (the message names the id), a
            sensor of ``modalities`` has no folder in the set (``depths/``, ``thermals/``),
            or ``limit`` is below 1.
    """
    modalities = tuple(modalities)
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise InputError(f"limit must be a positive integer, got {limit!r}")
    ds = LabelledSet(Path(data))
    ids = ds.ids(split)[:limit]
    missing = ds.missing_folders(modalities)
    if missing:
        raise InputError(f"{ds.root} has no {' or '.join(missing)} folder for the modalities {','.join(modalities)};"
                         " leave the sensor out of the modalities to score without it")
    ev = Evaluation(seg.info.classes, modalities=modalities)
    rng = np.random.default_rng(0)
    for i in (progress(ids) if progress else ids):
        try:
            frames = ds.frames(i, modalities)
            gt = read_mask(ds.mask(i), seg.info.classes)
            result = seg.segment_registered(*frames)
            ev.add(i, gt, result.labels, result.modalities)
            ev.add_confidence(gt, result)
            if fit_samples is not None:
                from .calibrate import sample

                sample(fit_samples, gt, result, rng)
        except InputError as exc:
            raise InputError(f"image {i}: {exc}") from None
    return ev
