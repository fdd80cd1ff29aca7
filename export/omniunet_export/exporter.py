"""Checkpoint -> verified, fixed-shape, self-contained ONNX file.

The legacy TorchScript exporter turns the decoder's ``diff // 2`` into an ONNX integer
division that truncates instead of flooring, cropping the wrong side; this module uses the
dynamo exporter at a fixed input size, checks that no ``Shape`` node survived, and compares
the file under ONNX Runtime against PyTorch before it is kept.

The graph is traced from :class:`wrapper.SegmentationGraph`, which applies the fixed-size
rewrites to an export-time view of the model; the model passed in is not changed (the
verification's PyTorch baseline runs its one forward path), so nothing is undone afterwards.

Long because the export is one sequence (checks, build, trace, graph check, verification,
lowering) around one temporary file that only a whole success renames into place.
"""

from __future__ import annotations

import itertools
import logging
import os
import shutil
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch

from omniunet_edge import contract
from omniunet_edge.contract import ModelInfo, TerrainClass
from omniunet_edge.errors import ExportError
from omniunet_edge.files import within
from omniunet_edge.onnxfile import with_metadata
from omniunet_edge.sample import rig_for

from . import __version__
from .checkpoint import load_checkpoint
from .int8 import ENGINE_TARGET
from .model import OmniUnet, OmniUnetConfig
from .output_path import check_out_path
from .reference import rule_input
from .wrapper import SegmentationGraph, reference_postprocess

log = logging.getLogger(__name__)

#: Verification passes when every logit is within ATOL + RTOL * |reference| and at least
#: MIN_AGREEMENT of the labels equal PyTorch's (the contract's parity rule).
VERIFY_ATOL = contract.PARITY_ATOL
VERIFY_RTOL = contract.PARITY_RTOL
VERIFY_MIN_AGREEMENT = contract.PARITY_MIN_AGREEMENT
UNTRAINED_SEED = 0


@dataclass(frozen=True)
class Comparison:
    """ONNX Runtime against PyTorch on one input."""

    name: str
    max_abs_diff: float
    mean_abs_diff: float
    within_tolerance: bool
    label_agreement: float


@dataclass(frozen=True)
class VerifyReport:
    comparisons: tuple[Comparison, ...]

    @property
    def passed(self) -> bool:
        return all(c.within_tolerance and c.label_agreement >= VERIFY_MIN_AGREEMENT for c in self.comparisons)

    def lines(self) -> list[str]:
        out = [
            f"{c.name}: max |dlogit| {c.max_abs_diff:.3g}, mean {c.mean_abs_diff:.3g},"
            f" labels {100 * c.label_agreement:.3f}% equal"
            + ("" if c.within_tolerance and c.label_agreement >= VERIFY_MIN_AGREEMENT else "  <-- FAIL")
            for c in self.comparisons
        ]
        out.append(
            f"verification {'passed' if self.passed else 'FAILED'} (needs |dlogit| <= {VERIFY_ATOL:g} +"
            f" {VERIFY_RTOL:g}*|logit| and >= {100 * VERIFY_MIN_AGREEMENT:g}% equal labels)"
        )
        return out


def architecture_metadata(cfg: OmniUnetConfig) -> dict[str, object]:
    """The hyper-parameters that, with the classes and modalities, rebuild the network."""
    return {
        "embed_dim": cfg.embed_dim,
        "depths": list(cfg.depths),
        "num_heads": list(cfg.num_heads),
        "window_size": list(cfg.window_size),
        "mlp_ratio": cfg.mlp_ratio,
    }


def architecture_name(cfg: OmniUnetConfig) -> str:
    """``"published"``, ``"small"`` (:data:`omniunet_edge.sample.SMALL_ARCHITECTURE`) or
    ``"custom"``: which widths, depths and heads ``cfg`` has."""
    from omniunet_edge.sample import SMALL_ARCHITECTURE

    arch = architecture_metadata(cfg)
    if arch == architecture_metadata(OmniUnetConfig()):
        return "published"
    return "small" if arch == architecture_metadata(OmniUnetConfig(**SMALL_ARCHITECTURE)) else "custom"


