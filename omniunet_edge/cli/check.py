"""``omniunet-check``: is this model fit to fly on this device? Thin over
:mod:`omniunet_edge.check`.

Runs the model on the chosen provider and a CPU FP32 reference on the same inputs (the
built-in sample and ``--frames``), compares labels, logits and confidence, reads which
provider ran which node, times the warm latency, and prints one verdict: ``fit to fly``
(exit 0), ``not fit`` with every failed criterion (exit 1), or ``not verified`` (exit 3:
nothing failed, but the agreement was not measured because the model was its own reference
on the CPU provider). A file that cannot be used
(model, reference, frames, calibration, ``--json`` path) is one line on stderr, exit 1;
argument errors exit 2. What ran here: all of it on the CPU provider (tests/check/); the
TensorRT and CUDA runs did not (no GPU).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..errors import OmniUnetError
from .common import add_calibration, add_device, check_not_into, entry, check_output, positive_float, positive_int, setup_logging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omniunet-check",
        description="Check that an exported OmniUnet is fit to fly on this device: the chosen provider against a CPU"
        " FP32 reference on the built-in sample and your frames (label agreement overall and per class, max |dlogit|,"
        " confidence drift, non-finite outputs), the node assignment (TensorRT fallbacks), warm latency and memory."
        " Exit 0: fit to fly; 1: not fit (an UNTRAINED model never is), or a file that cannot be used; 2: bad"
        " arguments; 3: not verified (nothing failed, but the model was its own reference on the CPU provider:"
        " give --reference FP32.onnx or check on the device's provider).",
    )
    p.add_argument("model", type=Path, metavar="MODEL.onnx", help="the exported model under test")
    add_device(p)
    p.add_argument("--reference", type=Path, metavar="FP32.onnx",
                   help="the FP32 export to compare with, run on the CPU (default: the model itself on the CPU)")
    p.add_argument("--frames", type=Path, metavar="DIR",
                   help="your frames too: the labelled BASEPROD layout (imgs/, depths/, thermals/) or raw frames"
                   " (rgb/, depth/, thermal/ paired by file stem, registered with the rig)")
    p.add_argument("--frames-limit", type=positive_int, metavar="N", help="the first N frames of --frames only")
    p.add_argument("--iterations", type=positive_int, default=20, metavar="N",
                   help="warm runs timed for p50/p99 (default %(default)s)")
    p.add_argument("--budget-ms", type=positive_float, metavar="MS",
                   help="latency budget: not fit when the warm p99 is above it (default: not checked)")
    add_calibration(p)
    p.add_argument("--json", type=Path, metavar="REPORT", help="write the full report here (.json), for a bug report")
    p.add_argument("-q", "--quiet", action="store_true", help="print the verdict line only")
    return p


@entry("omniunet-check")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(logging.WARNING)
    try:
        from ..check.run import CheckOptions, run_check, write_report

        if args.json is not None:
            check_output(args.json, (".json",), "--json")
            check_not_into({"--json": args.json}, {"MODEL": args.model, "--reference": args.reference,
                                                   "--frames": args.frames, "--calibration": args.calibration})
        report = run_check(CheckOptions(
            model=args.model, device=args.device, backend=args.backend, reference=args.reference, frames=args.frames,
            frames_limit=args.frames_limit, iterations=args.iterations, budget_ms=args.budget_ms,
            calibration=args.calibration))
        if args.json is not None:
            write_report(report, args.json)
    except (OmniUnetError, OSError) as exc:
        print(f"omniunet-check: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    lines = report.format().splitlines()
    if args.json is not None:
        lines.insert(-1, f"  report: {args.json}")
    print(lines[-1] if args.quiet else "\n".join(lines))  # the verdict is the last line
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
