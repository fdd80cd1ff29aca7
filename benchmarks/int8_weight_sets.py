"""INT8 export (NNCF, with its accuracy control) on weight sets nobody tuned it on.

    .venv/bin/python benchmarks/int8_weight_sets.py [--height 720 --width 900] [--sets timm,kaiming,outlier]
        [--seed 0] [--small] [--target 0.99] [--no-search] [--max-reverted N] [--runs 5] [--no-torch]
        [--frames synthetic|voronoi]
        [--checkpoint NAME=PATH ...] [--json OUT.json] [--keep DIR]
        (default OUT: benchmarks/results/int8/STAMP_weight_sets_HxW.json)

For each weight set of :mod:`omniunet_export.weights` (the published architecture; ``--small``:
the reduced test one, at the small rig's 72x104 unless a size is given), and for each
``--checkpoint NAME=PATH`` (weights from a file, e.g. ``benchmarks/train_synthetic.py``'s;
``--sets ''`` for those alone) it writes the checkpoint
the way a training script does (wrapped under ``state_dict``, keys ``module.``-prefixed), exports
and verifies the FP32 graph as ``omniunet-export`` does, then makes the INT8 graph exactly as
``omniunet-export --precision int8`` does (the gate's frames and target, NNCF's quantisation and
accuracy control; what ``lower_precision`` would refuse is reported instead of raised), and
prints and JSON-writes for each set:

* label agreement with FP32 on the gate's held-out frames (``--frames voronoi``: eight Voronoi
  terrain frames to calibrate on and four others held out, for checkpoints trained on that
  terrain, as a user would pass their own frames with ``--int8-frames``), mean and worst,
  fully quantised and final, and whether the gate's target is met; where full quantisation misses it, also with
  8-bit weights alone (activations in FP32: what the weights spend of the target);
* ms/frame of the FP32 and the final INT8 graph (``--runs`` interleaved runs, one process,
  median) on ONNX Runtime's CPU provider and, where OpenVINO is installed, on OpenVINO's CPU
  plugin as the runtime's OpenVINO backend compiles them (``int8 openvino``; the INT8 graph's
  label agreement there too: OpenVINO runs its own INT8 kernels), and of the torch model in
  eager mode on the same frame (``--torch``, default on), with the kernels they ran on
  (:func:`omniunet_export.measure.host_kernels`);
* with ``--fp16`` (default on): the FP16 graph's agreement, against its gate's 99.5 %, and
  time, interleaved with the others;
* the nodes accuracy control returned to FP32, by group;
* export time (FP32 export + verification, and the INT8 lowering with its search) and peak RSS
  (of the quantisation, and of the whole lowering).

``--keep DIR`` keeps each set's checkpoint (``SET.pt``) and graphs (``SET_fp32.onnx``,
``SET_int8.onnx``, the refused one too, ``SET_fp16.onnx``) there, for ``omniunet-bench --model SET_int8.onnx
--checkpoint SET.pt --baseline torch``.

Peak RSS is the kernel's high-water mark (``VmHWM``), restarted before each phase through
``/proc/self/clear_refs`` (:func:`omniunet_edge.memory.reset_peak_rss`).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from omniunet_edge.contract import sha256_file

ROOT = Path(__file__).resolve().parent.parent


def interleaved_ms(paths: dict[str, Path], frame, runs: int) -> dict[str, float]:
    """ms/frame of each graph on ONNX Runtime's CPU provider, and of the FP32 and INT8 graphs
    on OpenVINO too where it is installed (``"int8 openvino"``), interleaved."""
    from omniunet_export.measure import engines_here, latency_ms

    return latency_ms(paths, frame, runs, engines=engines_here(), elsewhere=("fp32", "int8"))


def torch_ms(ckpt: Path, height: int, width: int, frame, runs: int) -> float:
    """Median ms a frame of the checkpoint's model in torch eager mode (no_grad, the export's
    graph wrapper: resize and argmax included), one warm-up, on the same frame."""
    import statistics

    import torch
    from omniunet_export.checkpoint import load_checkpoint
    from omniunet_export.wrapper import SegmentationGraph

    graph = SegmentationGraph(load_checkpoint(ckpt).model, height, width).eval()
    x, m = torch.from_numpy(frame[0]), torch.from_numpy(frame[1])
    times = []
    with torch.no_grad():
        graph(x, m)
        for _ in range(runs):
            t0 = time.perf_counter()
            graph(x, m)
            times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def host_name() -> str:
    """The host as the harness's records name it (:mod:`omniunet_bench.plot` matches on it)."""
    from omniunet_bench.host import detect_host

    return detect_host().name


