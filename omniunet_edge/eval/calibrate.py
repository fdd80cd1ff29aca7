"""``omniunet-eval --fit-confidence``: the confidence fit of :mod:`omniunet_edge.confidence`
made on a labelled set, and the calibrated copy of the model that carries it.

Per frame of the set, :func:`sample` keeps what the fit needs from the Segmenter's result:
the frame's logits (float16) and input statistics, and up to :data:`FIT_PIXELS_PER_FRAME` of
its full-resolution pixels whose ground truth is not void (a seeded choice), with their
ground truth, their label and the bilinear taps into the logits' grid
(:func:`~omniunet_edge.confidence.bilinear_taps`: the runtime's calibrated confidence at
exactly those pixels). :func:`fit` then finds the temperature, the unknown threshold (both
on those pixels, at full resolution, as the map is scored) and the out-of-distribution
statistics; :func:`write_calibrated` writes the model again with the fit in its metadata
(``omniunet.confidence_fit``), every other byte of the graph unchanged: the labels are the
graph's and never change.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .. import confidence as cf
from ..contract import KEY_CONFIDENCE_FIT, ConfidenceFit, ModelInfo
from ..errors import InputError, ModelError, one_line
from ..files import FileRefused, write_atomic
from ..onnxfile import metadata, with_metadata

#: The most grid pixels of one frame the temperature fit keeps (seeded choice).
FIT_PIXELS_PER_FRAME = 4096
#: The fewest frames a fit takes (the out-of-distribution threshold is leave-one-out).
MIN_FIT_FRAMES = 3


@dataclass
class FitSamples:
    """What :func:`sample` kept of each frame."""

    taps: list[tuple[NDArray, NDArray]] = field(default_factory=list)  # (n, 4) indices, weights
    targets: list[NDArray] = field(default_factory=list)  # (n,) their ground truth
    labels: list[NDArray] = field(default_factory=list)  # (n,) the map's label there
    frame_logits: list[NDArray] = field(default_factory=list)  # (C, h, w) float16, per frame
    inputs: list[NDArray] = field(default_factory=list)  # input statistics, per frame


_TAPS: dict = {}


def _taps(size: tuple[int, int], grid: tuple[int, int]):
    if (size, grid) not in _TAPS:
        _TAPS.clear()
        _TAPS[size, grid] = cf.bilinear_taps(size, grid)
    return _TAPS[size, grid]


def sample(samples: FitSamples, gt: NDArray, result, rng: np.random.Generator) -> None:
    """Keep one frame's share of the fit (a usable map only: an unusable one has no logits)."""
    if result.logits is None:
        return
    z = result.logits
    keep = np.flatnonzero(gt.ravel() != 0)
    if len(keep) > FIT_PIXELS_PER_FRAME:
        keep = np.sort(rng.choice(keep, FIT_PIXELS_PER_FRAME, replace=False))
    idx, weights = _taps(gt.shape, z.shape[1:])
    samples.taps.append((idx[keep], weights[keep]))
    samples.targets.append(gt.ravel()[keep].astype(np.int64))
    samples.labels.append(result.labels.ravel()[keep].astype(np.int64))
    samples.frame_logits.append(z.astype(np.float16))
    samples.inputs.append(result.ood_features[:len(cf.input_features(None, None, None))].copy())


@dataclass(frozen=True)
class Fitted:
    """A fit and what it measured on its own set, on the pixels it was fitted on: the NLL and
    the ECE of the calibrated probability at T and at T = 1 (the resized probability, not the
    graph's raw max-softmax)."""

    fit: ConfidenceFit
    nll: float
    nll_uncalibrated: float
    ece: float
    ece_uncalibrated: float

    def to_dict(self) -> dict:
        f = self.fit
        return {"temperature": f.temperature, "unknown_below": f.unknown_below, "ood_threshold": f.ood_threshold,
                "frames": f.frames, "pixels": f.pixels, "nll": self.nll, "nll_uncalibrated": self.nll_uncalibrated,
                "ece_fit": self.ece, "ece_fit_t1": self.ece_uncalibrated}


def fit(samples: FitSamples, n_classes: int) -> Fitted:
    """The temperature, unknown threshold and out-of-distribution statistics of ``samples``.

    Raises:
        InputError: fewer than :data:`MIN_FIT_FRAMES` usable frames, or no pixel that is
            not void.
    """
    if len(samples.frame_logits) < MIN_FIT_FRAMES:
        raise InputError(f"--fit-confidence needs at least {MIN_FIT_FRAMES} usable frames, got"
                         f" {len(samples.frame_logits)}")
    y = np.concatenate(samples.targets) if samples.targets else np.zeros(0, np.int64)
    if not len(y):
        raise InputError("--fit-confidence: every ground-truth pixel of the set is void; nothing to fit on")
    if y.max() >= n_classes:
        raise InputError(f"--fit-confidence: a ground-truth class {int(y.max())} is not in the model's {n_classes}")
    labels = np.concatenate(samples.labels)
    flat = [z.astype(np.float64).reshape(z.shape[0], -1) for z in samples.frame_logits]

    def probability(temperature: float, of: list[NDArray]) -> NDArray:
        """The calibrated probability of class ``of`` at every sampled pixel."""
        out = []
        for z, (idx, w), c in zip(flat, samples.taps, of):
            p = cf.softmax(z, temperature)
            out.append((p[c[:, None], idx] * w).sum(axis=1))
        return np.concatenate(out)

    def nll(temperature: float) -> float:
        return float(-np.mean(np.log(np.maximum(probability(temperature, samples.targets), 1e-12))))

    correct = labels == y

    def confidence_nll(temperature: float) -> float:
        """The log loss of the confidence as the probability that the label is right."""
        c = np.clip(probability(temperature, samples.labels), 1e-12, 1 - 1e-12)
        return float(-np.mean(np.where(correct, np.log(c), np.log1p(-c))))

    t = cf.minimise_temperature(confidence_nll)
    eces = []
    for temperature in (t, 1.0):
        rel = cf.Reliability()
        rel.add(probability(temperature, samples.labels), correct)
        eces.append(rel.ece())
    unknown_below = cf.fit_unknown_below(probability(t, samples.labels), correct)
    features = np.array([cf.frame_features(fz.astype(np.float32), t, inp)
                         for fz, inp in zip(samples.frame_logits, samples.inputs)])
    fitted = cf.make_fit(t, unknown_below, features, n_classes, frames=len(samples.frame_logits), pixels=len(y))
    return Fitted(fitted, nll(t), nll(1.0), eces[0], eces[1])


def write_calibrated(model: Path, out: Path, fit: ConfidenceFit) -> Path:
    """``model`` written to ``out`` with ``fit`` in its metadata (atomically), then read back
    and validated as the runtime reads it.

    Raises:
        ModelError: ``model`` is not an OmniUnet export, or the copy does not read back.
        InputError: the write failed.
    """
    try:
        info = ModelInfo.from_metadata(metadata(model))
    except (OSError, ValueError) as exc:
        raise ModelError(one_line(f"cannot read {model}: {exc}")) from None
    replace(info, confidence_fit=fit).validate()
    try:
        write_atomic(out, lambda f: with_metadata(model, f, {KEY_CONFIDENCE_FIT: fit.to_json()}))
    except FileRefused as exc:
        raise InputError(one_line(f"{out} {exc.reason}")) from None
    except (OSError, ValueError) as exc:
        raise ModelError(one_line(f"cannot copy {model}: {exc}")) from None
    back = ModelInfo.from_metadata(metadata(out))
    if back.confidence_fit != fit:
        raise ModelError(f"{out} does not read back with the fit written into it")
    return out
