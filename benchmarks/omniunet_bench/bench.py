"""One benchmark run: the paper's protocol done right, ours and the baseline interleaved,
and the typed record that holds it (:mod:`.records`; JSON schema in ``benchmarks/README.md``).

:func:`run_benchmark` is in two steps:

- :func:`measure` starts the worker processes (ours, and the baseline, control and pipeline
  sides where asked), runs them interleaved (:func:`interleave`) and returns the raw
  :class:`Measurement`: the timed series by side and each worker's report;
- :func:`build_record` turns that into a :class:`~.records.BenchRecord`, one small function
  per part (:func:`profile_record`, :func:`model_record`, :func:`baseline_record`,
  :func:`pipeline_record`, :func:`ratios_record`, :func:`memory_record`, :func:`project`).

:func:`write_record` writes the record under ``benchmarks/results/``; its printed table is
:func:`.table.format_table` (re-exported here).
"""

from __future__ import annotations

import datetime as dt
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from omniunet_edge.calibration import Calibration
from omniunet_edge.contract import ModelInfo, sha256_file
from omniunet_edge.errors import one_line
from omniunet_edge.sample import rig_for

from . import __version__, records
from .flops import count_graph, roofline
from .host import Host, check_host
from .profiles import BenchError, Mode, Profile, load_profile, measure_cpu_mode  # noqa: F401  (load_profile: bench.load_profile)
from .records import (
    Baseline, BaselineMemory, BenchRecord, Memory, ModelRecord, OursEngine, PeerRecord, Pipeline, ProfileRecord, ProjectionRecord,
    ProjectionUnavailable, Protocol, Ratio, Ratios, Setup, Summary,
)
from .peers import PEERS, REFERENCE_PEER, peer_status
from .stats import pair_ratio
from .table import format_table  # noqa: F401  (the run's printed table; re-exported for the CLI)
from .workers import PeerRefused, Worker, start_ours, start_peer, start_torch

SCHEMA = records.SCHEMA  # defined in records; kept here too
RESULTS = Path(__file__).resolve().parent.parent / "results"
#: The sides of a run, as named in ``protocol.interleaved`` (in this order where they run).
OURS, BASELINE, CONTROL, PIPELINE = "ours", "baseline", "control", "pipeline"
BASELINE_KIND = "torch eager fp32"


@dataclass(frozen=True)
class Options:
    model: Path
    checkpoint: Path | None = None
    extra_modality: str | None = None
    #: The precision measured; None: the model's own (its metadata).
    precision: str | None = "fp32"
    iterations: int = 20
    warmup: int = 3
    baseline: str | None = None
    pipeline: bool = False
    control: bool = False
    settle_s: float = 0.2
    mode: str | None = None
    allow_mismatch: bool = False
    calibration: Path | None = None  # the rig of --pipeline's synthetic scene
    peers: tuple[str, ...] = ()  # peer engines to run beside ours (peers.PEERS)
    #: The ONNX Runtime CPU row beside ours (:data:`.peers.REFERENCE_PEER`), whose labels every
    #: agreement is measured against; the CLI turns it on for CPU profiles.
    reference_row: bool = False


@dataclass
class Measurement:
    """What the workers gave, before any statistics."""

    series: dict[str, list[float]]  # side -> timings in ms, warm-up excluded; keys in the order the sides ran
    worker_start_s: float
    session_s: float
    first_run_ms: float  # ours' first call: TensorRT builds or loads its engine here
    ours_info: dict  # ours' "info": providers, node_assignment, peak_rss_mb
    baseline_info: dict | None = None  # the baseline's "info": peak_rss_mb, gpu_peak_mb
    baseline_device: str | None = None
    pipeline_runs: list[dict] = field(default_factory=list)  # every pipeline call, warm-up included
    peers: dict[str, dict] = field(default_factory=dict)  # name -> ready, agreement, info; or skipped


def ort_device(profile: Profile) -> str:
    """Ours' device: ``"auto"`` on every profile, what a user who takes the defaults runs (on a
    CPU host the measured choice of engine and precision; the ONNX Runtime CPU provider is a
    row of its own, :data:`.peers.REFERENCE_PEER`)."""
    return "auto"


