"""``omniunet-serve``: keep one Segmenter warm behind a Unix socket (see :mod:`omniunet_edge.serve`).
``--prebuild`` only loads the model and runs it once, so a TensorRT engine is built into
the cache ($OMNIUNET_CACHE) before the rover needs its first frame."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from ..errors import OmniUnetError
from .common import add_calibration, add_device, setup_logging


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="omniunet-serve", description=__doc__.split("\n\n")[0].strip("`"))
    p.add_argument("--model", type=Path, required=True, help="exported .onnx")
    p.add_argument("--socket", type=Path, default=Path("/run/omniunet/omniunet.sock"), help="default %(default)s")
    add_device(p)
    add_calibration(p)
    p.add_argument("--deadline-ms", type=float, help="default per-frame deadline")
    p.add_argument("--prebuild", action="store_true", help="build/load the engine, run once, exit")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(logging.INFO)
    from ..calibration import Calibration
    from ..segmenter import Segmenter
    from ..serve.server import serve

    try:
        cal = Calibration.load(args.calibration) if args.calibration else None
        seg = Segmenter(args.model, device=args.device, calibration=cal, deadline_ms=args.deadline_ms)
        if args.prebuild:
            first = seg.warmup()
            again = seg.warmup()
            print(f"omniunet-serve: {args.model.name} ready on {seg.providers[0]}: first run {first:.0f} ms,"
                  f" second {again:.0f} ms")
            return 0
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        serve(seg, args.socket, stop)
    except (OmniUnetError, OSError) as exc:  # OSError: the socket path cannot be bound
        print(f"omniunet-serve: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
