"""``omniunet-eval``: an exported model against a labelled set. Thin over :mod:`omniunet_edge.eval`."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..contract import MODALITIES
from ..errors import OmniUnetError
from .common import add_device, setup_logging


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
                   help="sensors to feed, comma-separated (RUGD: rgb); default %(default)s")
    add_device(p)
    p.add_argument("--limit", type=int, help="evaluate the first N images only")
    p.add_argument("--json", type=Path, help="write every figure as JSON here")
    p.add_argument("--csv", type=Path, help="write the per-class table as CSV here")
    p.add_argument("--confusion", type=Path, default=Path("confusion.png"),
                   help="confusion-matrix PNG (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(logging.WARNING)
    from ..eval.metrics import evaluate
    from ..eval.report import format_report, write_outputs
    from ..segmenter import Segmenter

    modalities = tuple(m.strip() for m in args.modalities.split(",") if m.strip())
    unknown = set(modalities) - set(MODALITIES)
    if unknown or "rgb" not in modalities:
        print(f"omniunet-eval: --modalities must include rgb and be among rgb, depth, thermal; got {args.modalities}",
              file=sys.stderr)
        return 2
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        def progress(ids):
            return tqdm(ids, desc="omniunet-eval", unit="img", file=sys.stderr)

    try:
        seg = Segmenter(args.model, device=args.device)
        ev = evaluate(seg, args.data, split=args.split, modalities=modalities, limit=args.limit, progress=progress)
        extra = {"model": str(args.model), "data": str(args.data), "modalities": list(modalities),
                 "providers": seg.providers, "untrained": seg.info.untrained}
        write_outputs(ev, json_path=args.json, csv_path=args.csv, confusion_path=args.confusion, extra=extra)
    except OmniUnetError as exc:
        print(f"omniunet-eval: {exc}", file=sys.stderr)
        return 1
    print(format_report(ev))
    print(f"\nconfusion matrix: {args.confusion}" + (f"; JSON: {args.json}" if args.json else "")
          + (f"; CSV: {args.csv}" if args.csv else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
