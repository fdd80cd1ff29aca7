"""``omniunet-segment``: frames in, coloured terrain map out. Thin over :class:`~omniunet_edge.Segmenter`.

With no frames it runs on the built-in synthetic sample; with no model it uses a cached
untrained export, made through ``omniunet-export`` when the export extra is installed.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

from ..cache import ensure_untrained_model
from ..errors import InputError, ModelError, OmniUnetError
from ..frames import read_frame
from .common import add_calibration, add_device, setup_logging

log = logging.getLogger("omniunet_edge")


def write_figure(seg, result, frames, registered: bool, mask: Path | None, out: Path) -> Path:
    """The side-by-side figure of one segmented frame (see :mod:`omniunet_edge.eval.figure`)."""
    from ..eval.figure import side_by_side
    from ..frames import read_mask

    gt = read_mask(mask, seg.info.classes) if mask else None
    if gt is not None and gt.shape != result.labels.shape:
        raise InputError(f"mask {mask} is {gt.shape[0]}x{gt.shape[1]}; the map is {result.labels.shape[0]}x{result.labels.shape[1]}")
    image = side_by_side(seg.prepare(*frames, registered=registered), result, gt)
    if not cv2.imwrite(str(out), image[..., ::-1]):
        raise InputError(f"cannot write {out}")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="omniunet-segment",
        description="Segment terrain from RGB, depth and thermal frames with an exported OmniUnet."
        " Without frames, runs on a built-in synthetic sample scene.",
    )
    p.add_argument("--model", type=Path, help="exported .onnx (default: a cached untrained export)")
    p.add_argument("--rgb", type=Path, help="RGB image (PNG/JPG/NPY)")
    p.add_argument("--depth", type=Path, help="depth: CSV/NPY metres, or 16-bit PNG (x --depth-scale)")
    p.add_argument("--thermal", type=Path, help="thermal: CSV/NPY Celsius")
    p.add_argument("--registered", action="store_true", help="frames are already registered and cropped (BASEPROD layout)")
    add_device(p)
    add_calibration(p)
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per unit of uint16 depth (default %(default)s)")
    p.add_argument("-o", "--output", type=Path, default=Path("terrain.png"), help="output image (default %(default)s)")
    p.add_argument("--overlay", action="store_true", help="write the map blended over the RGB frame")
    p.add_argument("--json", action="store_true", help="print the result summary as JSON")
    p.add_argument("--figure", type=Path, help="also write a side-by-side PNG: RGB, thermal, prediction (and --mask), legend")
    p.add_argument("--mask", type=Path, help="ground-truth mask for --figure (class-index or class-colour PNG)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(logging.INFO)
    from ..calibration import Calibration
    from ..segmenter import Segmenter

    try:
        calibration = Calibration.load(args.calibration) if args.calibration else None
        model = args.model or ensure_untrained_model()
        seg = Segmenter(model, device=args.device, calibration=calibration, depth_scale=args.depth_scale)
        source = "files"
        if args.rgb is None and args.depth is None and args.thermal is None:
            from ..sample import SYNTHETIC_NOTE, synthetic_scene

            if seg.calibration is None:
                raise ModelError("the synthetic sample needs a calibration matching the model (--calibration)")
            frames = synthetic_scene(seg.calibration)
            rgb, depth, thermal, source = frames.rgb, frames.depth, frames.thermal, SYNTHETIC_NOTE
            log.info("no frames given: using the %s", SYNTHETIC_NOTE)
        else:
            if args.rgb is None:
                raise InputError("--rgb is required when frames are given")
            rgb = read_frame(args.rgb, "rgb")
            depth = read_frame(args.depth, "depth") if args.depth else None
            thermal = read_frame(args.thermal, "thermal") if args.thermal else None
        run = seg.segment_registered if args.registered else seg.segment
        result = run(rgb, depth, thermal)
        if args.overlay:
            base = rgb if args.registered or seg.calibration is None else rgb[:, seg.calibration.crop[0]:seg.calibration.crop[1]]
            image = result.overlay(np.ascontiguousarray(base))
            if not cv2.imwrite(str(args.output), image[..., ::-1]):
                raise InputError(f"cannot write {args.output}")
        else:
            result.save(args.output)
        if args.figure:
            write_figure(seg, result, (rgb, depth, thermal), args.registered, args.mask, args.figure)
    except OmniUnetError as exc:
        print(f"omniunet-segment: {exc}", file=sys.stderr)
        return 1
    summary = {
        "output": str(args.output),
        "figure": str(args.figure) if args.figure else None,
        "source": source,
        "model": str(model),
        "untrained": seg.info.untrained,
        "providers": seg.providers,
        "modalities": list(result.modalities),
        "flags": result.flags,
        "timings_ms": {k: round(v, 2) for k, v in result.timings.items()},
        "class_fractions": {
            c.name: round(float(np.mean(result.labels == c.index)), 4) for c in result.classes
        },
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"wrote {args.output} ({source}; modalities {', '.join(result.modalities)})")
        if result.flags:
            print("flags: " + ", ".join(f"{k}={v}" for k, v in result.flags.items()))
        print("timings ms: " + ", ".join(f"{k} {v:.1f}" for k, v in result.timings.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
