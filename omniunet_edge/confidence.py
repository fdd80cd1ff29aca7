"""Calibrated confidence, unknown pixels and frames unlike the calibration set, from the
network's logits (and a few statistics of its input), numpy only.

The graph's ``confidence`` is the raw max-softmax of the bicubically resized logits: on a
trained network it is over- or under-confident. ``omniunet-eval --fit-confidence``
(:mod:`omniunet_edge.eval.calibrate`) fits, on a labelled set, the three things this module
applies to every frame of a model that carries the fit (:class:`~omniunet_edge.contract.ConfidenceFit`
in its metadata):

* **temperature** T (temperature scaling, Guo et al. 2017, one T dividing the logits): the
  T minimising the log loss of the calibrated confidence as the probability that the
  pixel's label is right (void pixels skipped), found by a golden-section search on log T
  over :data:`~omniunet_edge.contract.TEMPERATURE_RANGE`. Why that loss and not the
  classes' NLL: on the second checkpoint of docs/confidence.md the NLL-minimising T (2.62)
  made the confidence under-confident (held-out ECE 0.051); this one (1.67) gave 0.027. The calibrated probabilities of a pixel
  are softmax(logits / T) on the logits' grid (stride 4), each class bilinearly resized to
  the map's size (OpenCV's INTER_LINEAR, half-pixel centres); the calibrated confidence is
  that probability of the pixel's label. The labels stay the graph's (T changes no argmax).
  Why not max-softmax on the grid, resized: on the checkpoints measured, the pixels the
  grid cannot resolve (class boundaries) were wrong at confidence 0.99 and the fit on the
  grid left a full-resolution ECE of 0.068; the label's resized probability is about 0.5
  there.
* **unknown_below**: the rule is "a pixel is unknown where, on the calibration set, pixels
  of its calibrated confidence were right less often than :data:`UNKNOWN_ACCURACY` (half the
  time)": the calibrated confidences are binned :data:`UNKNOWN_BIN` wide; the threshold is
  the upper edge of the highest bin holding at least :data:`UNKNOWN_MIN_PIXELS` pixels whose
  accuracy is below :data:`UNKNOWN_ACCURACY` (0 where no bin is), so every pixel at or above
  it sat in bins that were right at least half the time. ``Segmentation.unknown`` is
  ``confidence < unknown_below``; the cost map gives those pixels ``UNKNOWN_COST``.
* **out of distribution**: one vector of per-frame statistics
  (:func:`~omniunet_edge.contract.ood_feature_names`): of the input, the RGB mean and
  sharpness (mean absolute Laplacian of the grey image), the fraction of interior depth
  holes (missing depth below valid depth in its column: the sky's missing depth is not a
  hole) and the registered thermal's mean and spread in Celsius (before min-max, which
  hides an offset); of the logits (divided by T), the mean energy -T logsumexp(z / T), the
  mean calibrated confidence, the mean max logit and each class's logit mean and spread
  over the frame. ``ood_score`` is the largest absolute z-score of that vector against the
  calibration frames' mean and std (std floored at :data:`OOD_STD_FLOOR`; a statistic of a
  sensor that is off in the frame is left out). The threshold is the largest
  leave-one-out score of the calibration frames (each against the others): a frame is
  ``out_of_distribution`` when its score is above every calibration frame's. Why input
  statistics too: on the checkpoints measured (docs/confidence.md) the logit statistics
  alone missed a blurred RGB frame, a +30 K thermal offset and depth holes (AUROC 0.6-0.7):
  the network's output barely moves on them, so only the input shows them.

A model without a fit keeps the graph's confidence; its ``ood_score`` is the same vector
with T = 1 but with nothing to compare against it is None, and no pixel is unknown unless
the caller gives ``unknown_below``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from .contract import TEMPERATURE_RANGE, ConfidenceFit, ood_feature_names

#: Bins of the expected calibration error (ECE) and of the reliability diagram, over [0, 1].
ECE_BINS = 15
#: The unknown rule (module docstring): bin width, the accuracy below which a bin is
#: unknown, and the fewest pixels a bin needs to count.
UNKNOWN_BIN = 0.05
UNKNOWN_ACCURACY = 0.5
UNKNOWN_MIN_PIXELS = 50
#: The smallest std a statistic's z-score divides by (a statistic nearly constant over the
#: calibration frames would otherwise make any change infinitely far).
OOD_STD_FLOOR = 0.005
#: Golden-section iterations of the temperature search (the bracket shrinks 0.618x each).
_GOLDEN_ITERATIONS = 60


def _logsumexp(z: NDArray, axis: int = 0) -> NDArray:
    m = z.max(axis=axis, keepdims=True)
    return (m + np.log(np.exp(z - m).sum(axis=axis, keepdims=True))).squeeze(axis)


def grid_confidence(logits: NDArray, temperature: float) -> NDArray[np.float64]:
    """(h, w) max softmax(logits / T) of (C, h, w) logits: 1 / sum exp((z - z_max) / T)."""
    z = np.asarray(logits, np.float64) / temperature
    return 1.0 / np.exp(z - z.max(axis=0, keepdims=True)).sum(axis=0)


def softmax(logits: NDArray, temperature: float, axis: int = 0) -> NDArray[np.float64]:
    """softmax(logits / T) along ``axis``."""
    z = np.asarray(logits, np.float64) / temperature
    e = np.exp(z - z.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def calibrated_confidence(logits: NDArray, temperature: float, labels: NDArray) -> NDArray[np.float32]:
    """(H, W) float32 calibrated confidence of (H, W) ``labels``: softmax(logits / T) of
    (C, h, w) logits, each class bilinearly resized to (H, W), at the pixel's label."""
    h, w = labels.shape
    p = np.ascontiguousarray(np.moveaxis(softmax(logits, temperature).astype(np.float32), 0, -1))
    up = cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR)
    if up.ndim == 2:  # one class: OpenCV drops the axis
        up = up[..., None]
    out = np.take_along_axis(up, labels.astype(np.intp)[..., None], axis=-1)[..., 0]
    return np.clip(out, 0.0, 1.0)


