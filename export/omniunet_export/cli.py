"""``omniunet-export``: checkpoint -> verified ONNX. Thin over :func:`exporter.export_onnx`.

Imports torch only after the arguments are parsed, so ``--help`` works without it.

INT8 options (``--int8-search/--no-int8-search``, ``--int8-max-reverted``, ``--int8-budget-s``)
pass through to :func:`precision.lower_precision` (see :mod:`int8`). ``--min-agreement`` is a
fraction (0.99 for 99 %), refused at parsing outside (0, 1].

``--calibration DIR`` is the deprecated spelling of ``--int8-frames DIR`` (kept for one
release: it parses to the same option and prints one deprecation line on stderr).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from omniunet_edge.contract import DEFAULT_HEIGHT, DEFAULT_OPSET, DEFAULT_WIDTH, PRECISIONS
from omniunet_edge.cli.common import entry, setup_logging
from omniunet_edge.errors import OmniUnetError


def _fraction(text: str) -> float:
    """``--min-agreement``: a fraction in (0, 1] (:func:`precision.check_min_agreement`, the one rule)."""
    try:
        from .precision import check_min_agreement
    except ImportError:  # no export extra: main says so once the arguments are parsed
        return float(text)
    try:
        return check_min_agreement(float(text))  # type: ignore[return-value]
    except (ValueError, OmniUnetError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _seconds(text: str) -> float:
    """``--int8-budget-s``: seconds, at least 0 (``inf``: no budget)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seconds expected, got {text!r}") from None
    if not v >= 0:
        raise argparse.ArgumentTypeError(f"a budget is at least 0 seconds (inf: none), got {text}")
    return v


class _DeprecatedAlias(argparse.Action):
    """Stores like the option it stands for (same ``dest``) and warns once on stderr."""

    def __init__(self, option_strings, dest, replacement: str, **kwargs) -> None:
        self.replacement = replacement
        self.warned = False
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        if not self.warned:
            self.warned = True
            print(f"{parser.prog}: warning: {option_string} is deprecated and will be removed in the next"
                  f" release; use {self.replacement}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def _default_budget() -> str:
    try:
        from .int8 import DEFAULT_BUDGET_S  # onnx and numpy, not torch
    except ImportError:
        return "the export's"
    return f"{DEFAULT_BUDGET_S:g}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omniunet-export",
        description="Export an OmniUnet checkpoint (plain state_dict of the published training code)"
        " to a fixed-size, self-contained ONNX file, verified against PyTorch.",
    )
    p.add_argument("checkpoint", nargs="?", type=Path, help="checkpoint (.pt/.pth); omit with --untrained")
    p.add_argument("-o", "--output", type=Path, help="output .onnx (default: next to the checkpoint)")
    p.add_argument("--height", type=int, default=DEFAULT_HEIGHT, help="input height (default %(default)s)")
    p.add_argument("--width", type=int, default=DEFAULT_WIDTH, help="input width (default %(default)s)")
    p.add_argument("--classes", type=Path, help="class file, one 'index name r g b [cost]' a line (default: BASEPROD)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset (default %(default)s)")
    p.add_argument("--no-verify", action="store_true", help="skip the ONNX Runtime vs PyTorch comparison")
    p.add_argument("--untrained", action="store_true", help="no checkpoint: published architecture, seeded random weights")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32",
                   help="int8: static QDQ calibrated on frames; fp16: for CUDA/TensorRT (default %(default)s)")
    p.add_argument("--int8-frames", type=Path, metavar="DIR",
                   help="labelled frames (BASEPROD layout) to calibrate INT8 and measure agreement on (default: synthetic scenes)")
    p.add_argument("--evidence-frames", type=Path, metavar="DIR",
                   help="labelled frames (BASEPROD layout) to record beside the model: device='auto' judges bf16, f16"
                        " and other engines on them at load (default: the --int8-frames; none: the runtime stays f32)")
    p.add_argument("--calibration", dest="int8_frames", type=Path, metavar="DIR", action=_DeprecatedAlias,
                   replacement="--int8-frames",
                   help="deprecated alias of --int8-frames, removed in the next release")
    p.add_argument("--int8-symmetric", action="store_true", help="INT8 activations with zero point 0 (TensorRT)")
    p.add_argument("--min-agreement", type=_fraction, metavar="FRACTION",
                   help="label agreement with FP32 to require, a fraction in (0, 1]: 0.99 for 99 %%"
                        " (default: int8 0.99, fp16 0.995)")
    p.add_argument("--int8-search", action=argparse.BooleanOptionalAction, default=True,
                   help="when the fully quantised INT8 graph misses --min-agreement, NNCF's accuracy control returns"
                        " the ops that cost most labels to FP32 until it holds (default: on)")
    p.add_argument("--int8-max-reverted", type=int, metavar="N",
                   help="at most N ops back in FP32 (default: half the quantised ones)")
    p.add_argument("--int8-budget-s", type=_seconds, metavar="S",
                   help="seconds the INT8 lowering (calibration and search) may take before the search stops with"
                        " the best graph so far, which the gate takes or refuses (default: %s; inf: none)" % _default_budget())
    p.add_argument("--keep-fp32", type=Path, metavar="FP32.onnx",
                   help="with --precision int8/fp16: also keep the verified FP32 graph here (omniunet-check's"
                        " --reference), so the checkpoint is not exported twice")
    p.add_argument("--check-tensorrt", action="store_true",
                   help="report the graph's TensorRT 10 readiness (given an .onnx: check it only, no export)")
    p.add_argument(
        "--extra-modality",
        choices=("depth", "thermal"),
        help="sensor of the one extra tokenizer of a max_channels=4 checkpoint",
    )
    return p