def torch_device(profile: Profile) -> str:
    if profile.kind == "cpu":
        return "cpu"
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def interleave(sides: Sequence[Callable[[], float]], iterations: int, warmup: int, settle_s: float,
               progress: Callable[[int], None] | None = None) -> list[list[float]]:
    """Run ``sides`` alternately (A B A B ...), ``warmup`` rounds first (discarded), then
    ``iterations`` timed rounds; sleeps ``settle_s`` between steps. Returns one list of
    results per side."""
    out: list[list[float]] = [[] for _ in sides]
    for i in range(warmup + iterations):
        for k, side in enumerate(sides):
            value = side()
            if i >= warmup:
                out[k].append(value)
            if settle_s:
                time.sleep(settle_s)
        if progress is not None:
            progress(i)
    return out


def run_benchmark(profile: Profile, host: Host, opts: Options, argv: Sequence[str],
                  progress: Callable[[int], None] | None = None) -> BenchRecord:
    """Measure and return the record. Raises :class:`BenchError` for a bad request."""
    on_own_hardware = check_host(profile, host, opts.allow_mismatch)
    info = _model_info(opts.model)
    if opts.precision is None:  # the model's own
        opts = replace(opts, precision=info.precision)
    if info.precision != opts.precision:
        raise BenchError(
            f"--precision {opts.precision}: {opts.model.name} is an {info.precision} model (it offers"
            f" {info.precision} only); leave --precision out, or export the model at {opts.precision}"
        )
    rig = pipeline_rig(opts, (info.height, info.width)) if opts.pipeline else None
    mode = measure_cpu_mode() if profile.kind == "cpu" else profile.mode(opts.mode)
    m = measure(profile, opts, progress, rig)
    return build_record(profile, mode, host, on_own_hardware, info, opts, argv, m)


def pipeline_rig(opts: Options, size: tuple[int, int]) -> Calibration:
    """The rig whose synthetic scene ``--pipeline`` runs: ``--calibration``, else the
    built-in one of the model's size.

    Raises:
        BenchError: no rig for this size, or one of another size.
    """
    rig = Calibration.load(opts.calibration) if opts.calibration else rig_for(size)
    if rig is None:
        raise BenchError(f"--pipeline on a {size[0]}x{size[1]} model needs --calibration FILE (a rig that crops"
                         " frames to that size); the built-in rigs crop to 720x900 (MaRTA) and 72x104")
    if rig.output_size != tuple(size):
        raise BenchError(f"--calibration {opts.calibration} crops frames to {rig.output_size[0]}x{rig.output_size[1]};"
                         f" the model takes {size[0]}x{size[1]}")
    return rig


def measure(profile: Profile, opts: Options, progress: Callable[[int], None] | None = None,
            rig: Calibration | None = None) -> Measurement:
    """Start the workers, run their sides interleaved, collect their reports, stop them."""
    workers: list[Worker] = []
    try:
        t0 = time.perf_counter()
        ours = start_ours(opts.model, ort_device(profile), opts.pipeline, rig.to_dict() if rig else None)
        workers.append(ours)
        start_s = time.perf_counter() - t0
        first_ms = ours.call("run")  # TensorRT builds or loads its engine here
        sides: dict[str, Callable[[], float]] = {OURS: lambda: ours.call("run")}
        base: Worker | None = None
        tdev = None
        if opts.baseline == "torch" or opts.control:
            tdev = torch_device(profile)
            base = start_torch(opts.model, opts.checkpoint, opts.extra_modality, tdev)
            workers.append(base)
            sides[BASELINE] = lambda: base.call("run")
            if opts.control:
                twin = start_torch(opts.model, opts.checkpoint, opts.extra_modality, tdev, name="control")
                workers.append(twin)
                sides[CONTROL] = lambda: twin.call("run")
        peers = _start_peers(opts, ours, workers, sides)
        pipe_runs: list[dict] = []
        if opts.pipeline:
            def pipeline_side() -> float:
                r = ours.call("pipeline")
                pipe_runs.append(r)
                return r["total_ms"]
            sides[PIPELINE] = pipeline_side
        timed = interleave(list(sides.values()), opts.iterations, opts.warmup, opts.settle_s, progress)
        series = dict(zip(sides, timed))
        ours_info = ours.call("info")
        base_info = base.call("info") if base is not None else None
        ours_info["label_agreement"] = _finish_peers(peers)
    finally:
        for w in workers:
            w.stop()
    return Measurement(series=series, worker_start_s=start_s, session_s=ours.ready["session_s"], first_run_ms=first_ms,
                       ours_info=ours_info, baseline_info=base_info, baseline_device=tdev, pipeline_runs=pipe_runs,
                       peers={n: {k: v for k, v in p.items() if k != "worker"} for n, p in peers.items()})


