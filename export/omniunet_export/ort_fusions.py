"""ONNX Runtime's own graph work on an exported OmniUnet, measured against the export as is.

Variants of one FP32 export, each run on ONNX Runtime's CPU provider:

- ``export``: the file as ``omniunet-export`` writes it, at ONNX Runtime's default level
  (``ORT_ENABLE_ALL``): what the runtime runs.
- ``ort-basic`` / ``ort-extended``: the same file at the lower graph optimisation levels.
- ``ort-all-saved``: the graph ONNX Runtime optimised at ``ORT_ENABLE_ALL``, saved
  (``optimized_model_filepath``) and loaded with optimisation off: the same kernels, less
  load time, if the saved graph is faithful.
- ``swin-optimizer``: ``onnxruntime.transformers.optimizer.optimize_model(model_type="swin")``
  (its Python fusions: attention, LayerNorm, GELU, SkipLayerNorm, bias), then run at
  ``ORT_ENABLE_ALL``; the fused operator counts are reported.

A variant is worth keeping in the export only where its labels stay within the export's
verification (the contract's parity rule against the export, on seeded frames) and it is
faster (in every interleaved round: on a loaded machine a median moves by more than these
graphs differ); :func:`measure` gives the figures, ``python -m omniunet_export.ort_fusions MODEL``
prints them and writes them as JSON. What was measured and decided is in the README's
benchmark section.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from omniunet_edge import contract
from omniunet_edge.backends.base import seeded_feeds
from omniunet_edge.onnxfile import metadata

#: Frames the variants are compared on (the parity run's seeded frames).
SEEDS = (0, 1)
_LEVELS = {"ORT_DISABLE_ALL", "ORT_ENABLE_BASIC", "ORT_ENABLE_EXTENDED", "ORT_ENABLE_ALL"}


def swin_optimized(model: Path, out: Path) -> tuple[Path, dict[str, int]]:
    """``model`` through ONNX Runtime's transformer optimizer (``model_type="swin"``, its
    Python fusions only: ``opt_level=0``), saved as ``out``; the fused operator counts."""
    from onnxruntime.transformers.optimizer import optimize_model

    m = optimize_model(str(model), model_type="swin", num_heads=0, hidden_size=0, opt_level=0)
    fused = {k: int(v) for k, v in m.get_fused_operator_statistics().items() if v}
    m.save_model_to_file(str(out))
    return out, fused


def _session(path: Path, level: str, threads: int, save_to: Path | None = None):
    import onnxruntime as ort

    assert level in _LEVELS
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.log_severity_level = 3
    so.graph_optimization_level = getattr(ort.GraphOptimizationLevel, level)
    so.add_session_config_entry("session.set_denormal_as_zero", "1")  # as the project's own processes
    if save_to is not None:
        so.optimized_model_filepath = str(save_to)
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def measure(model: Path, *, runs: int = 3, threads: int = 2, work: Path | None = None) -> dict:
    """Build time, median ms over ``runs`` (after one warm-up, interleaved), and the parity
    figures against ``export`` of every variant of ``model``."""
    work = work or Path(tempfile.mkdtemp(prefix="omniunet-fusions-"))
    saved = work / "ort_all_saved.onnx"
    _session(model, "ORT_ENABLE_ALL", threads, save_to=saved)
    swin, fused = swin_optimized(model, work / "swin_optimized.onnx")
    variants = {"export": (model, "ORT_ENABLE_ALL"), "ort-basic": (model, "ORT_ENABLE_BASIC"),
                "ort-extended": (model, "ORT_ENABLE_EXTENDED"), "ort-all-saved": (saved, "ORT_DISABLE_ALL"),
                "swin-optimizer": (swin, "ORT_ENABLE_ALL")}
    info = contract.ModelInfo.from_metadata(metadata(model))
    frames = [seeded_feeds((info.height, info.width), s) for s in SEEDS]
    names = [contract.OUTPUT_LOGITS, contract.OUTPUT_LABELS]
    sessions, out = {}, {}
    for name, (path, level) in variants.items():
        t0 = time.perf_counter()
        sessions[name] = _session(path, level, threads)
        out[name] = {"file": path.name, "level": level, "build_ms": (time.perf_counter() - t0) * 1e3,
                     "nodes_fused": fused if name == "swin-optimizer" else None}
    feeds = [{contract.INPUT_IMAGE: i, contract.INPUT_MODALITIES: m} for i, m in frames]
    results = {name: [s.run(names, f) for f in feeds] for name, s in sessions.items()}  # also the warm-up
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for k in range(runs):
        for name, s in sessions.items():
            t0 = time.perf_counter()
            s.run(names, feeds[k % len(feeds)])
            times[name].append((time.perf_counter() - t0) * 1e3)
    base = results["export"]
    for name in sessions:
        diffs = [np.abs(g[0] - r[0]) for g, r in zip(results[name], base)]
        within = all(bool(np.all(d <= contract.PARITY_ATOL + contract.PARITY_RTOL * np.abs(r[0])))
                     for d, r in zip(diffs, base))
        agreement = min(float(np.mean(g[1] == r[1])) for g, r in zip(results[name], base))
        out[name].update(median_ms=statistics.median(times[name]), runs_ms=times[name],
                         max_abs_logit_diff=max(float(d.max()) for d in diffs), label_agreement=agreement,
                         within_verification=within and agreement >= contract.PARITY_MIN_AGREEMENT)
    ref = out["export"]["median_ms"]
    for name in out:
        rounds = [t < e for t, e in zip(times[name], times["export"])]
        out[name]["vs_export"] = out[name]["median_ms"] / ref
        out[name]["faster_every_round"] = name != "export" and all(rounds)
        # On a loaded machine a median moves by more than these graphs differ: a variant is
        # kept only where it is faster in every interleaved round, within verification.
        out[name]["keep"] = out[name]["faster_every_round"] and out[name]["within_verification"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m omniunet_export.ort_fusions", description=__doc__.split("\n")[0])
    p.add_argument("model", type=Path)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    figures = measure(args.model, runs=args.runs, threads=args.threads)
    for name, f in figures.items():
        print(f"{name:15s} {f['median_ms']:8.1f} ms  x{f['vs_export']:.3f}  build {f['build_ms']:7.0f} ms"
              f"  max|dlogit| {f['max_abs_logit_diff']:.2g}  labels {100 * f['label_agreement']:.3f} %"
              f"  {'within' if f['within_verification'] else 'OUTSIDE'} verification"
              f"{'  KEEP' if f['keep'] else ''}{'  fused ' + str(f['nodes_fused']) if f['nodes_fused'] else ''}")
    if args.json:
        args.json.write_text(json.dumps({"model": str(args.model), "variants": figures}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
