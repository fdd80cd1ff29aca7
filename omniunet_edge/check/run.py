"""The check itself: the model under test on the chosen provider against a CPU FP32
reference, on the same normalised inputs, with one verdict.

Polygraphy's ``polygraphy run --trt --onnxrt`` idea for this model, without Polygraphy:

1. The model under test is loaded in a :class:`~omniunet_edge.segmenter.Segmenter` on
   ``device`` (timed: the backend's build, where TensorRT builds or loads its engine, and
   where ``device="auto"`` measures the backends: its choice and figures go to the JSON's
   ``providers.auto_choice``). Its ``session.run`` (the production path, IO binding on a
   GPU) gives labels and confidence, and the same backend's
   ``run(..., outputs=["logits"])`` the logits.
2. The reference is ``reference`` (an FP32 export) or the model itself, in an ONNX
   Runtime backend on the CPU provider.
3. Inputs: the built-in sample, the synthetic scenes of the model's rig with the seeds the
   export gate holds out (:data:`SAMPLE_SEEDS`, as ``omniunet_export.precision``'s
   ``synthetic_frames``; random fields of those seeds where the model has no rig), and the
   user's frames (``frames``: the BASEPROD layout or raw rgb/, depth/, thermal/ folders,
   :class:`~omniunet_edge.replay.folder.FrameFolder`), all made by ``Segmenter.prepare``.
   Every session gets the same arrays.
4. Figures per frame (:mod:`.compare`), node assignment (:mod:`.assignment`), warm latency
   over ``iterations`` runs of the production path, memory, host (:mod:`.host`), then the
   criteria (:mod:`.verdict`).

What ran here (tests/check/): all of it on the CPU provider, on real FP32, FP16 and INT8
exports of the reduced architecture and on a graph that outputs NaN. NOT RUN HERE (no GPU):
the TensorRT and CUDA sessions, and the profiled session an onnxruntime without the
assignment API needs on them; the TensorRT fallback logic runs on fake assignment data.

Over 300 lines because the check's one loop (sessions, the same inputs to both, timing)
is read best in one place; figures, verdicts and host detection are modules beside it.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .. import contract
from ..calibration import Calibration
from ..contract import ModelInfo, sha256_file
from ..errors import InputError, ModelError, OmniUnetError, one_line
from ..evidence import FrameEvidence, frame_evidence, map_information, thinned
from ..memory import peak_rss_mb
from ..providers import CPU, TensorRTConfig, physical_cores
from . import assignment as assign
from .compare import FrameFigures, compare_frame, percentile, summarise
from .host import cpu_features, detect_host, gpu_memory_mb, paper_figure, versions
from ..onnxfile import graph_op_types, metadata
from .verdict import MIN_AGREEMENT, CheckReport, judge

log = logging.getLogger(__name__)

#: The synthetic scenes the export gate holds out (omniunet_export.precision.lower_precision:
#: ``synthetic_frames(seg, range(100, 104))``), so the sample's agreement is the gate's.
SAMPLE_SEEDS = tuple(range(100, 104))
DEFAULT_ITERATIONS = 20
Input = tuple[str, str, np.ndarray, np.ndarray]  # (source, id, image (1, 5, H, W), modalities (3,))


@dataclass(frozen=True)
class CheckOptions:
    model: Path
    device: str = "auto"
    backend: str = "auto"
    reference: Path | None = None
    frames: Path | None = None
    frames_limit: int | None = None
    iterations: int = DEFAULT_ITERATIONS
    budget_ms: float | None = None
    calibration: Path | None = None
    threads: int | None = None


# -- seams to the providers ----------------------------------------------------------------

def open_session(path: Path, providers: list[tuple[str, dict[str, str]]], *, threads: int | None = None,
                 profile_dir: Path | None = None):
    """An ``onnxruntime.InferenceSession`` that records its node assignment (and, with
    ``profile_dir``, profiles: the fallback source on an onnxruntime without the assignment
    API, given the backend's own ``provider_args``). Raises ModelError in one line where
    onnxruntime refuses the file."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads or physical_cores()
    so.log_severity_level = 3
    so.add_session_config_entry("session.record_ep_graph_assignment_info", "1")
    if profile_dir is not None:
        so.enable_profiling = True
        so.profile_file_prefix = str(profile_dir / "omniunet_check")
    try:
        return ort.InferenceSession(str(path), so, providers=providers)
    except Exception as exc:  # onnxruntime raises its own unrelated types
        raise ModelError(one_line(f"cannot load model {path}: {type(exc).__name__}: {exc}")) from None


def _run_raw(session, item: Input) -> None:
    """One run of a raw ``onnxruntime.InferenceSession`` (the profiled one) on an input."""
    try:
        session.run(None, _feeds(item[2], item[3]))
    except Exception as exc:  # onnxruntime's own types
        raise OmniUnetError(one_line(f"profiled session: inference failed: {type(exc).__name__}: {exc}")) from None


def has_assignment_api() -> bool:
    import onnxruntime as ort

    return hasattr(ort.InferenceSession, "get_provider_graph_assignment_info")


# -- inputs ---------------------------------------------------------------------------------

def rig_of(path: Path) -> Calibration | None:
    """The built-in rig of the model's size (read from its metadata), where there is one."""
    from ..sample import rig_for

    try:
        info = ModelInfo.from_metadata(metadata(path))
    except (OSError, ValueError, ModelError):
        return None  # the Segmenter says what is wrong with the file
    return rig_for((info.height, info.width))


def sample_inputs(seg) -> list[Input]:
    """The built-in sample: the synthetic scenes of :data:`SAMPLE_SEEDS` through
    ``seg.prepare`` (random fields of the same seeds where ``seg`` has no rig), the export
    gate's held-out frames."""
    from ..sample import synthetic_scene

    out = []
    for seed in SAMPLE_SEEDS:
        if seg.calibration is None:
            rng = np.random.default_rng(seed)
            out.append(("sample", f"random-{seed}", rng.random((1, 5, *seg.size), dtype=np.float32),
                        np.ones(3, np.float32)))
            continue
        s = synthetic_scene(seg.calibration, seed=seed)
        norm = seg.prepare(s.rgb, s.depth, s.thermal)
        out.append(("sample", f"synthetic-{seed}", norm.image, norm.modalities))
    return out


def folder_inputs(seg, root: Path, limit: int | None = None
                  ) -> tuple[list[Input], list[dict], bool, FrameEvidence]:
    """The user's frames: (inputs, skipped frames with their reason, registered layout?, what
    the used frames carry: :func:`omniunet_edge.evidence.frame_evidence` on every other pixel).

    Raises:
        InputError: not a folder of either layout, or no frames.
        ModelError: raw frames and no calibration for the model's size.
    """
    from ..replay.folder import FrameFolder

    folder = FrameFolder.open(root)
    inputs, skipped, seen = [], [], []
    for i in folder.ids()[:limit]:
        try:
            rgb, depth, thermal = folder.frames(i)
            norm = seg.prepare(rgb, depth, thermal, registered=folder.registered)
        except InputError as exc:
            skipped.append({"id": i, "reason": one_line(str(exc), 300)})
            continue
        inputs.append(("frames", i, norm.image, norm.modalities))
        seen.append(thinned(rgb, depth, thermal))
    return inputs, skipped, folder.registered, frame_evidence(seen)


# -- the check ------------------------------------------------------------------------------

def _feeds(image: np.ndarray, mods: np.ndarray) -> dict[str, np.ndarray]:
    return {contract.INPUT_IMAGE: image, contract.INPUT_MODALITIES: mods}


def _run(backend, names: list[str], image: np.ndarray, mods: np.ndarray, what: str) -> list[np.ndarray]:
    try:
        out = backend.run(image, mods, outputs=names)
    except OmniUnetError as exc:
        raise OmniUnetError(one_line(f"{what}: {exc}")) from None
    return [out[n] for n in names]


def _model_dict(path: Path, info: ModelInfo) -> dict:
    return {"path": str(path), "sha256": sha256_file(path), "bytes": path.stat().st_size,
            "precision": info.precision, "size": [info.height, info.width],
            "classes": [c.name for c in info.classes], "modalities": list(info.modalities),
            "untrained": info.untrained, "exporter": info.exporter, "opset": info.opset,
            "checkpoint_sha256": info.checkpoint_sha256, "contract_version": info.contract_version,
            "crop": None if info.crop is None else list(info.crop)}


def _agreement(frames: list[FrameFigures]) -> tuple[float | None, float | None]:
    a = [f.agreement for f in frames]
    return (float(np.mean(a)), float(np.min(a))) if a else (None, None)


def run_check(opts: CheckOptions, *, host_root: Path = Path("/")) -> CheckReport:
    """Run the check. Raises OmniUnetError (one line) for a file or folder that cannot be
    used; a model that runs but misbehaves gives a report whose verdict is ``not fit``."""
    from ..backends import OWN_PROCESS_FLUSH_DENORMALS
    from ..backends.onnxrt import OnnxRuntimeBackend
    from ..segmenter import Segmenter

    notes: list[str] = []
    cal = Calibration.load(opts.calibration) if opts.calibration else rig_of(Path(opts.model))
    t0 = time.perf_counter()
    seg = Segmenter(opts.model, device=opts.device, backend=opts.backend, calibration=cal, threads=opts.threads,
                    flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
    session_build_ms = (time.perf_counter() - t0) * 1e3
    info, path = seg.info, Path(seg.model_path)
    primary = seg.providers[0]

    ort_session = getattr(seg.session, "inference_session", None)  # None: not ONNX Runtime
    args = getattr(seg.session, "provider_args", None) or [(p, {}) for p in seg.providers]
    # onnxruntime < 1.24 (the Jetson's 1.20) lacks the assignment API: a profiled session with
    # the backend's own providers and options, run once, instead. That branch is NOT RUN HERE
    # (the pinned 1.32 has the API); its reader is tested on a real trace.
    profile_dir = (None if ort_session is None or has_assignment_api() or primary == CPU
                   else Path(tempfile.mkdtemp(prefix="omniunet-check-")))

    ref_path = Path(opts.reference) if opts.reference is not None else path
    if not ref_path.is_file():
        raise ModelError(f"reference model {ref_path} does not exist" if not ref_path.exists()
                         else f"reference path {ref_path} is not a regular file")
    ref = OnnxRuntimeBackend(ref_path, "cpu", threads=opts.threads)
    ref_info = ref.info
    if (ref_info.height, ref_info.width, ref_info.n_classes) != (info.height, info.width, info.n_classes):
        raise ModelError(f"reference {ref_path.name} is {ref_info.height}x{ref_info.width} with {ref_info.n_classes}"
                         f" classes; the model {info.height}x{info.width} with {info.n_classes}")
    if ref_info.precision != "fp32":
        notes.append(f"the reference is {ref_info.precision}, not FP32: the thresholds assume an FP32 reference")
    if ref_info.modalities != info.modalities or ref_info.normalisation != info.normalisation:
        notes.append("the reference has other sensors or normalisation metadata; it gets the model's inputs")

    inputs = sample_inputs(seg)
    skipped: list[dict] = []
    registered = False
    evidence = None
    if opts.frames is not None:
        user, skipped, registered, evidence = folder_inputs(seg, Path(opts.frames), opts.frames_limit)
        inputs += user

    names = [c.name for c in info.classes]
    frames: list[FrameFigures] = []
    first_run_ms = None
    # What the model's maps carry, over every frame (the trained criterion): labels and confidence.
    label_counts = np.zeros(info.n_classes, np.int64)
    conf_sum = conf_sq = conf_n = 0.0
    for source, fid, image, mods in inputs:
        t0 = time.perf_counter()
        labels, conf = seg.session.run(image, mods)
        ms = (time.perf_counter() - t0) * 1e3
        first_run_ms = ms if first_run_ms is None else first_run_ms
        lab = np.asarray(labels).reshape(-1)
        label_counts += np.bincount(lab[lab < info.n_classes], minlength=info.n_classes)[:info.n_classes]
        c = np.asarray(conf, np.float64).reshape(-1)
        c = c[np.isfinite(c)]
        conf_sum, conf_sq, conf_n = conf_sum + c.sum(), conf_sq + np.square(c).sum(), conf_n + c.size
        fault = seg.session.output_fault(labels, conf)
        logits = _run(seg.session, [contract.OUTPUT_LOGITS], image, mods, "model under test")[0]
        r_logits, r_labels, r_conf = _run(ref, list(contract.OUTPUT_NAMES), image, mods, "reference")
        fig = compare_frame(source, fid, info.n_classes, ref_labels=r_labels, ref_conf=r_conf, ref_logits=r_logits,
                            labels=labels, conf=conf, logits=logits)
        fig.contract_fault = fault.reason if fault is not None else None
        fig.infer_ms = ms
        frames.append(fig)

    # Node assignment: counts and nodes from the Segmenter's session (or a profiled one).
    counts = seg.node_assignment()
    detail = assign.session_assignment(ort_session) if ort_session is not None else None
    if detail is None and profile_dir is not None:
        profiled = open_session(path, args, threads=opts.threads, profile_dir=profile_dir)
        _run_raw(profiled, inputs[0])
        try:
            detail = assign.read_profile(profiled.end_profiling())
        except (OSError, ValueError) as exc:
            notes.append(f"profiling trace unreadable: {one_line(str(exc), 200)}")
    if detail is None:
        detail = assign.Assignment("unavailable", note="this onnxruntime does not say which provider ran which node"
                                   if ort_session is not None else f"{primary} runs the whole graph")
    if profile_dir is not None:
        for f in profile_dir.glob("*"):
            f.unlink(missing_ok=True)
        profile_dir.rmdir()
    try:
        graph_ops = graph_op_types(path)
    except (OSError, ValueError):
        graph_ops = {}
    fb = assign.fallback(detail, primary, graph_ops) if detail.known else None
    node_assignment = {"counts": counts, "counts_source": "ModelSession.node_assignment",
                       "detail_counts": detail.counts, "detail_source": detail.source, "note": detail.note,
                       "graph_nodes": len(graph_ops), "primary": primary,
                       "fallback": fb.to_dict() if fb is not None else None}

    # Warm latency of the production path.
    times = []
    for k in range(opts.iterations):
        _, _, image, mods = inputs[k % len(inputs)]
        t0 = time.perf_counter()
        seg.session.run(image, mods)
        times.append((time.perf_counter() - t0) * 1e3)
    host = {**detect_host(host_root), "cpu": cpu_features(host_root)}
    paper = paper_figure(host, seg.size)
    p50 = percentile(times, 50)
    if paper is not None and paper["comparable"] and p50:
        paper["speedup_p50"] = paper["paper_ms"] / p50
    timing = {"session_build_ms": session_build_ms,
              "first_run_ms": first_run_ms, "iterations": opts.iterations,
              "warm_p50_ms": p50, "warm_p99_ms": percentile(times, 99),
              "warm_mean_ms": float(np.mean(times)) if times else None, "warm_max_ms": max(times) if times else None,
              "what": "Backend.run (network only: resize and argmax are in the graph), after one pass over"
                      " the frames", "paper": paper}
    gpu_mb, gpu_note = gpu_memory_mb()
    memory = {"peak_rss_mb": peak_rss_mb(), "gpu_mb": gpu_mb, "gpu_note": gpu_note,
              "what": "this process: the model under test and the CPU reference"}

    summary = summarise(frames, names)
    conf_mean = float(conf_sum / conf_n) if conf_n else None
    conf_std = float(np.sqrt(max(conf_sq / conf_n - conf_mean ** 2, 0.0))) if conf_n else None
    summary["maps"] = {"what": "the model under test's labels and finite confidence over every frame checked",
                       "label_pixels": [int(v) for v in label_counts], "confidence_mean": conf_mean,
                       "confidence_std": conf_std,
                       "no_information": map_information(label_counts, conf_mean, conf_std)}
    mean, worst = _agreement([f for f in frames if f.source == "sample"])
    summary["gate_comparable"] = {
        "what": f"synthetic scenes {SAMPLE_SEEDS[0]}-{SAMPLE_SEEDS[-1]}, the export gate's held-out frames"
                " without --int8-frames", "frames": len(SAMPLE_SEEDS), "mean": mean, "worst": worst}
    user = [f for f in frames if f.source == "frames"]
    if registered and user:
        held = user[-max(1, len(user) // 4):]
        mean, worst = _agreement(held)
        summary["gate_comparable_frames"] = {
            "what": "the last quarter of --frames in id order, the frames the export gate holds out of"
                    " --int8-frames DIR (the same folder, no --frames-limit)", "frames": len(held),
            "ids": [f.id for f in held], "mean": mean, "worst": worst}

    trt_fp16 = TensorRTConfig().fp16
    model_dict, ref_dict = _model_dict(path, info), _model_dict(ref_path, ref_info)
    # The same bytes on the reference's own provider: agreement is 100 % by construction.
    self_reference = primary == CPU and model_dict["sha256"] == ref_dict["sha256"]
    frames_given = None if opts.frames is None else {
        "folder": str(opts.frames), "used": sum(1 for f in frames if f.source == "frames"), "skipped": len(skipped),
        "first_reason": skipped[0]["reason"] if skipped else None,
        "evidence": evidence.to_dict(), "evidence_summary": evidence.summary(),
        "no_evidence": evidence.refusal(info.modalities) if evidence.frames else None}
    criteria = judge(summary, precision=info.precision, primary=primary,
                     fallback=fb.to_dict() if fb is not None else None, fallback_known=fb is not None,
                     latency_p99_ms=timing["warm_p99_ms"], budget_ms=opts.budget_ms, trt_fp16=trt_fp16,
                     untrained=info.untrained, self_reference=self_reference, frames=frames_given,
                     no_information=summary["maps"]["no_information"],
                     engine_precision=getattr(seg.session, "precision", None) if seg.session.name == "openvino" else None)
    import onnxruntime as ort

    return CheckReport(
        model=model_dict,
        reference={**ref_dict, "same_file": opts.reference is None, "provider": CPU},
        device=opts.device,
        providers={"session": seg.providers, "backend": seg.session.name,
                   "auto_choice": seg.session.selection, "available": list(ort.get_available_providers()),
                   "options": {p: o for p, o in args} if ort_session is not None
                   else {primary: dict(seg.session.plan.properties)}, "tensorrt_fp16": trt_fp16},
        node_assignment=node_assignment, frames=frames, summary=summary, timing=timing, memory=memory,
        host=host, versions=versions(), criteria=criteria, frames_skipped=skipped, notes=notes,
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
    )


def write_report(report: CheckReport, path: Path) -> None:
    from ..cli.common import write_atomic

    write_atomic(path, report.to_json())


__all__ = ["DEFAULT_ITERATIONS", "MIN_AGREEMENT", "SAMPLE_SEEDS", "CheckOptions", "folder_inputs", "open_session",
           "run_check", "sample_inputs", "write_report"]