def stamp(fp32: Path, lowered: Path, precision: str = "int8") -> None:
    """Give a lowered graph the FP32 export's metadata with its precision, as
    ``omniunet-export --precision`` does (the harness reads the precision from it)."""
    from omniunet_export.exporter import stamp_lowered

    from omniunet_edge.contract import ModelInfo
    from omniunet_edge.engines import read_metadata

    stamp_lowered(lowered, lowered, ModelInfo.from_metadata(read_metadata(fp32)), precision)


#: Seeds of the Voronoi terrain's gate frames (``--frames voronoi``): calibration, then held
#: out; none is a training scene of ``train_synthetic.py`` (seed * 100000 + i) or held out there.
VORONOI_CALIBRATION, VORONOI_HELD_OUT = range(7000, 7008), range(7100, 7104)


def gate_frames(fp32: Path, height: int, width: int, frames: str = "synthetic"):
    """(calibration, held-out) frames: the export gate's own (``synthetic``), or Voronoi
    terrain frames (``voronoi``: what a user with that data would give ``--int8-frames``),
    prepared by the FP32 graph's Segmenter as the runtime prepares frames."""
    from omniunet_export import precision

    if frames == "synthetic":
        return precision.gate_frames(fp32, height, width)
    from omniunet_bench.voronoi import voronoi_scene

    seg = precision.frame_source(fp32, height, width)
    if seg.calibration is None:
        raise SystemExit(f"--frames voronoi: no built-in rig crops frames to {height}x{width}")

    def make(seeds):
        out = []
        for seed in seeds:
            s = voronoi_scene(seg.calibration, seed)
            norm = seg.prepare(s.rgb, s.depth, s.thermal)
            out.append((norm.image, norm.modalities))
        return out

    return make(VORONOI_CALIBRATION), make(VORONOI_HELD_OUT)