def default_output(args: argparse.Namespace) -> Path:
    tag = "" if args.precision == "fp32" else f"_{args.precision}"
    if args.untrained:
        return Path(f"omniunet_untrained_{args.height}x{args.width}{tag}.onnx")
    return args.checkpoint.with_name(f"{args.checkpoint.stem}_{args.height}x{args.width}{tag}.onnx")


@entry("omniunet-export")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.check_tensorrt and args.checkpoint is not None and args.checkpoint.suffix.lower() == ".onnx":
        return check_only(args.checkpoint)
    if (args.checkpoint is None) == (not args.untrained):
        parser.error("give a CHECKPOINT or --untrained (exactly one)")
    setup_logging(logging.INFO)
    try:
        from .exporter import export_onnx
    except ImportError as exc:
        print(f"omniunet-export: needs the export extra (pip install '.[export]' in the omniunet-edge checkout): {exc}", file=sys.stderr)
        return 1
    out = args.output or default_output(args)
    t0 = time.perf_counter()
    try:
        path = export_onnx(
            args.checkpoint,
            out,
            height=args.height,
            width=args.width,
            classes=args.classes,
            opset=args.opset,
            verify=not args.no_verify,
            untrained=args.untrained,
            extra_modality=args.extra_modality,
            precision=args.precision,
            int8_frames=args.int8_frames,
            int8_symmetric=args.int8_symmetric,
            min_agreement=args.min_agreement,
            int8_search=args.int8_search,
            int8_max_reverted=args.int8_max_reverted,
            int8_budget_s=args.int8_budget_s,
            keep_fp32=args.keep_fp32,
            evidence_frames=args.evidence_frames,
        )
    except OmniUnetError as exc:
        print(f"omniunet-export: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    return check_only(path) if args.check_tensorrt else 0


def check_only(path: Path) -> int:
    """Print the TensorRT readiness report; 0 when ready, 1 when not (or unreadable)."""
    try:
        from .tensorrt_check import check_tensorrt
    except ImportError as exc:
        print(f"omniunet-export: needs the export extra (pip install '.[export]' in the omniunet-edge checkout): {exc}", file=sys.stderr)
        return 1
    try:
        report = check_tensorrt(path)
    except OmniUnetError as exc:
        print(f"omniunet-export: {exc}", file=sys.stderr)
        return 1
    print(report.format())
    return 0 if report.ready else 1


if __name__ == "__main__":
    sys.exit(main())