def bilinear_taps(size: tuple[int, int], grid: tuple[int, int]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """For every pixel of an (H, W) map (row-major), the four flat indices into an (h, w)
    grid and their weights that OpenCV's INTER_LINEAR resize of the grid gives it:
    ((H*W, 4) indices, (H*W, 4) weights)."""
    def axis(n_out: int, n_in: int):
        s = np.maximum((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = np.minimum(np.floor(s).astype(np.intp), n_in - 1)
        return i0, np.minimum(i0 + 1, n_in - 1), s - i0

    (r0, r1, fy), (c0, c1, fx) = axis(size[0], grid[0]), axis(size[1], grid[1])
    rr, cc = np.meshgrid(np.arange(size[0]), np.arange(size[1]), indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    w = grid[1]
    idx = np.stack([r0[rr] * w + c0[cc], r0[rr] * w + c1[cc], r1[rr] * w + c0[cc], r1[rr] * w + c1[cc]], axis=1)
    wy, wx = fy[rr], fx[cc]
    weights = np.stack([(1 - wy) * (1 - wx), (1 - wy) * wx, wy * (1 - wx), wy * wx], axis=1)
    return idx, weights


def input_features(rgb: NDArray | None, depth_m: NDArray | None, thermal: NDArray | None) -> NDArray[np.float64]:
    """The input statistics of :data:`~omniunet_edge.contract.OOD_INPUT_FEATURES` of one
    frame on the model grid: (H, W, 3) RGB in [0, 255] (either channel order), depth in
    metres (NaN or <= 0: missing), thermal in Celsius; NaN for a sensor that is None."""
    out = np.full(5, np.nan)
    if rgb is not None:
        grey = np.asarray(rgb, np.float32).mean(axis=-1)
        out[0] = float(grey.mean()) / 255.0
        out[1] = float(np.abs(cv2.Laplacian(grey, cv2.CV_32F)).mean()) / 255.0
    if depth_m is not None:
        d = np.asarray(depth_m, np.float64)
        valid = np.isfinite(d) & (d > 0)
        below_valid = np.maximum.accumulate(valid, axis=0)  # a valid pixel at or above, same column
        out[2] = float(np.mean(~valid & below_valid))
    if thermal is not None:
        t = np.asarray(thermal, np.float64)
        t = t[np.isfinite(t)]
        if t.size:
            out[3], out[4] = float(t.mean()) / 50.0, float(t.std()) / 50.0
    return out


def logit_features(logits: NDArray, temperature: float) -> NDArray[np.float64]:
    """The logit statistics of one frame's (C, h, w) logits divided by T: mean energy
    -T logsumexp(z / T), mean calibrated confidence, mean max logit, then each class's mean
    and each class's std over the frame."""
    z = np.asarray(logits, np.float64)
    zt = z / temperature
    energy = -temperature * _logsumexp(zt)
    conf = 1.0 / np.exp(zt - zt.max(axis=0, keepdims=True)).sum(axis=0)
    return np.concatenate([[energy.mean(), conf.mean(), z.max(axis=0).mean()], z.mean(axis=(1, 2)),
                           z.std(axis=(1, 2))])


def frame_features(logits: NDArray, temperature: float, inputs: NDArray) -> NDArray[np.float64]:
    """The whole vector, in :func:`~omniunet_edge.contract.ood_feature_names`' order."""
    return np.concatenate([np.asarray(inputs, np.float64), logit_features(logits, temperature)])


def _z(features: NDArray, mean: NDArray, std: NDArray) -> NDArray[np.float64]:
    return np.abs(np.asarray(features, np.float64) - mean) / np.maximum(std, OOD_STD_FLOOR)


def ood_score(features: NDArray, fit: ConfidenceFit) -> float:
    """The largest absolute z-score of ``features`` against the fit's statistics (NaN
    statistics, of a sensor off in this frame, left out)."""
    z = _z(features, np.asarray(fit.ood_mean), np.asarray(fit.ood_std))
    return float(np.nanmax(z)) if np.isfinite(z).any() else 0.0


def nll(logits: NDArray, target: NDArray, temperature: float) -> float:
    """Mean negative log-likelihood of ``target`` (N,) under softmax(logits (N, C) / T)."""
    z = np.asarray(logits, np.float64) / temperature
    return float(np.mean(_logsumexp(z, axis=1) - z[np.arange(len(target)), target]))


def fit_temperature(logits: NDArray, target: NDArray) -> float:
    """The NLL-minimising temperature in :data:`~omniunet_edge.contract.TEMPERATURE_RANGE`
    for (N, C) logits and (N,) class indices (:func:`minimise_temperature` of :func:`nll`).

    Raises:
        ValueError: no sample, or shapes that do not match.
    """
    logits = np.asarray(logits, np.float64)
    target = np.asarray(target, np.int64)
    if logits.ndim != 2 or target.shape != (logits.shape[0],) or not len(target):
        raise ValueError(f"fit_temperature needs (N, C) logits and (N,) targets, N >= 1; got {logits.shape}, {target.shape}")
    return minimise_temperature(lambda t: nll(logits, target, t))


def minimise_temperature(objective) -> float:
    """The T in :data:`~omniunet_edge.contract.TEMPERATURE_RANGE` minimising ``objective(T)``:
    golden-section search on log T (an NLL is convex in 1/T, so unimodal there)."""
    a, b = math.log(TEMPERATURE_RANGE[0]), math.log(TEMPERATURE_RANGE[1])
    g = (math.sqrt(5) - 1) / 2
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = objective(math.exp(c)), objective(math.exp(d))
    for _ in range(_GOLDEN_ITERATIONS):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = objective(math.exp(c))
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = objective(math.exp(d))
    return float(min(max(math.exp((a + b) / 2), TEMPERATURE_RANGE[0]), TEMPERATURE_RANGE[1]))


class Reliability:
    """Pixel counts, summed confidence and summed correctness per confidence bin (``bins``
    equal bins over [0, 1]), accumulated frame by frame: the ECE and the reliability diagram."""

    def __init__(self, bins: int = ECE_BINS) -> None:
        self.bins = bins
        self.count = np.zeros(bins, np.int64)
        self.confidence = np.zeros(bins)
        self.correct = np.zeros(bins)

    def add(self, confidence: NDArray, correct: NDArray, counted: NDArray | None = None) -> None:
        """One frame's (H, W) confidence and correctness; ``counted`` (bool): the pixels to
        count (the ground truth not void)."""
        c = np.asarray(confidence, np.float64).ravel()
        k = np.asarray(correct, bool).ravel()
        if counted is not None:
            keep = np.asarray(counted, bool).ravel()
            c, k = c[keep], k[keep]
        idx = np.clip((c * self.bins).astype(np.int64), 0, self.bins - 1)
        self.count += np.bincount(idx, minlength=self.bins)
        self.confidence += np.bincount(idx, weights=c, minlength=self.bins)
        self.correct += np.bincount(idx, weights=k.astype(np.float64), minlength=self.bins)

    @property
    def pixels(self) -> int:
        return int(self.count.sum())

    def ece(self) -> float | None:
        """sum over bins of (pixels / all) * |accuracy - mean confidence|; None with no pixel."""
        n = self.count.sum()
        if not n:
            return None
        return float(np.abs(self.correct - self.confidence).sum() / n)

    def table(self) -> list[dict]:
        """Per bin: lower and upper edge, pixels, mean confidence and accuracy (None where empty)."""
        rows = []
        for i in range(self.bins):
            n = int(self.count[i])
            rows.append({"lower": i / self.bins, "upper": (i + 1) / self.bins, "pixels": n,
                         "confidence": float(self.confidence[i] / n) if n else None,
                         "accuracy": float(self.correct[i] / n) if n else None})
        return rows


def fit_unknown_below(confidence: NDArray, correct: NDArray) -> float:
    """The threshold of the unknown rule (module docstring) from calibrated confidences and
    their correctness (1-D, void pixels already left out)."""
    c = np.asarray(confidence, np.float64).ravel()
    k = np.asarray(correct, bool).ravel()
    n_bins = int(round(1 / UNKNOWN_BIN))
    idx = np.clip((c * n_bins).astype(np.int64), 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins)
    right = np.bincount(idx, weights=k.astype(np.float64), minlength=n_bins)
    low = [i for i in range(n_bins) if count[i] >= UNKNOWN_MIN_PIXELS and right[i] / count[i] < UNKNOWN_ACCURACY]
    return float((max(low) + 1) * UNKNOWN_BIN) if low else 0.0


def fit_ood(features: NDArray) -> tuple[NDArray, NDArray, float]:
    """(mean, std, threshold) of the calibration frames' (n, F) statistics: the threshold is
    the largest leave-one-out score (each frame against the mean and std of the others).

    Raises:
        ValueError: fewer than 3 frames (a leave-one-out std needs two others).
    """
    f = np.asarray(features, np.float64)
    if f.ndim != 2 or f.shape[0] < 3:
        raise ValueError(f"the out-of-distribution fit needs at least 3 frames, got {f.shape[0] if f.ndim == 2 else 0}")
    mean = np.nanmean(f, axis=0)
    std = np.nanstd(f, axis=0)
    loo = []
    for i in range(len(f)):
        rest = np.delete(f, i, axis=0)
        z = _z(f[i], np.nanmean(rest, axis=0), np.nanstd(rest, axis=0))
        loo.append(float(np.nanmax(z)) if np.isfinite(z).any() else 0.0)
    # A statistic no calibration frame had (a sensor off throughout) is 0 +- floor.
    mean = np.where(np.isfinite(mean), mean, 0.0)
    std = np.maximum(np.where(np.isfinite(std), std, 0.0), OOD_STD_FLOOR)
    return mean, std, max(max(loo), OOD_STD_FLOOR)


def make_fit(temperature: float, unknown_below: float, features: NDArray, n_classes: int, frames: int,
             pixels: int) -> ConfidenceFit:
    """The :class:`ConfidenceFit` of a calibration (validated)."""
    mean, std, threshold = fit_ood(features)
    fit = ConfidenceFit(temperature=float(temperature), unknown_below=float(unknown_below),
                        ood_features=ood_feature_names(n_classes), ood_mean=tuple(float(v) for v in mean),
                        ood_std=tuple(float(v) for v in std), ood_threshold=float(threshold), frames=int(frames),
                        pixels=int(pixels))
    fit.validate(n_classes)
    return fit


def apply(result, logits: NDArray, fit: ConfidenceFit | None, unknown_below: float | None,
          inputs: NDArray | None) -> None:
    """Fill a usable :class:`~omniunet_edge.result.Segmentation` from its frame's (1, C, h, w)
    logits: with a fit, the calibrated ``confidence`` (the graph's kept as ``raw_confidence``),
    ``ood_score``, ``out_of_distribution`` (and its flag); ``unknown`` wherever a threshold
    is known (the caller's ``unknown_below``, else the fit's). ``inputs``: the frame's
    :func:`input_features` (None, as from ``segment_tensor``: left out of the score)."""
    from .flags import OUT_OF_DISTRIBUTION

    z = np.asarray(logits[0], np.float32)
    result.logits = z
    t = fit.temperature if fit is not None else 1.0
    result.ood_features = frame_features(z, t, np.full(5, np.nan) if inputs is None else inputs)
    if fit is not None:
        result.raw_confidence = result.confidence
        result.confidence = calibrated_confidence(z, t, result.labels)
        result.temperature = t
        result.ood_score = ood_score(result.ood_features, fit)
        result.out_of_distribution = result.ood_score > fit.ood_threshold
        if result.out_of_distribution:
            result.flags[OUT_OF_DISTRIBUTION] = 1
    threshold = unknown_below if unknown_below is not None else (fit.unknown_below if fit is not None else None)
    if threshold is not None:
        result.unknown = result.confidence < threshold


def summary(result) -> dict:
    """What a report says of one map's confidence (``omniunet-segment --json``, the replay,
    ``/diagnostics``): the temperature applied (None: raw), the unknown fraction, the
    out-of-distribution score (None: no fit) and flag. Duck-typed: a result-like object
    without them (a test's) reads as uncalibrated."""
    score = getattr(result, "ood_score", None)
    return {"temperature": getattr(result, "temperature", None),
            "unknown_fraction": round(float(getattr(result, "unknown_fraction", 0.0)), 6),
            "ood_score": None if score is None else round(score, 4),
            "out_of_distribution": bool(getattr(result, "out_of_distribution", False))}
