"""The replays' summaries and the bag's /diagnostics carry the stream rules' flags
(omniunet_edge.health), and each input is a stream of its own: a real Segmenter on the small
export, frames written to disk (a raw folder, a rosbag2 bag) and read back."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from omniunet_edge.replay.folder import replay_folder
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION

STILL = [synthetic_scene(SMALL_CALIBRATION, seed=k) for k in range(6)]
#: A thermal camera stuck on its first frame.
STUCK = STILL[0].thermal


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def stuck_folder(root, n: int) -> None:
    """rgb/<id>.png, depth/<id>.png (16-bit mm), thermal/<id>.npy: a still rover whose
    thermal frame is the same in every file."""
    for sub in ("rgb", "depth", "thermal"):
        (root / sub).mkdir(parents=True)
    for i, s in enumerate(STILL[:n]):
        cv2.imwrite(str(root / "rgb" / f"f{i:03d}.png"), s.rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"f{i:03d}.png"), np.round(s.depth * 1000).astype(np.uint16))
        np.save(root / "thermal" / f"f{i:03d}.npy", STUCK)


def test_a_folder_summary_names_the_stuck_camera_and_each_folder_is_a_new_stream(tmp_path, seg):
    """Six frames with one thermal frame: frames 5 and 6 are ``thermal_stuck`` 5 and 6 in the
    summary (and summary.json), counted under ``flags``. A second folder replayed by the same
    Segmenter starts a new stream: its 4 frames of that thermal frame carry nothing (the 7th
    to 10th repeats had it gone on)."""
    stuck_folder(tmp_path / "a", 6)
    summary = replay_folder(seg, tmp_path / "a", tmp_path / "out_a")
    assert [r["flags"] for r in summary["per_frame"]] == [{}] * 4 + [{"thermal_stuck": 5}, {"thermal_stuck": 6}]
    assert summary["flagged"] == 2 and summary["flags"] == {"thermal_stuck": 2}
    assert json.loads((tmp_path / "out_a" / "summary.json").read_text())["flags"] == {"thermal_stuck": 2}
    stuck_folder(tmp_path / "b", 4)
    again = replay_folder(seg, tmp_path / "b", tmp_path / "out_b")
    assert [r["flags"] for r in again["per_frame"]] == [{}] * 4 and again["flags"] == {}


def test_a_bag_summary_and_its_diagnostics_name_the_stuck_camera(tmp_path, seg):
    """The same stream as a bag: the summary counts ``thermal_stuck`` on 2 sets, and the
    /diagnostics of sets 5 and 6 are WARN "degraded input: thermal_stuck" with
    ``flag_thermal_stuck`` 5 and 6; sets 1-4 are OK. A second replay of the bag starts anew."""
    pytest.importorskip("rosbags")
    from omniunet_edge.replay.bag import replay_bag

    from .test_bag import DIAG, read_bag, write_bag

    frames = [type(s)(rgb=s.rgb, depth=s.depth, thermal=STUCK) for s in STILL]
    write_bag(tmp_path / "in", "sqlite3", frames)
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out")
    assert summary.segmented == 6 and summary.flagged == 2 and summary.flags == {"thermal_stuck": 2}
    assert summary.to_dict()["flags"] == {"thermal_stuck": 2}
    statuses = [d.status[0] for _, d in read_bag(tmp_path / "out")[DIAG]]
    assert [s.level for s in statuses] == [0, 0, 0, 0, 1, 1]
    assert [s.message for s in statuses[4:]] == ["degraded input: thermal_stuck"] * 2
    assert [{kv.key: kv.value for kv in s.values}.get("flag_thermal_stuck") for s in statuses] == \
        [None] * 4 + ["5", "6"]
    assert replay_bag(seg, tmp_path / "in", tmp_path / "out2").flags == {"thermal_stuck": 2}
