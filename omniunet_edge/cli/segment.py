"""``omniunet-segment``: frames in, coloured terrain map out. Thin over :class:`~omniunet_edge.Segmenter`.

With no frames it runs on the built-in synthetic sample; with no model it uses a cached
untrained export, made through ``omniunet-export`` when the export extra is installed.

Fails closed: the output paths (``-o``, ``--figure``) are checked first (extension, folder,
not the same file twice), then the calibration and the frames are read, and only then is the
model loaded; every refusal is one line on stderr and exit status 1 (argument errors: 2).
Images are written atomically.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

from ..confidence import summary as confidence_summary
from ..eval.figure import stamp_untrained
from ..replay.folder import class_fractions
from ..errors import InputError, ModelError, OmniUnetError, one_line
from ..frames import read_frame
from . import replay
from .common import (
    IMAGE_OUTPUTS,
    add_calibration,
    add_device,
    check_distinct,
    check_not_into,
    check_output,
    default_model,
    entry,
    positive_float,
    setup_logging,
    write_atomic,
)

log = logging.getLogger("omniunet_edge")
#: What ``-o`` may be: a coloured map (image) or the arrays (``Segmentation.save``).
MAP_OUTPUTS = (*IMAGE_OUTPUTS, ".npz")
DEFAULT_OUTPUT = Path("terrain.png")


def write_image(image: np.ndarray, out: Path) -> Path:
    """An (H, W, 3) RGB uint8 image, encoded by its extension and written atomically."""
    try:
        ok, data = cv2.imencode(out.suffix.lower(), np.ascontiguousarray(image[..., ::-1]))
    except cv2.error:  # no encoder for the extension (check_output refuses those first)
        ok = False
    if not ok:
        raise InputError(f"cannot encode {out} as {out.suffix}")
    return write_atomic(make_parent(out), data.tobytes())


def write_figure(seg, result, frames, registered: bool, mask: Path | None, out: Path, mark=lambda image: image) -> Path:
    """The side-by-side figure of one segmented frame (see :mod:`omniunet_edge.eval.figure`)."""
    from ..eval.figure import side_by_side
    from ..frames import read_mask

    gt = read_mask(mask, seg.info.classes) if mask else None
    if gt is not None and gt.shape != result.labels.shape:
        raise InputError(f"mask {mask} is {gt.shape[0]}x{gt.shape[1]}; the map is {result.labels.shape[0]}x{result.labels.shape[1]}")
    image = side_by_side(seg.prepare(*frames, registered=registered), result, gt)
    return write_image(mark(image), out)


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
    p.add_argument("--depth-scale", type=positive_float, default=0.001,
                   help="metres per unit of uint16 depth (default %(default)s)")
    p.add_argument("-o", "--output", type=Path,
                   help=f"output: the coloured map ({', '.join(IMAGE_OUTPUTS)}) or its arrays (.npz), default"
                   f" {DEFAULT_OUTPUT}; with --frames a folder, with --bag a bag")
    p.add_argument("--overlay", action="store_true", help="write the map blended over the RGB frame (an image -o)")
    p.add_argument("--json", action="store_true", help="print the result summary as JSON")
    p.add_argument("--figure", type=Path, help="also write a side-by-side PNG: RGB, thermal, prediction (and --mask), legend")
    p.add_argument("--mask", type=Path, help="ground-truth mask for --figure (class-index or class-colour PNG)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (--frames, --bag)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --frames -o folder (its maps and summary.json of the same names"
                   " are replaced) and replace an existing --video; without it both are refused (a one-frame -o"
                   " file is always replaced; a bag output is always new)")
    replay.add_arguments(p)
    return p


def check_outputs(args: argparse.Namespace) -> None:
    """Every output path, before the calibration, the frames and the model are read."""
    if replay.wanted(args):
        replay.check_outputs(args)
        return
    args.output = args.output or DEFAULT_OUTPUT
    _check_new_output(args.output, IMAGE_OUTPUTS if args.overlay else MAP_OUTPUTS,
                      "--overlay -o" if args.overlay else "-o")
    if args.figure is not None:
        _check_new_output(args.figure, IMAGE_OUTPUTS, "--figure")
    check_distinct({"-o": args.output, "--figure": args.figure})
    check_not_inputs(args)
    if args.mask is not None and not (args.mask.exists() or args.mask.is_symlink()):
        raise InputError(f"mask file {args.mask} does not exist")


def _check_new_output(path: Path, extensions, what: str) -> None:
    """:func:`check_output`, where the output's folder may be missing: it is then made when
    the output is written (:func:`make_parent`), so here only whether it can be (not below
    a file, not in a read-only place) is checked, and nothing is made before the run."""
    from ..files import FileRefused, check_output_place

    if path.parent.is_dir() or path.suffix.lower() not in extensions:
        check_output(path, extensions, what)
        return
    try:
        check_output_place(path, "file")
    except FileRefused as exc:
        raise InputError(f"{what} {path} {exc.reason}") from None


def make_parent(path: Path) -> Path:
    """The missing folders above an output, made as it is written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{path}: cannot make its folder: {exc.strerror or exc}") from None
    return path


