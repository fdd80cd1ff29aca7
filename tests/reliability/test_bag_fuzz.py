"""Bags from rosbags' writer damaged at random by bytes (cut, garbled runs, flipped bytes,
zeroed blocks), a fixed seed: every one replays (damage skipped and counted) or is refused
in one line with nothing written, never another exception and never a warning."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION

pytest.importorskip("rosbags")
from omniunet_edge.replay.bag import replay_bag  # noqa: E402

from ..replay.test_bag import scenes  # noqa: E402
from ..replay.test_bag_damage import make_bag, storage_file  # noqa: E402

VARIANTS = 8


def damaged(data: bytes, rng: np.random.Generator, kind: int) -> bytes:
    a = int(rng.integers(0, len(data)))
    if kind == 0:
        return data[:a]
    if kind == 1:
        n = int(rng.integers(1, 5000))
        return data[:a] + bytes(rng.integers(0, 256, n, dtype=np.uint8)) + data[a + n:]
    if kind == 2:
        b = bytearray(data)
        for i in rng.integers(0, len(b), 20):
            b[int(i)] = int(rng.integers(0, 256))
        return bytes(b)
    return data[:a] + b"\0" * 4096 + data[a + 4096:]


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_randomly_damaged_bags(tmp_path, small_onnx, storage):
    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    good = make_bag(tmp_path / "good", storage, scenes(4))
    data = storage_file(good).read_bytes()
    rng = np.random.default_rng(7)
    seen = {"replayed": 0, "refused": 0}
    for k in range(VARIANTS):
        bag = tmp_path / f"bag{k}"
        shutil.copytree(good, bag)
        storage_file(bag).write_bytes(damaged(data, rng, k % 4))
        out = tmp_path / f"out{k}"
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            try:
                summary = replay_bag(seg, bag, out)
            except InputError as exc:
                assert "\n" not in str(exc) and str(bag) in str(exc) and not out.exists()
                seen["refused"] += 1
                continue
        assert summary.complete and summary.segmented + len(summary.failed) == summary.synchronised
        seen["replayed"] += 1
    assert seen["refused"] >= 1  # the damage reached the storage at least once
