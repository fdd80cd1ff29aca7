"""``omniunet-eval``: an exported model against a labelled set. Thin over :mod:`omniunet_edge.eval`.

Fails closed: the output paths (``--json``, ``--csv``, ``--confusion``), the set's layout and
its sensor folders are checked before the model is loaded; a sensor of ``--modalities``
whose folder (``depths/``, ``thermals/``) the set lacks is refused, not silently left out.
Every refusal is one line on stderr and exit status 1 (argument errors: 2). The report,
text and JSON, names the sensors fed and how many images the network used each in.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..contract import MODALITIES
from ..errors import InputError, OmniUnetError, one_line
from .common import (
    IMAGE_OUTPUTS,
    add_device,
    check_distinct,
    check_not_into,
    check_output,
    entry,
    positive_int,
    setup_logging,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omniunet-eval",
        description="Score an exported OmniUnet on a labelled set in the BASEPROD layout (imgs/<id>.png,"
        " depths/<id>d.csv, thermals/<id>t.csv, masks/<id>_mask.png) with the paper's metrics.",
    )
    p.add_argument("--model", type=Path, required=True, help="exported .onnx")
    p.add_argument("--data", type=Path, required=True, help="folder in the labelled BASEPROD layout")
    p.add_argument("--split", type=Path, help="file of image ids, one a line (default: every image)")
    p.add_argument("--modalities", default="rgb,depth,thermal",
                   help="sensors to feed, comma-separated (RUGD: rgb); a sensor given here must have its"
                   " folder in --data; default %(default)s")
    add_device(p)
    p.add_argument("--limit", type=positive_int, metavar="N", help="evaluate the first N images only (N >= 1)")
    p.add_argument("--json", type=Path, help="write every figure as JSON here (.json)")
    p.add_argument("--csv", type=Path, help="write the per-class table as CSV here (.csv)")
    p.add_argument("--confusion", type=Path, default=Path("confusion.png"),
                   help=f"confusion-matrix image ({', '.join(IMAGE_OUTPUTS)}; default %(default)s)")
    p.add_argument("--reliability", type=Path,
                   help=f"reliability-diagram image ({', '.join(IMAGE_OUTPUTS)}; default: beside --confusion,"
                   " <name>_reliability.png)")
    p.add_argument("--fit-confidence", action="store_true",
                   help="fit the confidence on this set (temperature, unknown threshold, out-of-distribution"
                   " statistics: omniunet_edge.confidence) and write a calibrated copy of the model to -o")
    p.add_argument("-o", "--output", type=Path, help="the calibrated copy's path (.onnx), with --fit-confidence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def parse_modalities(parser: argparse.ArgumentParser, text: str) -> tuple[str, ...]:
    modalities = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = set(modalities) - set(MODALITIES)
    if unknown or "rgb" not in modalities or len(set(modalities)) != len(modalities):
        parser.error(f"--modalities must include rgb and be among rgb, depth, thermal, each once; got {text!r}")
    return tuple(m for m in MODALITIES if m in modalities)


@entry("omniunet-eval")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    modalities = parse_modalities(parser, args.modalities)
    if args.reliability is None:
        args.reliability = args.confusion.with_name(f"{args.confusion.stem}_reliability{args.confusion.suffix}")
    if args.fit_confidence != (args.output is not None):
        parser.error("--fit-confidence and -o/--output go together: -o names the calibrated copy it writes")
    setup_logging(logging.WARNING)
    from ..eval.calibrate import FitSamples, fit, write_calibrated
    from ..eval.metrics import evaluate
    from ..eval.report import format_report, write_outputs
    from ..frames import LabelledSet
    from ..segmenter import Segmenter
    from ..session import OWN_PROCESS_FLUSH_DENORMALS

    progress = None if args.no_progress else _progress

    try:
        # Everything that can be refused without the model, before it is loaded.
        if args.json is not None:
            check_output(args.json, (".json",), "--json")
        if args.csv is not None:
            check_output(args.csv, (".csv",), "--csv")
        check_output(args.confusion, IMAGE_OUTPUTS, "--confusion")
        check_output(args.reliability, IMAGE_OUTPUTS, "--reliability")
        if args.output is not None:
            check_output(args.output, (".onnx",), "-o")
        outputs = {"--json": args.json, "--csv": args.csv, "--confusion": args.confusion,
                   "--reliability": args.reliability, "-o": args.output}
        check_distinct(outputs)
        check_not_into(outputs, {"--data": args.data, "--model": args.model, "--split": args.split})
        ds = LabelledSet(args.data)
        ds.ids(args.split)
        missing = ds.missing_folders(modalities)
        if missing:
            keep = ",".join(m for m in modalities if f"{m}s/" not in missing)
            raise InputError(f"{args.data} has no {' or '.join(missing)} folder for --modalities"
                             f" {','.join(modalities)}; to score without it, give --modalities {keep}")
        seg = Segmenter(args.model, device=args.device, backend=args.backend,
                        flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        samples = FitSamples() if args.fit_confidence else None
        ev = evaluate(seg, args.data, split=args.split, modalities=modalities, limit=args.limit, progress=progress,
                      fit_samples=samples)
        if samples is not None:
            fitted = fit(samples, seg.info.n_classes)
            write_calibrated(args.model, args.output, fitted.fit)
            ev.confidence_fit = {**fitted.to_dict(), "output": str(args.output)}
        extra = {"model": str(args.model), "data": str(args.data), "model_modalities": list(seg.info.modalities),
                 "providers": seg.providers, "untrained": seg.info.untrained}
        write_outputs(ev, json_path=args.json, csv_path=args.csv, confusion_path=args.confusion, extra=extra,
                      reliability_path=args.reliability)
    except (OmniUnetError, OSError) as exc:  # OSError: a write below the library's own checks
        print(f"omniunet-eval: {one_line(str(exc), 4000)}", file=sys.stderr)
        return 1
    print(format_report(ev))
    if ev.confidence_fit is not None:
        f = ev.confidence_fit
        print(f"\nconfidence fit on {f['frames']} frames, {f['pixels']} pixels: temperature {f['temperature']:.4g},"
              f" unknown below {f['unknown_below']:.2f}, out-of-distribution score above {f['ood_threshold']:.3g};"
              f" NLL {f['nll_uncalibrated']:.4f} -> {f['nll']:.4f}; wrote {args.output}")
    print(f"\nconfusion matrix: {args.confusion}; reliability diagram: {args.reliability}"
          + (f"; JSON: {args.json}" if args.json else "")
          + (f"; CSV: {args.csv}" if args.csv else ""))
    return 0


def _progress(ids):
    from tqdm import tqdm

    return tqdm(ids, desc="omniunet-eval", unit="img", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
