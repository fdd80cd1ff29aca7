"""One benchmark run: the paper's protocol done right, ours and the baseline interleaved,
and the JSON record that holds it (schema in ``benchmarks/README.md``)."""

from __future__ import annotations

import datetime as dt
import json
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omniunet_edge.contract import ModelInfo, sha256_file

from . import __version__
from .flops import count_graph, roofline
from .host import Host, check_host
from .profiles import BenchError, Mode, Profile, load_profile, measure_cpu_mode
from .stats import pair_ratio, summarize
from .workers import Worker, start_ours, start_torch

SCHEMA = "omniunet-bench/1"
RESULTS = Path(__file__).resolve().parent.parent / "results"


@dataclass(frozen=True)
class Options:
    model: Path
    checkpoint: Path | None = None
    extra_modality: str | None = None
    precision: str = "fp32"
    iterations: int = 20
    warmup: int = 3
    baseline: str | None = None
    pipeline: bool = False
    control: bool = False
    settle_s: float = 0.2
    mode: str | None = None
    allow_mismatch: bool = False


def ort_device(profile: Profile) -> str:
    return "cpu" if profile.kind == "cpu" else "auto"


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
                  progress: Callable[[int], None] | None = None) -> dict:
    """Measure and return the JSON record. Raises :class:`BenchError` for a bad request."""
    on_own_hardware = check_host(profile, host, opts.allow_mismatch)
    info = _model_info(opts.model)
    if info.precision != opts.precision:
        raise BenchError(
            f"--precision {opts.precision}: {opts.model.name} is a {info.precision} model; export one at"
            f" {opts.precision} first (this model offers {info.precision} only)"
        )
    mode = measure_cpu_mode() if profile.kind == "cpu" else profile.mode(opts.mode)
    workers: list[Worker] = []
    try:
        t0 = time.perf_counter()
        ours = start_ours(opts.model, ort_device(profile), opts.pipeline)
        workers.append(ours)
        start_s = time.perf_counter() - t0
        first_ms = ours.call("run")  # TensorRT builds or loads its engine here
        sides: list[Callable[[], float]] = [lambda: ours.call("run")]
        names = ["ours"]
        tdev = None
        if opts.baseline == "torch" or opts.control:
            tdev = torch_device(profile)
            base = start_torch(opts.model, opts.checkpoint, opts.extra_modality, tdev)
            workers.append(base)
            sides.append(lambda: base.call("run"))
            names.append("baseline")
            if opts.control:
                twin = start_torch(opts.model, opts.checkpoint, opts.extra_modality, tdev, name="control")
                workers.append(twin)
                sides.append(lambda: twin.call("run"))
                names.append("control")
        pipe_runs: list[dict] = []
        if opts.pipeline:
            def pipeline_side() -> float:
                r = ours.call("pipeline")
                pipe_runs.append(r)
                return r["total_ms"]
            sides.append(pipeline_side)
            names.append("pipeline")
        series = dict(zip(names, interleave(sides, opts.iterations, opts.warmup, opts.settle_s, progress)))
        ours_info = ours.call("info")
        base_info = workers[1].call("info") if len(workers) > 1 else None
    finally:
        for w in workers:
            w.stop()

    record: dict = {
        "schema": SCHEMA,
        "created": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "command": ["omniunet-bench", *argv],
        "versions": _versions(),
        "host": host.to_dict(),
        "on_profile_hardware": on_own_hardware,
        "profile": {"name": profile.name, "title": profile.title, "mode": mode.name, "paper_ms": profile.paper_ms,
                    "paper_note": profile.paper_note, "fp32_tflops": mode.fp32_tflops,
                    "peak_tflops": mode.peak_tflops(opts.precision), "memory_gbs": mode.memory_gbs,
                    "sources": list(profile.sources)},
        "model": {"path": str(opts.model), "sha256": sha256_file(opts.model), "precision": info.precision,
                  "height": info.height, "width": info.width, "untrained": info.untrained,
                  "modalities": list(info.modalities)},
        "providers": ours_info["providers"],
        "node_assignment": ours_info["node_assignment"],
        "protocol": {"iterations": opts.iterations, "warmup_excluded": opts.warmup, "interleaved": names,
                     "settle_s": opts.settle_s, "synchronised": True, "worker_processes": True},
        "setup": {"ours_worker_start_s": start_s, "ours_session_s": ours.ready["session_s"],
                  "ours_first_run_ms": first_ms},
        "ours": summarize(series["ours"]),
        "baseline": None,
        "control": None,
        "pipeline": None,
        "ratios": {},
        "memory": {"ours_peak_rss_mb": ours_info["peak_rss_mb"]},
        "projection": None,
    }
    if profile.paper_ms:
        record["ratios"]["ours_mean_over_paper"] = record["ours"]["mean_ms"] / profile.paper_ms
    if "baseline" in series:
        record["baseline"] = {"kind": "torch eager fp32", "device": tdev, **summarize(series["baseline"])}
        record["ratios"]["ours_over_baseline_median_pair"] = pair_ratio(series["ours"], series["baseline"])
        if profile.paper_ms:
            record["ratios"]["baseline_mean_over_paper"] = record["baseline"]["mean_ms"] / profile.paper_ms
        record["memory"]["baseline_peak_rss_mb"] = base_info["peak_rss_mb"]
        record["memory"]["baseline_gpu_peak_mb"] = base_info["gpu_peak_mb"]
    if "control" in series:
        record["control"] = summarize(series["control"])
        record["ratios"]["control_over_baseline_median_pair"] = pair_ratio(series["control"], series["baseline"])
    if opts.pipeline:
        stages = {k: summarize([r["stages"][k] for r in pipe_runs[opts.warmup:]]) for k in pipe_runs[0]["stages"]}
        record["pipeline"] = {"total": summarize(series["pipeline"]), "stages": stages}
        record["ratios"]["pipeline_over_bare_median_pair"] = pair_ratio(series["pipeline"], series["ours"])
    record["projection"] = project(opts.model, mode, opts.precision)
    return record


