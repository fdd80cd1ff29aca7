"""Shared fixtures. Exports are slow (tens of seconds for the published architecture), so
each one is made once per test run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data"
REFERENCE = DATA / "reference"
FIXTURE_SIZES = ((128, 160), (360, 450))
#: A reduced architecture for fast tests: same structure, five stages, narrow and shallow.
SMALL = dict(embed_dim=16, depths=(2, 2, 2, 2, 2), num_heads=(1, 2, 2, 4, 4))
SMALL_SIZE = (72, 104)


def reference_logits(h: int, w: int) -> np.ndarray:
    return np.load(REFERENCE / f"logits_{h}x{w}.npy")


def reference_labels(h: int, w: int) -> np.ndarray:
    return np.load(REFERENCE / f"labels_{h}x{w}.npy")


def manifest() -> dict:
    return json.loads((REFERENCE / "state_dict_manifest.json").read_text())