def check_not_inputs(args: argparse.Namespace) -> None:
    """Refuse an output that resolves onto an input file (``-o rgb.png --rgb rgb.png``)."""
    check_not_into({"-o": args.output, "--figure": args.figure},
                   {"--rgb": args.rgb, "--depth": args.depth, "--thermal": args.thermal, "--mask": args.mask,
                    "--model": args.model, "--calibration": args.calibration})


@entry("omniunet-segment", kept="a folder replay keeps its maps, its summary.json marked incomplete")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.mask is not None and args.figure is None:
        parser.error("--mask is drawn in the --figure; give --figure too")
    if args.registered and args.rgb is None and args.depth is None and args.thermal is None and not args.frames:
        parser.error("--registered describes frames given with --rgb/--depth/--thermal; the synthetic sample is raw")
    setup_logging(logging.INFO)
    from ..calibration import Calibration

    try:
        check_outputs(args)
        calibration = Calibration.load(args.calibration) if args.calibration else None
        if replay.wanted(args):
            model = args.model or default_model()
            seg = _segmenter(model, args, calibration)
            if args.bag is not None and seg.calibration is None:
                raise InputError(f"no calibration for a {seg.size[0]}x{seg.size[1]} model: a bag holds raw frames,"
                                 " give --calibration FILE (a rig that crops to that size)")
            return replay.run(args, seg, None if args.no_progress else _progress)
        given = not (args.rgb is None and args.depth is None and args.thermal is None)
        if given:
            if args.rgb is None:
                raise InputError("--rgb is required when frames are given")
            rgb = read_frame(args.rgb, "rgb")
            depth = read_frame(args.depth, "depth") if args.depth else None
            thermal = read_frame(args.thermal, "thermal") if args.thermal else None
        model = args.model or default_model()
        seg = _segmenter(model, args, calibration)
        source = "files"
        if not given:
            from ..sample import SYNTHETIC_NOTE, synthetic_scene

            if seg.calibration is None:
                raise ModelError("the synthetic sample needs a calibration matching the model (--calibration)")
            frames = synthetic_scene(seg.calibration)
            rgb, depth, thermal, source = frames.rgb, frames.depth, frames.thermal, SYNTHETIC_NOTE
            log.info("no frames given: using the %s", SYNTHETIC_NOTE)
        if not args.registered and seg.calibration is None:
            raise InputError(f"no calibration for a {seg.size[0]}x{seg.size[1]} model: give --calibration FILE (a rig"
                             " that crops to that size), or --registered for frames already registered and cropped")
        run = seg.segment_registered if args.registered else seg.segment
        try:
            result = run(rgb, depth, thermal)
        except InputError as exc:
            raise _registered_hint(exc, rgb, seg.size) if given and not args.registered else exc from None
        mark = stamp_untrained if seg.info.untrained else (lambda image: image)
        if args.overlay:
            base = rgb if args.registered or seg.calibration is None else rgb[:, seg.calibration.crop[0]:seg.calibration.crop[1]]
            write_image(mark(result.overlay(np.ascontiguousarray(base))), args.output)
        elif args.output.suffix.lower() != ".npz":
            write_image(mark(result.colorize()), args.output)
        else:
            result.save(make_parent(args.output))
        if args.figure:
            write_figure(seg, result, (rgb, depth, thermal), args.registered, args.mask, args.figure, mark)
    except (OmniUnetError, OSError) as exc:  # OSError: a write below the library's own checks
        print(f"omniunet-segment: {one_line(str(exc), 4000)}", file=sys.stderr)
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
        "class_fractions": class_fractions(result),
        **confidence_summary(result),
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        untrained = "UNTRAINED model, random weights: the map is meaningless; " if seg.info.untrained else ""
        print(f"wrote {args.output} ({untrained}{source}; modalities {', '.join(result.modalities)})")
        if result.flags:
            print("flags: " + ", ".join(f"{k}={v}" for k, v in result.flags.items()))
        print("timings ms: " + ", ".join(f"{k} {v:.1f}" for k, v in result.timings.items()))
    return 0


def _segmenter(model: Path, args: argparse.Namespace, calibration):
    """The Segmenter of ``model`` with ``--calibration``, else the built-in rig of its size
    (MaRTA at 720x900, the small test rig at 72x104), as omniunet-check, -bench and -soak
    choose it."""
    from ..sample import rig_for_model
    from ..segmenter import Segmenter
    from ..session import OWN_PROCESS_FLUSH_DENORMALS

    return Segmenter(model, device=args.device, backend=args.backend, calibration=calibration or rig_for_model(model),
                     depth_scale=args.depth_scale, flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)


def _registered_hint(exc: InputError, rgb, size: tuple[int, int]) -> InputError:
    """A raw-size refusal of frames that are the model's size says --registered: frames
    already registered and cropped (BASEPROD's) are told from raw ones by that flag alone."""
    if tuple(getattr(rgb, "shape", ())[:2]) != tuple(size):
        return exc
    return InputError(f"{exc}; a {size[0]}x{size[1]} frame is the model's input size: if the frames are already"
                      " registered and cropped (the BASEPROD layout), give --registered")


def _progress(items):
    from tqdm import tqdm

    return tqdm(items, desc="omniunet-segment", unit="frame", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
