"""Lower-precision graphs from the verified FP32 export: INT8 (static QDQ) and FP16.

* INT8: NNCF's post-training quantisation in QDQ format (:mod:`int8`): per-channel
  symmetric weights, uint8 activations (or symmetric int8 ones with zero points 0, which
  TensorRT requires), SmoothQuant and bias correction, calibrated on representative frames:
  the synthetic scenes, or a user's labelled frames (the INT8 frame folder,
  ``omniunet-export --int8-frames DIR``). Kept in FP32: the last convolution (the logits)
  and the bicubic head. When the fully quantised graph misses the agreement target, NNCF's
  accuracy control returns the ops that cost most labels to FP32.
* FP16: weights and arithmetic in FP16, for CUDA/TensorRT. Kept in FP32: LayerNorm, Softmax,
  the resize/argmax head; the graph's inputs and outputs stay float32.

Either graph is accepted only if its labels agree with the FP32 graph's on frames not used
for calibration (:func:`label_agreement`, printed by the export).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from omniunet_edge import contract
from omniunet_edge.errors import ExportError
from omniunet_edge.evidence import FrameEvidence, frame_evidence, thinned

from .int8 import Int8Options, Int8Report, PerFrame, search_int8
from .int8_graph import INT8_OPS, head_and_logits_nodes

__all__ = ["INT8_OPS", "MIN_AGREEMENT", "MIN_INT8_FRAMES", "Agreement", "Int8Options", "Int8Report",
           "check_int8_frames", "check_lowering", "refuse_empty_evidence", "check_min_agreement", "convert_fp16", "frame_source", "gate_frames",
           "label_agreement", "labelled_frames", "lower_precision", "quantize_int8", "synthetic_frames"]

log = logging.getLogger(__name__)

#: Minimum label agreement with the FP32 graph on held-out frames of the precisions the export
#: lowers to (the contract's :data:`omniunet_edge.contract.MIN_AGREEMENT`).
MIN_AGREEMENT = {p: contract.MIN_AGREEMENT[p] for p in ("int8", "fp16")}
#: Op types FP16 keeps in FP32.
FP16_KEEP = ["LayerNormalization", "Softmax", "ReduceMax", "ReduceSum", "ArgMax", "Exp", "Reciprocal", "Div", "Cast",
             "Resize"]

Frame = tuple[np.ndarray, np.ndarray]  # (image (1, 5, H, W), modalities (3,))


def check_min_agreement(value: float | None) -> float | None:
    """``value`` (a label-agreement target given by the user) as a float, or None: it is a
    fraction of the labels in (0, 1], 0.99 for 99 %, never a percentage.

    Raises:
        ExportError: outside (0, 1] (NaN included), or not a number; one line.
    """
    if value is None:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ExportError(f"min_agreement must be a number, a fraction in (0, 1] (0.99 for 99 %),"
                          f" got {value!r}") from None
    if not 0.0 < v <= 1.0:
        hint = f"; for {v:g} % pass {v / 100:g}" if 1.0 < v <= 100.0 else ""
        raise ExportError(f"min_agreement is a fraction of the labels in (0, 1] (0.99 for 99 %), got {v:g}{hint}")
    return v


def frame_source(model: Path, height: int, width: int):
    """A CPU Segmenter of the FP32 graph: its :meth:`~omniunet_edge.segmenter.Segmenter.prepare`
    makes network inputs exactly as the runtime does (the model's normalisation and sensors),
    on the built-in rig of this size where there is one."""
    from omniunet_edge.sample import rig_for
    from omniunet_edge.segmenter import Segmenter

    return Segmenter(model, device="cpu", calibration=rig_for((height, width)))


def synthetic_frames(seg, seeds: Iterable[int]) -> list[Frame]:
    """Network inputs of the synthetic scenes on ``seg``'s rig (random fields where the
    Segmenter has no calibration)."""
    from omniunet_edge.sample import synthetic_scene

    frames = []
    for seed in seeds:
        if seg.calibration is None:
            rng = np.random.default_rng(seed)
            frames.append((rng.random((1, 5, *seg.size), dtype=np.float32), np.ones(3, np.float32)))
            continue
        s = synthetic_scene(seg.calibration, seed=seed)
        norm = seg.prepare(s.rgb, s.depth, s.thermal)
        frames.append((norm.image, norm.modalities))
    return frames


#: The built-in scenes of the gate without ``--int8-frames``: calibration, and held out (these
#: are the frames an INT8 export records for the runtime's engines to be judged on).
SYNTHETIC_CALIBRATION_SEEDS = range(8)
SYNTHETIC_HELD_OUT_SEEDS = range(100, 104)
#: The INT8 gate needs at least this many labelled frames: calibration and held-out ones.
MIN_INT8_FRAMES = 2


def _checked_files(ds, i: str, size: tuple[int, int]):
    """(rgb, depth, thermal) of frame ``i`` of the labelled set ``ds``, each file checked
    against the model's ``size`` (registered frames: every sensor on the model grid).

    Raises:
        InputError: a file unreadable, of another size or of a dtype the runtime refuses;
            the message names the file and, for a size, the expected and the found one.
    """
    from omniunet_edge.checks import check_frame, check_rgb
    from omniunet_edge.errors import InputError

    h, w = size
    rgb, depth, thermal = ds.frames(i)  # an unreadable file is named by the reader
    for kind, arr, path in (("RGB", rgb, ds.rgb(i)), ("depth", depth, ds.depth(i)),
                            ("thermal", thermal, ds.thermal(i))):
        if arr is None:
            continue
        if arr.shape[:2] != (h, w):
            raise InputError(f"{path}: the {kind} frame is {arr.shape[0]}x{arr.shape[1]}, expected {h}x{w}"
                             " (the model's input size; registered frames; --height/--width set the export's size)")
        try:
            if kind == "RGB":
                check_rgb(arr, size)
            else:
                check_frame(kind, arr, size, floats_only=kind == "thermal")
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
    return rgb, depth, thermal


def check_int8_frames(directory: Path, height: int, width: int, what: str = "int8 frames") -> tuple[int, FrameEvidence]:
    """Check a folder of labelled frames (BASEPROD layout, the export's ``int8_frames``)
    before any export work: it exists, every frame's files are readable and of the model's
    ``height`` x ``width``, and it holds at least :data:`MIN_INT8_FRAMES`. Every file is read
    (the gate reads them again: seconds, against minutes of export). Returns the frame count
    and what the frames carry (:func:`omniunet_edge.evidence.frame_evidence`, on every other
    pixel), for the export to refuse once it knows the sensors its model reads.

    Raises:
        ExportError: one line naming the folder or the file (and for a size, expected and found).
    """
    from omniunet_edge.errors import InputError
    from omniunet_edge.frames import LabelledSet

    ds = LabelledSet(Path(directory))
    seen = []
    try:
        ids = ds.ids()
        for i in ids:
            seen.append(thinned(*_checked_files(ds, i, (height, width))))
    except InputError as exc:
        raise ExportError(f"{what}: {exc}") from None
    if len(ids) < MIN_INT8_FRAMES:
        raise ExportError(f"{what}: {directory}: need at least {MIN_INT8_FRAMES} frames (calibration and"
                          f" held-out), found {len(ids)}")
    return len(ids), frame_evidence(seen)


def refuse_empty_evidence(directory: Path | str, evidence: FrameEvidence, modalities: Sequence[str],
                          what: str = "int8 frames") -> None:
    """The gate's frames must carry information for the sensors the model reads
    (:meth:`FrameEvidence.refusal`): agreement on identical or blank frames, or on a sensor
    that never varied, is no evidence.

    Raises:
        ExportError: one line with the per-sensor counts.
    """
    why = evidence.refusal(modalities)
    if why:
        flag = "--" + what.replace(" ", "-")
        raise ExportError(f"{what}: {directory}: {why}; give frames of real, varied scenes with every sensor"
                          f" the model reads ({', '.join(modalities)}), or no {flag}"
                          + (" for the built-in scenes" if what == "int8 frames" else ""))
    log.info("%s: %s: %s", what, directory, evidence.summary())


def labelled_frames(seg, directory: Path, limit: int | None = None, what: str = "int8 frames") -> list[Frame]:
    """Network inputs from a folder in the labelled BASEPROD layout (registered frames)."""
    from omniunet_edge.errors import InputError
    from omniunet_edge.frames import LabelledSet

    ds = LabelledSet(Path(directory))
    frames = []
    try:
        for i in ds.ids()[:limit]:
            rgb, depth, thermal = _checked_files(ds, i, seg.size)
            try:
                norm = seg.prepare(rgb, depth, thermal, registered=True)
            except InputError as exc:
                raise InputError(f"frame {i} ({ds.rgb(i)}): {exc}") from None
            frames.append((norm.image, norm.modalities))
    except InputError as exc:
        raise ExportError(f"{what}: {exc}") from None
    return frames


def check_lowering(precision: str, height: int, width: int, *, int8_frames: Path | str | None = None,
                   min_agreement: float | None = None, int8_max_reverted: int | None = None,
                   int8_budget_s: float | None = None) -> tuple[float | None, FrameEvidence | None]:
    """What the export refuses before any work when it lowers to ``precision``: the agreement
    target (:func:`check_min_agreement`, returned as a float), the INT8 options
    (:class:`Int8Options`) and the frames folder (:func:`check_int8_frames`; what its frames
    carry is returned, for :func:`refuse_empty_evidence` once the model's sensors are known).

    Raises:
        ExportError: one line, as those say.
    """
    min_agreement = check_min_agreement(min_agreement)
    if precision == "int8":
        Int8Options(max_reverted=int8_max_reverted, **({} if int8_budget_s is None else {"budget_s": int8_budget_s}))
    evidence = None
    if int8_frames is not None:
        n, evidence = check_int8_frames(Path(int8_frames), height, width)
        log.info("int8 frames: %d in %s, readable and %dx%d", n, int8_frames, height, width)
    return min_agreement, evidence


@dataclass(frozen=True)
class Agreement(PerFrame):
    per_frame: tuple[float, ...]
    #: What the INT8 lowering did (method, search, kept nodes, latencies); None for FP16.
    int8: Int8Report | None = field(default=None, compare=False)


def label_agreement(reference: Path, candidate: Path, frames: Sequence[Frame]) -> Agreement:
    """Fraction of equal labels between two graphs, per frame, under the CPU provider."""
    from .measure import session

    a, b = session(reference), session(candidate)
    out = []
    for image, mods in frames:
        feeds = {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: mods}
        la = a.run([contract.OUTPUT_LABELS], feeds)[0]
        lb = b.run([contract.OUTPUT_LABELS], feeds)[0]
        out.append(float(np.mean(la == lb)))
    return Agreement(tuple(out))


_head_and_logits_nodes = head_and_logits_nodes


def quantize_int8(fp32_path: Path, out_path: Path, calibration: Sequence[Frame], symmetric: bool = False) -> Path:
    """INT8 QDQ of an FP32 export, every op NNCF quantises quantised (no search, no gate),
    calibrated on ``calibration``; it is measured against FP32 on the calibration frames only
    because :func:`int8.search_int8` needs held-out ones to report on."""
    if not calibration:
        raise ExportError("INT8 needs calibration frames")
    search_int8(Path(fp32_path), Path(out_path), calibration, calibration, 0.0,
                Int8Options(search=False, symmetric=symmetric, measure_latency=False))
    return Path(out_path)


def convert_fp16(fp32_path: Path, out_path: Path) -> Path:
    """FP16 weights and arithmetic, float32 I/O; LayerNorm, Softmax and the head in FP32."""
    from onnxruntime.transformers import float16

    model = onnx.load(str(fp32_path))
    keep = _head_and_logits_nodes(model)
    half = float16.convert_float_to_float16(model, keep_io_types=True, op_block_list=FP16_KEEP, node_block_list=keep)
    onnx.save(half, str(out_path))
    return out_path


def gate_frames(fp32_path: Path, height: int, width: int,
                int8_frames: Path | None = None) -> tuple[list[Frame], list[Frame]]:
    """(calibration, held-out) frames of the gate: the user's labelled frames (``int8_frames``,
    a folder; the last quarter, at least one, held out), else eight synthetic scenes and four
    others held out."""
    seg = frame_source(fp32_path, height, width)
    if int8_frames is not None:
        frames = labelled_frames(seg, int8_frames)
        if len(frames) < MIN_INT8_FRAMES:
            raise ExportError(f"int8 frames: {int8_frames}: need at least {MIN_INT8_FRAMES} frames (calibration and"
                              f" held-out), found {len(frames)}")
        n_held = max(1, len(frames) // 4)
        return frames[:-n_held], frames[-n_held:]
    return synthetic_frames(seg, SYNTHETIC_CALIBRATION_SEEDS), synthetic_frames(seg, SYNTHETIC_HELD_OUT_SEEDS)


def lower_precision(fp32_path: Path, out_path: Path, precision: str, *, height: int, width: int,
                    int8_frames: Path | None = None, int8_symmetric: bool = False,
                    min_agreement: float | None = None, int8_search: bool = True,
                    int8_max_reverted: int | None = None, int8_budget_s: float | None = None) -> Agreement:
    """Write the ``precision`` ("int8" or "fp16") graph of a verified FP32 export and return
    its label agreement with the FP32 graph on held-out frames (for INT8 with the search's
    report, :attr:`Agreement.int8`).

    Calibration frames: :func:`gate_frames`.

    INT8 options (see :mod:`int8`): ``int8_search``: NNCF's accuracy control returns the
    most costly ops to FP32 until the target holds; ``int8_max_reverted``: at most that many;
    ``int8_budget_s``: seconds the lowering may take before the search stops with the best graph
    so far (default :data:`int8.DEFAULT_BUDGET_S`; ``inf``: none). The INT8 file is written only
    where it meets the target.

    Raises:
        ExportError: ``min_agreement`` outside (0, 1] (:func:`check_min_agreement`), too few
            frames, or agreement below ``min_agreement`` (default
            :data:`MIN_AGREEMENT`, the targets for the published architecture); for INT8 the
            one-line message names the quantiser, the kernels it was measured on, the search
            and the best agreement.
    """
    if precision not in MIN_AGREEMENT:
        raise ExportError(f"precision must be fp32, int8 or fp16, got {precision!r}")
    min_agreement = check_min_agreement(min_agreement)
    need = MIN_AGREEMENT[precision] if min_agreement is None else min_agreement
    budget = {} if int8_budget_s is None else {"budget_s": int8_budget_s}
    options = Int8Options(search=int8_search, symmetric=int8_symmetric, max_reverted=int8_max_reverted,
                          **budget) if precision == "int8" else None
    calib, held = gate_frames(fp32_path, height, width, int8_frames)
    report = None
    if precision == "int8":
        report = search_int8(Path(fp32_path), Path(out_path), calib, held, need, options)
        assert report.final is not None
        agreement = Agreement(report.final.per_frame, int8=report)
    else:
        convert_fp16(fp32_path, out_path)
        agreement = label_agreement(fp32_path, out_path, held)
    log.info("%s label agreement with FP32 on %d held-out frames: mean %.4f, worst %.4f",
             precision, len(held), agreement.mean, agreement.worst)
    if agreement.mean < need:
        if report is not None:
            raise ExportError(report.refusal())
        raise ExportError(f"{precision} graph agrees with FP32 on {100 * agreement.mean:.2f} % of labels"
                          f" (held-out frames); at least {100 * need:.1f} % is required")
    return agreement