def run_set(name: str, args, cfg, work: Path) -> dict[str, object]:
    import torch
    from omniunet_export import precision, weights
    from omniunet_export.exporter import architecture_name, export_onnx
    from omniunet_export.int8 import Int8Options, search_int8
    from omniunet_export.measure import HeldOut, engines_here, host_kernels

    from omniunet_edge.backends.openvino import openvino_version
    from omniunet_edge.memory import peak_rss_mb, reset_peak_rss

    t0 = time.perf_counter()
    source = args.checkpoints.get(name)
    if source is None:
        sd = weights.weight_set(name, cfg, args.seed)
    else:
        from omniunet_export.checkpoint import load_checkpoint

        loaded = load_checkpoint(source).model  # checked as the export checks it
        sd, cfg = loaded.state_dict(), loaded.cfg
        del loaded
    ckpt = work / f"{name}.pt"
    torch.save({"state_dict": {f"module.{k}": v for k, v in sd.items()}}, ckpt)  # as a training script writes it
    del sd
    t_weights = time.perf_counter() - t0

    fp32 = work / f"{name}_fp32.onnx"
    reset_peak_rss()
    t0 = time.perf_counter()
    export_onnx(ckpt, fp32, height=args.height, width=args.width, verify=True)
    t_fp32 = time.perf_counter() - t0
    rss_fp32 = peak_rss_mb()

    reset_peak_rss()
    t0 = time.perf_counter()
    calib, held = gate_frames(fp32, args.height, args.width, args.frames)
    target = precision.MIN_AGREEMENT["int8"] if args.target is None else args.target
    options = Int8Options(search=args.search, max_reverted=args.max_reverted, measure_latency=False)
    int8 = work / f"{name}_int8.onnx"
    report = search_int8(fp32, int8, calib, held, target, options)
    t_int8 = time.perf_counter() - t0
    rss_int8 = peak_rss_mb()

    graphs = {"fp32": fp32}
    if report.met:
        stamp(fp32, int8)
        graphs["int8"] = int8
    fp16_row = None
    if args.fp16:  # FP16 beside it, as ``omniunet-export --precision fp16`` makes and gates it
        fp16 = work / f"{name}_fp16.onnx"
        precision.convert_fp16(fp32, fp16)
        a16 = precision.label_agreement(fp32, fp16, held)
        stamp(fp32, fp16, "fp16")
        graphs["fp16"] = fp16
        fp16_row = {"agreement": {"mean": a16.mean, "worst": a16.worst}, "target": precision.MIN_AGREEMENT["fp16"],
                    "met": a16.mean >= precision.MIN_AGREEMENT["fp16"], "sha256": sha256_file(fp16)}
    openvino_row = None
    if report.met and "openvino" in engines_here():  # the same graph on OpenVINO's own INT8 kernels
        ov = HeldOut(fp32, held).per_frame(int8, engine="openvino")
        openvino_row = {"agreement": {"mean": float(np.mean(ov)), "worst": float(np.min(ov)), "per_frame": list(ov)},
                        "met": float(np.mean(ov)) >= target, "version": openvino_version()}
    lat = interleaved_ms(graphs, held[0], args.runs)
    if args.torch:
        lat["torch eager"] = torch_ms(ckpt, args.height, args.width, held[0], args.runs)
    if fp16_row is not None:
        fp16_row["ms_per_frame"] = lat.pop("fp16")
    final, full = report.final, report.full
    row = {
        "set": name, "seed": None if source else args.seed, "architecture": architecture_name(cfg),
        "checkpoint": {"path": str(source), "sha256": sha256_file(source)} if source else None,
        "size": [args.height, args.width], "frames": args.frames, "target": target, "met": report.met,
        "refusal": None if report.met else report.refusal(),
        "method": report.method, "kernels": host_kernels(), "weight_range": report.weight_range,
        "agreement_full": {"mean": full.mean, "worst": full.worst} if full else None,
        "agreement_weights_only": report.weights_only.mean if report.weights_only else None,
        "agreement": {"mean": final.mean, "worst": final.worst, "per_frame": list(final.per_frame)} if final else None,
        "ms_per_frame": lat, "runs": args.runs,
        "int8_vs_fp32": lat["int8"] / lat["fp32"] if "int8" in lat else None,
        "int8_vs_torch": lat["int8"] / lat["torch eager"] if "int8" in lat and "torch eager" in lat else None,
        "openvino": openvino_row,
        "int8_openvino_vs_torch": lat["int8 openvino"] / lat["torch eager"]
        if "int8 openvino" in lat and "torch eager" in lat else None,
        "kept_fp32": report.to_dict()["kept"], "kept": report.describe(report.kept_nodes),
        "kept_nodes": len(report.kept_nodes),
        "n_groups": len(report.groups), "n_nodes": sum(len(v) for v in report.groups.values()),
        "export_s": {"weights": t_weights, "fp32_export_and_verify": t_fp32, "int8": t_int8,
                     "total": t_fp32 + t_int8},
        "int8_timings_s": report.timings_s, "trials": len(report.trials),
        "peak_rss_mb": {"fp32_export": rss_fp32, "int8": rss_int8, "quantisation": report.calibration_peak_rss_mb},
        "host": host_name(),
        "sha256": {"fp32": sha256_file(fp32), "int8": sha256_file(int8) if report.met else None},
        "fp16": fp16_row,
    }
    if args.keep is None:
        for path in (*graphs.values(), ckpt):
            path.unlink(missing_ok=True)
    return row


def line(r: dict) -> str:
    a, f = r["agreement"], r["agreement_full"]
    kept = r["kept"] or "none"
    ms = r["ms_per_frame"]
    return (f"{r['set']:8s} agreement full {100 * f['mean']:.2f} % -> {100 * a['mean']:.2f} %"
            f" (worst {100 * a['worst']:.2f} %) {'MET' if r['met'] else 'REFUSED'};"
            + (f" 8-bit weights alone {100 * r['agreement_weights_only']:.2f} %;" if r.get("agreement_weights_only") else "")
            + " ms/frame " + ", ".join(f"{k} {v:.1f}" for k, v in ms.items()) + ";"
            + (f" int8/torch {r['int8_vs_torch']:.3f};" if r.get("int8_vs_torch") else "")
            + (f" on OpenVINO {100 * r['openvino']['agreement']['mean']:.2f} %"
               f" (worst {100 * r['openvino']['agreement']['worst']:.2f} %) {'MET' if r['openvino']['met'] else 'REFUSED'};"
               if r.get("openvino") else "")
            + (f" int8 openvino/torch {r['int8_openvino_vs_torch']:.3f};" if r.get("int8_openvino_vs_torch") else "")
            + (f" fp16 {100 * r['fp16']['agreement']['mean']:.2f} % {r['fp16']['ms_per_frame']:.1f} ms;" if r.get("fp16") else "")
            + f" kept FP32 {len(r['kept_fp32'])}/{r['n_groups']} groups, {r['kept_nodes']}/{r['n_nodes']} nodes [{kept}];"
            f" export {r['export_s']['total']:.0f} s (fp32 {r['export_s']['fp32_export_and_verify']:.0f} s,"
            f" int8 {r['export_s']['int8']:.0f} s); peak RSS int8 {r['peak_rss_mb']['int8']:.0f} MB"
            f" (quantisation {r['peak_rss_mb']['quantisation']:.0f} MB); on {r['kernels']}")