def config_from_metadata(info: ModelInfo) -> OmniUnetConfig:
    """The :class:`OmniUnetConfig` an export was made from (published defaults where the
    metadata predates the architecture key)."""
    arch = dict(info.architecture or {})
    kwargs: dict[str, object] = {"n_classes": info.n_classes, "modalities": tuple(info.modalities)}
    for key in ("embed_dim", "mlp_ratio"):
        if key in arch:
            kwargs[key] = arch[key]
    for key in ("depths", "num_heads", "window_size"):
        if key in arch:
            kwargs[key] = tuple(int(v) for v in arch[key])  # type: ignore[union-attr]
    return OmniUnetConfig(**kwargs)  # type: ignore[arg-type]


def untrained_model(cfg: OmniUnetConfig | None = None, seed: int = UNTRAINED_SEED) -> OmniUnet:
    """The published architecture with seeded random weights (PyTorch's default init)."""
    torch.manual_seed(seed)
    return OmniUnet(cfg).eval()


def modality_subsets(present: Sequence[str]) -> list[tuple[float, float, float]]:
    """Every non-empty subset of the checkpoint's sensors, as ``modalities`` weights."""
    subsets = []
    for r in range(len(present), 0, -1):
        for combo in itertools.combinations(present, r):
            subsets.append(tuple(1.0 if m in combo else 0.0 for m in contract.MODALITIES))
    return subsets  # type: ignore[return-value]


def verify_onnx(path: str | Path, model: OmniUnet, height: int, width: int) -> VerifyReport:
    """Run the ONNX file under ONNX Runtime CPU and compare it with ``model`` in PyTorch.

    Inputs: the fixture's deterministic pattern under every modality subset the checkpoint
    has, and a seeded uniform random frame with every modality.
    """
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    pattern = rule_input(height, width)
    noise = np.random.default_rng(0).random((1, 5, height, width), dtype=np.float32)
    cases = [(f"pattern {m}", pattern, m) for m in modality_subsets(model.cfg.modalities)]
    cases.append(("random (1, 1, 1)", noise, (1.0, 1.0, 1.0)))
    comparisons = []
    for name, image, weights in cases:
        mod = np.asarray(weights, dtype=np.float32)
        logits, labels, _ = sess.run(
            list(contract.OUTPUT_NAMES), {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: mod}
        )
        with torch.no_grad():
            ref = model(torch.from_numpy(image), torch.from_numpy(mod))
            ref_labels = reference_postprocess(ref, height, width).numpy()
        ref = ref.numpy()
        diff = np.abs(logits - ref)
        comparisons.append(
            Comparison(
                name=name,
                max_abs_diff=float(diff.max()),
                mean_abs_diff=float(diff.mean()),
                within_tolerance=bool(np.all(diff <= VERIFY_ATOL + VERIFY_RTOL * np.abs(ref))),
                label_agreement=float(np.mean(labels[0] == ref_labels)),
            )
        )
    return VerifyReport(tuple(comparisons))


def check_graph(proto: onnx.ModelProto, height: int, width: int, n_classes: int) -> None:
    """The contract's static-shape promises: exact I/O signature, no ``Shape`` node."""
    shape_ops = sorted({n.op_type for n in proto.graph.node if n.op_type in ("Shape", "Size")})
    if shape_ops:
        raise ExportError(f"exported graph still computes shapes at run time ({', '.join(shape_ops)} nodes)")
    expected = contract.io_signature(height, width, n_classes)
    found = {}
    for v in itertools.chain(proto.graph.input, proto.graph.output):
        tt = v.type.tensor_type
        dtype = onnx.helper.tensor_dtype_to_np_dtype(tt.elem_type).name
        found[v.name] = (dtype, tuple(d.dim_value if d.HasField("dim_value") else d.dim_param for d in tt.shape.dim))
    if found != expected:
        raise ExportError(f"exported signature {found} differs from the contract {expected}")


