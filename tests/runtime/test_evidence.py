"""What "carries information" means (omniunet_edge.evidence): a sensor varies over valid
pixels, frames differ, maps are not near-uniform, constant or single-label."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge.evidence import (
    MIN_CONFIDENCE_STD,
    NEAR_UNIFORM,
    frame_evidence,
    map_information,
    sensor_state,
)


def scene(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {"rgb": rng.integers(0, 256, (36, 52, 3), dtype=np.uint8),
            "depth": rng.uniform(0.5, 8.0, (36, 52)), "thermal": rng.uniform(-10, 40, (36, 52))}


@pytest.mark.parametrize("name, frame, state", [
    ("rgb", None, "missing"),
    ("rgb", np.zeros((0, 0, 3), np.uint8), "missing"),
    ("rgb", np.zeros((8, 8, 3), np.uint8), "constant"),
    ("rgb", np.full((8, 8, 3), 200, np.uint8), "constant"),
    ("depth", np.zeros((8, 8)), "invalid"),  # 0 is no depth
    ("depth", np.full((8, 8), np.nan), "invalid"),
    ("depth", np.full((8, 8), 2.0), "constant"),
    ("thermal", np.full((8, 8), np.nan), "invalid"),
    ("thermal", np.full((8, 8), 21.5), "constant"),
    ("thermal", np.where(np.eye(8, dtype=bool), np.arange(8.0)[:, None] + 20, np.nan), "varies"),  # 12.5 % valid
    ("thermal", np.where(np.eye(16, dtype=bool)[:, :16], 30.0, np.nan)[:, :8], "invalid"),
])
def test_sensor_state(name, frame, state):
    assert sensor_state(name, frame) == state


def test_distinct_frames_and_sensor_counts():
    frames = [scene(1), scene(1), scene(2)]
    frames[2]["thermal"] = np.full((36, 52), np.nan)
    ev = frame_evidence(frames)
    assert (ev.frames, ev.distinct) == (3, 2)
    assert ev.varied == {"rgb": 3, "depth": 3, "thermal": 2} and ev.not_varied == {"thermal": {"invalid": 1}}
    assert ev.refusal() is None
    noisy = dict(scene(1), rgb=np.clip(scene(1)["rgb"].astype(int) + 1, 0, 255).astype(np.uint8))
    assert frame_evidence([scene(1), noisy]).distinct == 2  # one level everywhere is another frame


def test_refusals_name_what_is_missing():
    same = frame_evidence([scene(3)] * 5)
    assert same.refusal() == ("the frames carry no evidence: 1 distinct frame (at least 2 needed) (5 frames, 1"
                              " distinct; rgb varied in 5, depth in 5, thermal in 5)")
    no_thermal = [dict(scene(k), thermal=None) for k in range(3)]
    ev = frame_evidence(no_thermal)
    assert ev.refusal().startswith("the frames carry no evidence: thermal never varied")
    assert ev.refusal(("rgb", "depth")) is None  # a model that reads no thermal needs none


def test_map_information():
    counts = [100, 50, 0, 0, 0, 0, 0, 0]
    assert map_information(counts, 0.6, 0.2) is None
    assert map_information(counts, NEAR_UNIFORM / 8 - 1e-3, 0.2).startswith("the softmax is near uniform")
    assert map_information(counts, 0.6, MIN_CONFIDENCE_STD / 2).startswith("the confidence never varies")
    assert map_information([0, 0, 150, 0, 0, 0, 0, 0], 0.6, 0.2) == "one label (2) on every pixel"
    assert map_information([0] * 8, 0.6, 0.2) is None and map_information(counts, None, None) is None