def main(argv: list[str] | None = None) -> int:
    from omniunet_export.weights import WEIGHT_SETS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--height", type=int, help="input height (default 720; 72 with --small)")
    p.add_argument("--width", type=int, help="input width (default 900; 104 with --small)")
    p.add_argument("--sets", default=",".join(WEIGHT_SETS), help="comma-separated weight sets (default %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="the reduced test architecture instead of the published one")
    p.add_argument("--target", type=float, help="label agreement to reach (default: the gate's, 0.99)")
    p.add_argument("--frames", choices=("synthetic", "voronoi"), default="synthetic",
                   help="gate frames: the export's synthetic scenes (default) or Voronoi terrain frames")
    p.add_argument("--search", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--max-reverted", type=int, help="ops accuracy control may return to FP32 (default: the export's)")
    p.add_argument("--torch", action=argparse.BooleanOptionalAction, default=True,
                   help="also time the checkpoint in torch eager mode on the same frame (default on)")
    p.add_argument("--fp16", action=argparse.BooleanOptionalAction, default=True,
                   help="also lower to FP16, gate it and time it beside (default on)")
    p.add_argument("--runs", type=int, default=5, help="interleaved latency runs per graph (default %(default)s)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="also a set NAME of the weights in the checkpoint PATH (e.g. benchmarks/train_synthetic.py's);"
                        " repeatable")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep the checkpoints and graphs in DIR")
    p.add_argument("--json", type=Path, help="write the rows here (default: benchmarks/results/int8/STAMP_weight_sets_HxW.json)")
    args = p.parse_args(argv)
    sets = [s for s in args.sets.split(",") if s]
    unknown = [s for s in sets if s not in WEIGHT_SETS]
    if unknown:
        p.error(f"unknown weight set(s) {', '.join(unknown)}; known: {', '.join(WEIGHT_SETS)}")
    args.checkpoints = {}
    for spec in args.checkpoint:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            p.error(f"--checkpoint: NAME=PATH, not {spec!r}")
        if name in WEIGHT_SETS or name in args.checkpoints:
            p.error(f"--checkpoint: the name {name!r} is taken")
        if not Path(path).is_file():
            p.error(f"--checkpoint: no such file {path}")
        args.checkpoints[name] = Path(path)
    sets += list(args.checkpoints)
    small = (72, 104)
    args.height = args.height or (small[0] if args.small else 720)
    args.width = args.width or (small[1] if args.small else 900)

    from omniunet_export.model import OmniUnetConfig

    from omniunet_edge.sample import SMALL_ARCHITECTURE

    cfg = OmniUnetConfig(**SMALL_ARCHITECTURE) if args.small else OmniUnetConfig()
    rows = []
    with tempfile.TemporaryDirectory(prefix="int8_sets.") as tmp:
        work = Path(tmp) if args.keep is None else args.keep
        work.mkdir(parents=True, exist_ok=True)
        for name in sets:
            rows.append(run_set(name, args, cfg, work))
            print(line(rows[-1]), flush=True)
    stamp_s = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    out = args.json or (ROOT / "benchmarks" / "results" / "int8"
                        / f"{stamp_s}_weight_sets_{'small_' if args.small else ''}{args.height}x{args.width}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1, default=lambda o: None if isinstance(o, float) and np.isnan(o) else str(o)))
    print(f"wrote {out}")
    return 0


def _log_to_stderr() -> None:
    """The export's progress lines, timed, on stderr (the script's own process only)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
    for name in ("omniunet_export", "omniunet_edge"):
        lg = logging.getLogger(name)
        lg.addHandler(handler)
        lg.setLevel(logging.INFO)
        lg.propagate = False


if __name__ == "__main__":
    _log_to_stderr()
    sys.exit(main())
