"""``omniunet-soak``: thin over :func:`soak.run_soak`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from omniunet_edge.calibration import Calibration
from omniunet_edge.cli.common import add_device, entry
from omniunet_edge.errors import OmniUnetError
from omniunet_edge.sample import rig_for_model
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.session import OWN_PROCESS_FLUSH_DENORMALS

from .soak import MAX_P99_DRIFT, MAX_RSS_GROWTH_PCT, run_soak, small_model


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omniunet-soak",
        description="Run thousands of frames (with sensor dropouts and malformed frames) through one"
        " Segmenter; report RSS growth and p99 latency drift.",
    )
    p.add_argument("--model", type=Path, help="exported .onnx (default: the reduced test architecture, sample.SMALL_ARCHITECTURE,"
                   " untrained, at 72x104 on the small rig; exported once into the model cache)")
    p.add_argument("--calibration", type=Path, help="calibration JSON (default: the small rig or MaRTA, by model size)")
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--warmup", type=int, help="frames left out of the first latency window (default: 100, or a"
                   " tenth of a shorter run)")
    add_device(p, default="cpu")
    p.add_argument("--json", type=Path, help="write the full report (RSS samples, every latency) here")
    p.add_argument("--max-rss-growth", type=float, default=MAX_RSS_GROWTH_PCT, metavar="PCT",
                   help="bound on RSS growth, percent (default %(default)s)")
    p.add_argument("--max-p99-drift", type=float, default=MAX_P99_DRIFT, metavar="X",
                   help="bound on p99 latency, last window over first (default %(default)s)")
    p.add_argument("--strict", action="store_true", help="exit 1 when a bound is not held")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


@entry("omniunet-soak")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.frames < 20:
        print("omniunet-soak: --frames must be at least 20", file=sys.stderr)
        return 2
    if args.warmup is None:
        args.warmup = min(100, args.frames // 10)
    if not 0 <= args.warmup <= args.frames - 10:
        print(f"omniunet-soak: --warmup must be 0..{args.frames - 10} for {args.frames} frames (10 measured at least)",
              file=sys.stderr)
        return 2
    try:
        try:
            model = args.model or small_model()
        except ImportError as exc:
            print("omniunet-soak: exporting its default model (the reduced architecture, untrained, 72x104) needs"
                  f" the export extra (pip install '.[export]' in the omniunet-edge checkout), or pass --model FILE.onnx: {exc}",
                  file=sys.stderr)
            return 1
        cal = Calibration.load(args.calibration) if args.calibration else rig_for_model(model)
        seg = Segmenter(model, device=args.device, backend=args.backend, calibration=cal,
                        flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        if seg.calibration is None:
            print(f"omniunet-soak: no built-in rig crops to {seg.size}; pass --calibration", file=sys.stderr)
            return 2
        bar = None
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=args.frames, desc="omniunet-soak", unit="frame", file=sys.stderr, leave=False,
                       mininterval=1.0)
        try:
            report = run_soak(seg, args.frames, warmup=args.warmup, progress=(lambda i: bar.update(1)) if bar else None)
        finally:
            if bar is not None:
                bar.close()
    except OmniUnetError as exc:
        print(f"omniunet-soak: {exc}", file=sys.stderr)
        return 1
    ok, verdict = report.verdict(args.max_rss_growth, args.max_p99_drift)
    summary = {"model": str(model), "providers": seg.providers, **report.summary(), "verdict": verdict}
    print(json.dumps(summary, indent=2))
    if args.json:
        args.json.write_text(json.dumps({**report.to_dict(), "summary": summary}) + "\n")
    print(f"omniunet-soak: {verdict}", file=sys.stderr)
    return 1 if (args.strict and not ok) else 0


if __name__ == "__main__":
    sys.exit(main())