def _resolve_classes(classes: str | Path | Sequence[TerrainClass] | None, n_classes: int) -> tuple[TerrainClass, ...]:
    if classes is None:
        table = contract.BASEPROD_CLASSES
    elif isinstance(classes, (str, Path)):
        try:
            table = contract.parse_class_file(classes)
        except (OSError, ValueError) as exc:
            raise ExportError(f"cannot read class file: {exc}") from None
    else:
        table = tuple(classes)
    if len(table) != n_classes:
        raise ExportError(
            f"the checkpoint has {n_classes} classes but the class table has {len(table)};"
            " pass a matching --classes file"
        )
    return table


def export_onnx(
    checkpoint: str | Path | Mapping[str, object] | None,
    out_path: str | Path,
    *,
    height: int = contract.DEFAULT_HEIGHT,
    width: int = contract.DEFAULT_WIDTH,
    classes: str | Path | Sequence[TerrainClass] | None = None,
    opset: int = contract.DEFAULT_OPSET,
    verify: bool = True,
    untrained: bool = False,
    extra_modality: str | None = None,
    untrained_config: OmniUnetConfig | None = None,
    precision: str = "fp32",
    int8_frames: str | Path | None = None,
    int8_symmetric: bool = False,
    min_agreement: float | None = None,
    calibration: str | Path | None = None,
    int8_search: bool = True,
    int8_max_reverted: int | None = None,
    int8_budget_s: float | None = None,
    keep_fp32: str | Path | None = None,
    evidence_frames: str | Path | None = None,
) -> Path:
    """Export an OmniUnet checkpoint to one self-contained, verified ONNX file.

    Args:
        checkpoint: path of a checkpoint of the published training code, or a state_dict;
            None together with ``untrained=True``.
        out_path: where the ``.onnx`` file goes. It is written atomically: a failed export
            or verification leaves no file there.
        height: the fixed input height, 720 in the published setting.
        width: the fixed input width, 900 in the published setting. Where a built-in rig
            (MaRTA, or the small test rig) crops frames to ``height`` x ``width``, its
            registration crop is recorded in the metadata and the runtime refuses a
            calibration with another crop; at other sizes no crop is recorded.
        classes: class table; a path in the published ``index name r g b [cost]`` format,
            a sequence of :class:`TerrainClass`, or None for BASEPROD.
        opset: ONNX opset of the graph.
        verify: compare ONNX Runtime against PyTorch and refuse a file that disagrees.
        untrained: no checkpoint: the architecture with seeded random weights, marked
            untrained in the metadata.
        extra_modality: ``"depth"`` or ``"thermal"`` for a checkpoint with one extra
            tokenizer (``max_channels=4``).
        untrained_config: architecture for ``untrained`` (default: the published one).
        precision: ``"fp32"``, ``"int8"`` (static QDQ, calibrated) or ``"fp16"``; the FP32
            graph is exported and verified first, the lower-precision one must then agree
            with it (see :mod:`precision`).
        int8_frames: folder of labelled frames (BASEPROD layout) to calibrate INT8 on and
            to measure agreement on; default the synthetic scenes. Checked before any work
            (:func:`precision.check_int8_frames`: readable, of this size, at least two), and
            refused where they carry no evidence for the model's sensors
            (:func:`precision.refuse_empty_evidence`: identical frames, a sensor that never varies).
        int8_symmetric: INT8 activations with zero point 0 (for TensorRT).
        min_agreement: label agreement the lowered graph must reach, a fraction in (0, 1]
            (0.99 for 99 %; default: 0.99 INT8, 0.995 FP16); checked before any work.
        calibration: deprecated alias of ``int8_frames`` (DeprecationWarning); removed in
            the next release.
        int8_search: when the fully quantised graph misses ``min_agreement``, NNCF's accuracy
            control returns the ops that cost most labels to FP32 (on by default; see :mod:`int8`).
        int8_max_reverted: at most this many ops back in FP32 (default: half the quantised ones).
        int8_budget_s: seconds the INT8 lowering may take (calibration and search) before the
            search stops with the best graph so far, which the gate then takes or refuses
            (default :data:`int8.DEFAULT_BUDGET_S`; ``inf``: no budget).
        keep_fp32: with a reduced ``precision``, also write the verified FP32 graph here (the
            reference ``omniunet-check --reference`` needs), as soon as it is verified: kept
            even where the lowered graph is then refused. Checked like ``out_path``, and must
            be another file.
        evidence_frames: folder of frames (the labelled BASEPROD layout; ``int8_frames`` where
            not given) to record beside the model (:mod:`omniunet_edge.recorded`: up to four
            network inputs and the verified FP32 graph's labels on them, named in the
            metadata), on which ``device="auto"`` judges reduced precisions and other engines
            at load. Checked as ``int8_frames`` is, before any work. Without it (and without
            ``int8_frames``) nothing is recorded, and the runtime stays at f32.

    Raises:
        CheckpointError: the checkpoint cannot be loaded.
        ExportError: an output that cannot be written or would overwrite an input
            (:func:`check_out_path`), a ``min_agreement`` outside (0, 1], INT8 options or
            ``int8_frames`` that cannot be used (all refused before any work), or export,
            graph check or verification failed.
    """
    if calibration is not None:
        warnings.warn("export_onnx(calibration=...) is deprecated; use int8_frames=...", DeprecationWarning,
                      stacklevel=2)
        if int8_frames is not None:
            raise TypeError("export_onnx: give int8_frames or its deprecated alias calibration, not both")
        int8_frames = calibration
    if height < 1 or width < 1:
        raise ExportError(f"input size must be positive, got {height}x{width}")
    if precision not in contract.PRECISIONS:
        raise ExportError(f"precision must be one of {contract.PRECISIONS}, got {precision!r}")
    check_out_path(out_path, checkpoint if isinstance(checkpoint, (str, Path)) else None, int8_frames)
    if keep_fp32 is not None:
        if precision == "fp32":
            raise ExportError("keep_fp32 is for a reduced precision (the FP32 export is the output itself)")
        check_out_path(keep_fp32, checkpoint if isinstance(checkpoint, (str, Path)) else None, int8_frames)
        if within(keep_fp32, out_path):
            raise ExportError(f"the FP32 copy {keep_fp32} is the output itself: name another file")
    if precision != "fp32":  # refused now, not after minutes of export
        from .precision import check_lowering

        min_agreement, evidence = check_lowering(precision, height, width, int8_frames=int8_frames,
                                                 min_agreement=min_agreement, int8_max_reverted=int8_max_reverted,
                                                 int8_budget_s=int8_budget_s)
    if untrained:
        if checkpoint is not None:
            raise ExportError("give either a checkpoint or untrained=True, not both")
        model, sha = untrained_model(untrained_config), None
    else:
        if checkpoint is None:
            raise ExportError("no checkpoint given (use untrained=True for random weights)")
        loaded = load_checkpoint(checkpoint, extra_modality=extra_modality)
        model, sha = loaded.model, loaded.sha256
    cfg = model.cfg
    if precision != "fp32" and evidence is not None:  # seconds in, before the export's minutes
        from .precision import refuse_empty_evidence

        refuse_empty_evidence(int8_frames, evidence, cfg.modalities)
    # the frames to record: --evidence-frames, else a lowering's own --int8-frames (an FP32 export
    # never reads --int8-frames)
    record_dir = evidence_frames if evidence_frames is not None else (int8_frames if precision != "fp32" else None)
    if evidence_frames is not None:
        from .precision import check_int8_frames, refuse_empty_evidence

        _, ev = check_int8_frames(Path(evidence_frames), height, width, what="evidence frames")
        refuse_empty_evidence(evidence_frames, ev, cfg.modalities, what="evidence frames")
    info = ModelInfo(
        contract_version=contract.CONTRACT_VERSION,
        height=height,
        width=width,
        classes=_resolve_classes(classes, cfg.n_classes),
        modalities=cfg.modalities,
        untrained=untrained,
        checkpoint_sha256=sha,
        exporter=f"omniunet-export {__version__} (torch {torch.__version__}, onnx {onnx.__version__})",
        opset=opset,
        architecture=architecture_metadata(cfg),
        crop=rig.crop if (rig := rig_for((height, width))) is not None else None,
    )

    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    t0 = time.perf_counter()
    log.info("exporting the %dx%d graph (opset %d; about a minute for the published architecture on 2 cores)",
             height, width, opset)
    try:
        proto = _export_proto(model, height, width, opset)
        check_graph(proto, height, width, cfg.n_classes)
        proto.producer_name = contract.PRODUCER_NAME
        proto.producer_version = __version__
        onnx.helper.set_model_props(proto, info.to_metadata())
        onnx.save(proto, tmp, save_as_external_data=False)
        del proto
        onnx.checker.check_model(str(tmp), full_check=True)
        log.info("exported %dx%d in %.1f s: %.1f MB", height, width, time.perf_counter() - t0, tmp.stat().st_size / 1e6)
        if verify:
            log.info("verifying: ONNX Runtime against PyTorch on every modality subset and a random frame")
            report = verify_onnx(tmp, model, height, width)
            for line in report.lines():
                log.info("verify: %s", line)
            if not report.passed:
                raise ExportError("ONNX Runtime disagrees with PyTorch:\n  " + "\n  ".join(report.lines()))
        recorded = None
        if record_dir is not None or precision == "int8":
            recorded, info = _record(tmp, out, info, None if record_dir is None else Path(record_dir), height, width,
                                     "evidence frames" if evidence_frames is not None else "int8 frames")
        if keep_fp32 is not None:
            _keep_copy(tmp, Path(keep_fp32))
        if precision != "fp32":
            log.info("lowering to %s and checking label agreement with FP32", precision)
            _lower(tmp, info, precision, height, width, int8_frames, int8_symmetric, min_agreement,
                   int8_search, int8_max_reverted, int8_budget_s)
        os.replace(tmp, out)
        if recorded is not None:
            from omniunet_edge import recorded as recorded_frames

            log.info("recorded %d frames beside the model: %s", info.evidence["frames"],
                     recorded_frames.write(out, recorded))
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _record(tmp: Path, out: Path, info: ModelInfo, directory: Path | None, height: int, width: int,
            what: str) -> tuple[bytes, ModelInfo]:
    """The recorded frames of ``directory`` for the verified FP32 graph at ``tmp`` (to be
    written beside ``out``): their bytes, and ``info`` with the ``evidence`` that names them,
    stamped into ``tmp``. The held-out frames of the INT8 gate (the folder's last quarter)
    come first. Without a folder (an INT8 export on the built-in scenes), the gate's held-out
    scenes: the runtime then judges an engine's INT8 kernels on the frames the export's gate
    judged ONNX Runtime's on."""
    from dataclasses import replace

    from omniunet_edge import recorded

    from .measure import feeds, session
    from .precision import SYNTHETIC_HELD_OUT_SEEDS, frame_source, labelled_frames, synthetic_frames

    seg = frame_source(tmp, height, width)
    if directory is None:
        frames = synthetic_frames(seg, SYNTHETIC_HELD_OUT_SEEDS)
        source = "the INT8 gate's held-out built-in scenes"
    else:
        frames = labelled_frames(seg, directory, what=what)
        n_held = max(1, len(frames) // 4)
        frames = frames[-n_held:] + frames[:-n_held]
        source = f"{what} {directory}"
    sess = session(tmp)
    data, ev = recorded.encode(out, frames, lambda img, mod: sess.run([contract.OUTPUT_LABELS], feeds((img, mod)))[0],
                               source)
    del sess
    info = replace(info, evidence=ev)
    # one metadata entry more: appended to the verified file's bytes (onnxfile.with_metadata),
    # not a second parse and save of the whole graph
    stamped = tmp.with_name(tmp.name + ".evidence")
    try:
        with stamped.open("wb") as f:
            with_metadata(tmp, f, {contract.KEY_EVIDENCE: info.to_metadata()[contract.KEY_EVIDENCE]})
        os.replace(stamped, tmp)
    finally:
        stamped.unlink(missing_ok=True)
    return data, info


def _keep_copy(src: Path, dst: Path) -> None:
    """``src`` copied to ``dst`` atomically (a temporary name beside it, then renamed)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    part = dst.with_name(f".{dst.name}.{os.getpid()}.partial")
    try:
        shutil.copyfile(src, part)
        os.replace(part, dst)
    finally:
        part.unlink(missing_ok=True)
    log.info("kept the verified FP32 graph as %s (the reference omniunet-check --reference needs)", dst)


def _lower(path: Path, info: ModelInfo, precision: str, height: int, width: int,
           int8_frames: str | Path | None, int8_symmetric: bool, min_agreement: float | None,
           int8_search: bool = True, int8_max_reverted: int | None = None,
           int8_budget_s: float | None = None) -> None:
    """Replace the verified FP32 file at ``path`` by its ``precision`` graph, metadata kept,
    and log what its gate measured on which kernels (a first check: the device's
    ``omniunet-check`` against the FP32 export is the verdict that counts)."""
    from .precision import lower_precision

    low = path.with_name(path.name + f".{precision}")
    try:
        agreement = lower_precision(path, low, precision, height=height, width=width,
                                    int8_frames=Path(int8_frames) if int8_frames else None,
                                    int8_symmetric=int8_symmetric, min_agreement=min_agreement,
                                    int8_search=int8_search, int8_max_reverted=int8_max_reverted,
                                    int8_budget_s=int8_budget_s)
        if agreement.int8 is not None:
            log.info("int8 gate: %.2f %% label agreement with FP32 on held-out frames, measured on %s; a first"
                     " check: run omniunet-check on the device against the FP32 export for the verdict",
                     100 * agreement.mean, agreement.int8.kernels)
        refused = agreement.int8.refused_engines if agreement.int8 is not None else ()
        if refused:
            log.warning("int8 graph agrees with FP32 on %.2f %% of labels on OpenVINO (below the contract's %.2f %%):"
                        " the file says so and the runtime will not run it on OpenVINO", 100 * agreement.int8.openvino.mean,
                        100 * ENGINE_TARGET)
        stamp_lowered(low, path, info, precision, refused_engines=refused)
    finally:
        low.unlink(missing_ok=True)


def stamp_lowered(lowered: Path, out: Path, info: ModelInfo, precision: str,
                  refused_engines: tuple[str, ...] = ()) -> None:
    """Write the lowered graph at ``lowered`` to ``out`` with the FP32 export's metadata
    ``info``, its precision set to ``precision`` (the lowering tools copy or drop it) and the
    engines its gate refused (``ModelInfo.refused_engines``)."""
    from dataclasses import replace

    proto = onnx.load(str(lowered))
    del proto.metadata_props[:]
    onnx.helper.set_model_props(proto, replace(info, precision=precision,
                                               refused_engines=tuple(refused_engines)).to_metadata())
    onnx.save(proto, str(out), save_as_external_data=False)


def _export_proto(model: OmniUnet, height: int, width: int, opset: int) -> onnx.ModelProto:
    graph = SegmentationGraph(model, height, width).eval()  # a view: ``model`` stays as it is
    image = torch.from_numpy(rule_input(height, width))
    modalities = torch.ones(len(contract.MODALITIES))
    try:
        with torch.no_grad():
            program = torch.onnx.export(
                graph,
                (image, modalities),
                input_names=list(contract.INPUT_NAMES),
                output_names=list(contract.OUTPUT_NAMES),
                opset_version=opset,
                dynamo=True,
                optimize=True,
                verbose=False,
            )
    except Exception as exc:  # the exporter raises many unrelated types
        raise ExportError(f"torch.onnx.export failed: {type(exc).__name__}: {exc}") from exc
    return program.model_proto