def project(model: Path, mode: Mode, precision: str) -> dict | None:
    import onnx

    try:
        costs = count_graph(onnx.load(str(model)), precision)
        return roofline(costs, mode, precision).to_dict()
    except ValueError as exc:
        return {"kind": "projection unavailable", "reason": str(exc)}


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


def format_table(record: dict) -> str:
    """The human-readable table of one record."""
    prof = record["profile"]
    host = record["host"]
    label = "" if record["on_profile_hardware"] else f"  [NOT a {prof['title']}: measured on this host]"
    cols = ("mean_ms", "p50_ms", "p90_ms", "p99_ms", "min_ms", "max_ms", "std_ms", "fps")
    lines = [
        f"profile {prof['name']} ({prof['title']}, mode {prof['mode']}){label}",
        f"host: {host['jetson_model'] or host['gpu_name'] or 'no GPU'}; CPU {host['cpu_model']} ({host['cpu_count']} cores)",
        f"model {Path(record['model']['path']).name} {record['model']['height']}x{record['model']['width']}"
        f" {record['model']['precision']}{' (untrained)' if record['model']['untrained'] else ''};"
        f" {record['protocol']['iterations']} iterations, {record['protocol']['warmup_excluded']} warm-up excluded,"
        f" interleaved {' / '.join(record['protocol']['interleaved'])} in separate processes",
        "",
        f"{'row':<44}" + "".join(f"{c.replace('_ms', ''):>9}" for c in cols),
    ]
    papers = [(f"paper: torch eager, {prof['name']}", prof["paper_ms"])] if prof["paper_ms"] else [
        (f"paper: torch eager, {p.name} (reference only)", p.paper_ms) for p in map(load_profile, ("rtx2070", "orin"))
    ]
    for label, ms in papers:
        lines.append(f"{label:<44}{ms:>9.1f}" + " " * 54 + f"{1000 / ms:>9.2f}")

    def row(name: str, s: dict) -> str:
        return f"{name:<44}" + "".join(f"{s[c]:>9.1f}" if c != "fps" else f"{s[c]:>9.2f}" for c in cols)

    if record["baseline"]:
        lines.append(row(f"baseline: torch eager fp32, {record['baseline']['device']} (here)", record["baseline"]))
    if record["control"]:
        lines.append(row("control: a second torch eager worker (here)", record["control"]))
    lines.append(row(f"ours: ONNX Runtime {record['providers'][0].replace('ExecutionProvider', '')} (here)", record["ours"]))
    if record["pipeline"]:
        lines.append(row("ours: Segmenter on raw frames (here)", record["pipeline"]["total"]))
        st = record["pipeline"]["stages"]
        lines.append("  stages (mean ms): " + ", ".join(f"{k} {v['mean_ms']:.1f}" for k, v in st.items()))
    lines.append("")
    r = record["ratios"]
    names = {
        "ours_over_baseline_median_pair": "ours / baseline (median of per-pair ratios)",
        "control_over_baseline_median_pair": "control / baseline (fairness check, ideal 1.0)",
        "pipeline_over_bare_median_pair": "pipeline / bare session (median of per-pair ratios)",
        "ours_mean_over_paper": "ours mean / paper",
        "baseline_mean_over_paper": "baseline mean / paper",
    }
    for key, text in names.items():
        if key in r:
            lines.append(f"{text:<54}{r[key]:>8.3f}")
    p = record["projection"]
    if p and "lower_bound_ms" in p:
        lines.append(
            f"roofline PROJECTION (not a measurement), {prof['name']} {prof['mode']} {p['precision']}:"
            f" {p['gflop']:.1f} GFLOP, {p['megabytes']:.0f} MB moved -> >= {p['lower_bound_ms']:.1f} ms"
            f" (peak {prof['peak_tflops'] or 0:.3g} TFLOPS, {prof['memory_gbs'] or 0:.3g} GB/s)"
        )
    mem = record["memory"]
    lines.append("peak RSS: ours {:.0f} MB".format(mem["ours_peak_rss_mb"])
                 + (", baseline {:.0f} MB".format(mem["baseline_peak_rss_mb"]) if "baseline_peak_rss_mb" in mem else "")
                 + (", baseline GPU {:.0f} MB".format(mem["baseline_gpu_peak_mb"]) if mem.get("baseline_gpu_peak_mb") else ""))
    lines.append(f"setup: session {record['setup']['ours_session_s']:.1f} s, first run {record['setup']['ours_first_run_ms']:.0f} ms"
                 " (includes a TensorRT engine build where TensorRT runs)")
    return "\n".join(lines)


def write_record(record: dict, path: Path | None = None) -> Path:
    if path is None:
        RESULTS.mkdir(parents=True, exist_ok=True)
        stamp = record["created"].replace(":", "").replace("-", "")[:15]
        path = RESULTS / f"{stamp}_{record['profile']['name']}_{record['model']['height']}x{record['model']['width']}.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path
