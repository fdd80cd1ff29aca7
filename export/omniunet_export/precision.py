"""Lower-precision graphs from the verified FP32 export: INT8 (static QDQ) and FP16.

* INT8: static quantisation in QDQ format, per-channel symmetric weights, uint8
  activations (or symmetric int8 ones with zero points 0, which TensorRT requires),
  covering MatMul/Gemm and Conv/ConvTranspose, calibrated
  on representative frames: the synthetic scenes, or a user's labelled frames (the INT8
  frame folder, ``omniunet-export --int8-frames DIR``). Kept in FP32:
  the last convolution (the logits), the bicubic head, LayerNorm, Softmax and Gelu (never
  quantised).
* FP16: weights and arithmetic in FP16, for CUDA/TensorRT. Kept in FP32: LayerNorm, Softmax,
  the resize/argmax head; the graph's inputs and outputs stay float32.

Either graph is accepted only if its labels agree with the FP32 graph's on frames not used
for calibration (:func:`label_agreement`, printed by the export).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx

from omniunet_edge import contract
from omniunet_edge.errors import ExportError

log = logging.getLogger(__name__)

#: Minimum label agreement with the FP32 graph on held-out frames (issue targets).
MIN_AGREEMENT = {"int8": 0.99, "fp16": 0.995}
#: Op types INT8 covers; everything else stays FP32.
INT8_OPS = ["MatMul", "Gemm", "Conv", "ConvTranspose"]
#: Op types FP16 keeps in FP32.
FP16_KEEP = ["LayerNormalization", "Softmax", "ReduceMax", "ReduceSum", "ArgMax", "Exp", "Reciprocal", "Div", "Cast",
             "Resize"]

Frame = tuple[np.ndarray, np.ndarray]  # (image (1, 5, H, W), modalities (3,))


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


def labelled_frames(seg, directory: Path, limit: int | None = None) -> list[Frame]:
    """Network inputs from a folder in the labelled BASEPROD layout (registered frames)."""
    from omniunet_edge.errors import InputError
    from omniunet_edge.frames import LabelledSet

    ds = LabelledSet(Path(directory))
    h, w = seg.size
    frames = []
    try:
        for i in ds.ids()[:limit]:
            rgb, depth, thermal = ds.frames(i)
            if rgb.shape[:2] != (h, w):
                raise InputError(f"calibration image {i} is {rgb.shape[0]}x{rgb.shape[1]}, the model {h}x{w}")
            norm = seg.prepare(rgb, depth, thermal, registered=True)
            frames.append((norm.image, norm.modalities))
    except InputError as exc:
        raise ExportError(f"calibration frames: {exc}") from None
    return frames


@dataclass(frozen=True)
class Agreement:
    per_frame: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.per_frame))

    @property
    def worst(self) -> float:
        return float(np.min(self.per_frame))


def label_agreement(reference: Path, candidate: Path, frames: Sequence[Frame]) -> Agreement:
    """Fraction of equal labels between two graphs, per frame, under the CPU provider."""
    import onnxruntime as ort

    def session(p):
        so = ort.SessionOptions()
        so.log_severity_level = 3
        return ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])

    a, b = session(reference), session(candidate)
    out = []
    for image, mods in frames:
        feeds = {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: mods}
        la = a.run([contract.OUTPUT_LABELS], feeds)[0]
        lb = b.run([contract.OUTPUT_LABELS], feeds)[0]
        out.append(float(np.mean(la == lb)))
    return Agreement(tuple(out))


def _head_and_logits_nodes(model: onnx.ModelProto) -> list[str]:
    """Nodes that must stay FP32: the one producing ``logits`` (the last conv) and every
    node downstream of it (the bicubic head)."""
    graph = model.graph
    keep = set()
    logit_producers = [n for n in graph.node if contract.OUTPUT_LOGITS in n.output]
    downstream = {contract.OUTPUT_LOGITS}
    for n in graph.node:
        if any(i in downstream for i in n.input):
            downstream.update(n.output)
            keep.add(n.name)
    keep.update(n.name for n in logit_producers)
    return sorted(keep)


def quantize_int8(fp32_path: Path, out_path: Path, calibration: Sequence[Frame], symmetric: bool = False) -> Path:
    """Static INT8 QDQ of an FP32 export, calibrated (min-max) on ``calibration``.

    Weights are symmetric per-channel int8. Activations are uint8 with a zero point by
    default, the fast u8s8 path of ONNX Runtime's CPU kernels. With ``symmetric`` they are
    int8 with zero point 0, which TensorRT requires (slower on the CPU: measured 924 vs 761 ms
    a frame at 720x900 on the development machine, profiled).
    """
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    if not calibration:
        raise ExportError("INT8 needs calibration frames")

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(calibration)

        def get_next(self):
            frame = next(self._it, None)
            return None if frame is None else {contract.INPUT_IMAGE: frame[0], contract.INPUT_MODALITIES: frame[1]}

    model = onnx.load(str(fp32_path))
    exclude = _head_and_logits_nodes(model)
    del model
    quantize_static(
        str(fp32_path), str(out_path), Reader(),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=INT8_OPS,
        per_channel=True,
        activation_type=QuantType.QInt8 if symmetric else QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=exclude,
        calibrate_method=CalibrationMethod.MinMax,
        # Min-max calibration keeps only per-tensor ReduceMin/ReduceMax outputs per frame.
        extra_options={"ActivationSymmetric": symmetric, "WeightSymmetric": True},
    )
    return out_path


def convert_fp16(fp32_path: Path, out_path: Path) -> Path:
    """FP16 weights and arithmetic, float32 I/O; LayerNorm, Softmax and the head in FP32."""
    from onnxruntime.transformers import float16

    model = onnx.load(str(fp32_path))
    keep = _head_and_logits_nodes(model)
    half = float16.convert_float_to_float16(model, keep_io_types=True, op_block_list=FP16_KEEP, node_block_list=keep)
    onnx.save(half, str(out_path))
    return out_path


def lower_precision(fp32_path: Path, out_path: Path, precision: str, *, height: int, width: int,
                    int8_frames: Path | None = None, int8_symmetric: bool = False,
                    min_agreement: float | None = None) -> Agreement:
    """Write the ``precision`` ("int8" or "fp16") graph of a verified FP32 export and return
    its label agreement with the FP32 graph on held-out frames.

    Calibration frames: the user's labelled frames (``int8_frames``, a folder; the last quarter,
    at least one, is held out), else eight synthetic scenes (four others are held out).

    Raises:
        ExportError: too few frames, or agreement below ``min_agreement`` (default
            :data:`MIN_AGREEMENT`, the targets for the published architecture).
    """
    if precision not in MIN_AGREEMENT:
        raise ExportError(f"precision must be fp32, int8 or fp16, got {precision!r}")
    seg = frame_source(fp32_path, height, width)
    if int8_frames is not None:
        frames = labelled_frames(seg, int8_frames)
        if len(frames) < 2:
            raise ExportError(f"{int8_frames}: need at least 2 frames (calibration and held-out), found {len(frames)}")
        n_held = max(1, len(frames) // 4)
        calib, held = frames[:-n_held], frames[-n_held:]
    else:
        calib, held = synthetic_frames(seg, range(8)), synthetic_frames(seg, range(100, 104))
    del seg  # its session is not needed while quantising
    if precision == "int8":
        quantize_int8(fp32_path, out_path, calib, symmetric=int8_symmetric)
    else:
        convert_fp16(fp32_path, out_path)
    agreement = label_agreement(fp32_path, out_path, held)
    log.info("%s label agreement with FP32 on %d held-out frames: mean %.4f, worst %.4f",
             precision, len(held), agreement.mean, agreement.worst)
    need = MIN_AGREEMENT[precision] if min_agreement is None else min_agreement
    if agreement.mean < need:
        raise ExportError(f"{precision} graph agrees with FP32 on {100 * agreement.mean:.2f} % of labels"
                          f" (held-out frames); at least {100 * need:.1f} % is required")
    return agreement
