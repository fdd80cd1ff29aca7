"""What every command-line tool of the project shares: the ``--device`` and ``--calibration``
arguments and the logging set-up (one format, on stderr). The CLIs of the exporter and the
benchmarks use it too."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..providers import DEVICE_CHOICES

#: The loggers of the three packages.
LOGGERS = ("omniunet_edge", "omniunet_export", "omniunet_bench")


def add_device(p: argparse.ArgumentParser, default: str = "auto") -> None:
    p.add_argument("--device", default=default, choices=DEVICE_CHOICES,
                   help="execution provider: auto = TensorRT, then CUDA, then CPU (default %(default)s)")


def add_calibration(p: argparse.ArgumentParser) -> None:
    p.add_argument("--calibration", type=Path, metavar="FILE",
                   help="camera rig calibration JSON (default: the MaRTA rig where the model has its size)")


def setup_logging(level: int = logging.INFO) -> None:
    """``LEVEL: message`` on stderr for the project's loggers; safe to call again."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        logger.setLevel(level)
        if not any(getattr(h, "_omniunet", False) for h in logger.handlers):
            handler = logging.StreamHandler(sys.stderr)
            handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
            handler._omniunet = True  # type: ignore[attr-defined]
            logger.addHandler(handler)