def _start_peers(opts: Options, ours: Worker, workers: list[Worker], sides: dict) -> dict[str, dict]:
    """Start each available peer on ours' input (its labels kept for the agreement); one
    entry with the reason for each peer that cannot run here."""
    out: dict[str, dict] = {}
    names = list(opts.peers)
    if opts.reference_row and REFERENCE_PEER not in names:
        names.insert(0, REFERENCE_PEER)
    if not names:
        return out
    image, modalities = ours.call("input")
    ours_labels = ours.call("labels")
    for name in names:
        status = peer_status(name)
        if not status.available:
            out[name] = {"skipped": status.reason}
            continue
        try:
            w = start_peer(opts.model, name, image, modalities)
        except PeerRefused as exc:
            out[name] = {"skipped": f"refused: {exc}"}
            continue
        workers.append(w)
        sides[name] = lambda w=w: w.call("run")
        out[name] = {"worker": w, "ready": w.ready, "ours_labels": ours_labels}
    return out


def _finish_peers(peers: dict[str, dict]) -> float | None:
    """Each peer's labels against the reference row's (ONNX Runtime CPU, where it ran; else
    ours'), its info; returns ours' agreement with the reference row (None where it did not run)."""
    ref = peers.get(REFERENCE_PEER, {})
    ref_labels = ref["worker"].call("labels") if "worker" in ref else None
    ours_labels = None
    for p in peers.values():
        if "worker" in p:
            ours_labels = p.pop("ours_labels")  # the same array in every entry: ours' labels on the input
            labels = p["worker"].call("labels")
            p["agreement"] = float(np.mean(labels == (ours_labels if ref_labels is None else ref_labels)))
            p["info"] = p["worker"].call("info")
    return None if ref_labels is None else float(np.mean(ours_labels == ref_labels))


def build_record(profile: Profile, mode: Mode, host: Host, on_profile_hardware: bool, info: ModelInfo,
                 opts: Options, argv: Sequence[str], m: Measurement) -> BenchRecord:
    """The record of a measurement."""
    ours = Summary.of(m.series[OURS])
    baseline = baseline_record(m)
    return BenchRecord(
        created=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        command=("omniunet-bench", *argv),
        versions=_versions(),
        host=host,
        on_profile_hardware=on_profile_hardware,
        profile=profile_record(profile, mode, opts.precision),
        model=model_record(opts.model, info),
        providers=tuple(m.ours_info["providers"]),
        node_assignment=m.ours_info["node_assignment"],
        protocol=Protocol(iterations=opts.iterations, warmup_excluded=opts.warmup, interleaved=tuple(m.series),
                          settle_s=opts.settle_s),
        setup=Setup(ours_worker_start_s=m.worker_start_s, ours_session_s=m.session_s, ours_first_run_ms=m.first_run_ms),
        ours=ours,
        baseline=baseline,
        control=Summary.of(m.series[CONTROL]) if CONTROL in m.series else None,
        pipeline=pipeline_record(m, opts.warmup),
        ratios=ratios_record(profile, m, ours, baseline),
        memory=memory_record(m),
        projection=project(opts.model, mode, opts.precision),
        peers=peer_records(m),
        ours_engine=OursEngine(engine=m.ours_info.get("engine", "onnxruntime"),
                               precision=str(m.ours_info.get("precision", info.precision)),
                               reason=m.ours_info.get("reason"), recorded_frames=m.ours_info.get("recorded_frames"),
                               label_agreement=m.ours_info.get("label_agreement"),
                               reference=REFERENCE_PEER if REFERENCE_PEER in m.peers else None),
    )


def peer_records(m: Measurement) -> tuple[PeerRecord, ...]:
    out = []
    for name, p in m.peers.items():
        title = PEERS[name][0] if name in PEERS else name
        if "skipped" in p:
            out.append(PeerRecord(name=name, title=title, skipped=p["skipped"]))
            continue
        out.append(PeerRecord(
            name=name, title=title, version=p["ready"]["version"], precision=p["ready"]["precision"],
            compile_s=p["ready"]["compile_s"], label_agreement=p["agreement"], stats=Summary.of(m.series[name]),
            ours_over_peer_median_pair=pair_ratio(m.series[OURS], m.series[name]), peak_rss_mb=p["info"]["peak_rss_mb"],
        ))
    return tuple(out)


def profile_record(profile: Profile, mode: Mode, precision: str) -> ProfileRecord:
    return ProfileRecord(name=profile.name, title=profile.title, mode=mode.name, paper_ms=profile.paper_ms,
                         paper_note=profile.paper_note, fp32_tflops=mode.fp32_tflops,
                         peak_tflops=mode.peak_tflops(precision), memory_gbs=mode.memory_gbs,
                         sources=tuple(profile.sources))


def model_record(path: Path, info: ModelInfo) -> ModelRecord:
    return ModelRecord(path=str(path), sha256=sha256_file(path), precision=info.precision, height=info.height,
                       width=info.width, untrained=info.untrained, modalities=tuple(info.modalities))


def baseline_record(m: Measurement) -> Baseline | None:
    if BASELINE not in m.series:
        return None
    return Baseline(kind=BASELINE_KIND, device=m.baseline_device, stats=Summary.of(m.series[BASELINE]))


def pipeline_record(m: Measurement, warmup: int) -> Pipeline | None:
    """The pipeline's total and its stages (the stage timings of the warm-up calls dropped)."""
    if PIPELINE not in m.series:
        return None
    runs = m.pipeline_runs[warmup:]
    stages = {k: Summary.of([r["stages"][k] for r in runs]) for k in m.pipeline_runs[0]["stages"]}
    return Pipeline(total=Summary.of(m.series[PIPELINE]), stages=stages)


def ratios_record(profile: Profile, m: Measurement, ours: Summary, baseline: Baseline | None) -> Ratios:
    """The ratios of what was measured, in the order the JSON record has always listed them."""
    s = m.series
    r: dict[Ratio, float] = {}
    if profile.paper_ms:
        r[Ratio.OURS_MEAN_OVER_PAPER] = ours.mean_ms / profile.paper_ms
    if baseline is not None:
        r[Ratio.OURS_OVER_BASELINE] = pair_ratio(s[OURS], s[BASELINE])
        if profile.paper_ms:
            r[Ratio.BASELINE_MEAN_OVER_PAPER] = baseline.stats.mean_ms / profile.paper_ms
    if CONTROL in s:
        r[Ratio.CONTROL_OVER_BASELINE] = pair_ratio(s[CONTROL], s[BASELINE])
    if PIPELINE in s:
        r[Ratio.PIPELINE_OVER_BARE] = pair_ratio(s[PIPELINE], s[OURS])
    return Ratios(r)


def memory_record(m: Measurement) -> Memory:
    base = m.baseline_info
    return Memory(ours_peak_rss_mb=m.ours_info["peak_rss_mb"],
                  baseline=None if base is None else BaselineMemory(base["peak_rss_mb"], base["gpu_peak_mb"]))


def project(model: Path, mode: Mode, precision: str) -> ProjectionRecord:
    """The roofline projection of ``model`` at ``mode``'s peaks, or why there is none."""
    import onnx

    try:
        if not mode.has_peak(precision):
            roofline([], mode, precision)  # refuses with its reason, before a graph is read
        costs = count_graph(onnx.load(str(model)), precision)
        return roofline(costs, mode, precision)
    except ValueError as exc:
        return ProjectionUnavailable(kind="projection unavailable", reason=str(exc))
    except onnx.shape_inference.InferenceError as exc:  # a graph ONNX's shape inference refuses
        return ProjectionUnavailable(kind="projection unavailable", reason=one_line(f"InferenceError: {exc}"))


def _model_info(path: Path) -> ModelInfo:
    import onnx

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError and OSError alike
        raise BenchError(f"cannot read model {path}: {exc}") from None
    return ModelInfo.from_metadata({p.key: p.value for p in proto.metadata_props})


def _versions() -> dict:
    import onnxruntime

    import omniunet_edge

    v = {"python": platform.python_version(), "numpy": np.__version__, "onnxruntime": onnxruntime.__version__,
         "omniunet_edge": omniunet_edge.__version__, "omniunet_bench": __version__, "platform": platform.platform()}
    from importlib.metadata import PackageNotFoundError, version

    try:
        v["torch"] = version("torch")
    except PackageNotFoundError:
        v["torch"] = None
    return v


def write_record(record: BenchRecord, path: Path | None = None) -> Path:
    """Write the record's JSON (:meth:`BenchRecord.to_json`) to ``path``, by default to
    ``RESULTS/<created, compact>_<profile>_<H>x<W>.json``."""
    if path is None:
        RESULTS.mkdir(parents=True, exist_ok=True)
        stamp = record.created.replace(":", "").replace("-", "")[:15]
        path = RESULTS / f"{stamp}_{record.profile.name}_{record.model.height}x{record.model.width}.json"
    path.write_text(record.to_json())
    return path
