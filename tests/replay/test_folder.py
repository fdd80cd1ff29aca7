"""Replay of frame folders (raw and BASEPROD layouts) and side-by-side videos, end to end on
generated frames."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.registration import Registrar
from omniunet_edge.replay.folder import replay_folder
from omniunet_edge.replay.video import VideoSink, figure_writer
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def raw_folder(root, n=4):
    """rgb/<id>.png, depth/<id>.png (16-bit mm), thermal/<id>.npy; frame 2 has no thermal,
    frame 3's RGB is a corrupt PNG."""
    for sub in ("rgb", "depth", "thermal"):
        (root / sub).mkdir(parents=True)
    scenes = [synthetic_scene(SMALL_CALIBRATION, seed=i) for i in range(n)]
    for i, s in enumerate(scenes):
        name = f"f{i:03d}"
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), s.rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{name}.png"), np.round(s.depth * 1000).astype(np.uint16))
        if i != 2:
            np.save(root / "thermal" / f"{name}.npy", s.thermal)
    (root / "rgb" / "f003.png").write_bytes(b"\x89PNG not really")
    return scenes


def baseprod_frame(root, name, seed, *, depth_name=None, fmt="%.6f"):
    """One frame of the synthetic scene ``seed`` in the BASEPROD layout under ``root``:
    imgs/<name>.png, depths/<name>d.csv (or ``depth_name``), thermals/<name>t.csv, cropped and
    registered as the dataset has them; returns (rgb, depth, thermal) as written."""
    reg = Registrar(SMALL_CALIBRATION)
    for sub in ("imgs", "depths", "thermals"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    s = synthetic_scene(SMALL_CALIBRATION, seed=seed)
    depth = s.depth.astype(np.float64)
    rgb_c, depth_c, th_c = np.ascontiguousarray(reg.crop(s.rgb)), reg.crop(depth), reg.register(s.thermal, depth)
    cv2.imwrite(str(root / "imgs" / f"{name}.png"), rgb_c[..., ::-1])
    np.savetxt(root / "depths" / (depth_name or f"{name}d.csv"), depth_c, delimiter=",", fmt=fmt)
    np.savetxt(root / "thermals" / f"{name}t.csv", th_c, delimiter=",", fmt=fmt)
    return rgb_c, depth_c, th_c


def test_raw_folder(tmp_path, seg):
    scenes = raw_folder(tmp_path / "in")
    summary = replay_folder(seg, tmp_path / "in", tmp_path / "out", figures=True)
    assert (summary["layout"], summary["frames"], summary["segmented"], summary["skipped"]) == ("raw", 4, 3, 1)
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    bad = on_disk["per_frame"][3]
    assert bad["id"] == "f003" and "cannot decode" in bad["error"]
    assert on_disk["per_frame"][2]["flags"].get("thermal_absent") == 1
    assert on_disk["per_frame"][2]["modalities"] == ["rgb", "depth"]
    for i in range(3):
        s = scenes[i]
        ref = seg.segment(s.rgb, np.round(s.depth * 1000).astype(np.uint16), s.thermal if i != 2 else None)
        png = cv2.imread(str(tmp_path / "out" / f"f{i:03d}.png"))[..., ::-1]
        assert np.array_equal(png, ref.colorize())
        assert sum(on_disk["per_frame"][i]["class_fractions"].values()) == pytest.approx(1.0, abs=1e-3)
        fig = cv2.imread(str(tmp_path / "out" / f"f{i:03d}_figure.png"))
        assert fig.shape[1] > 3 * ref.labels.shape[1]


def test_a_rerun_never_leaves_an_earlier_map_for_a_frame_it_skipped(tmp_path, seg):
    """f003's RGB is corrupt: a map left there by an earlier run (another model, other data)
    is removed and named, so the folder holds this run's maps only."""
    raw_folder(tmp_path / "in")
    out = tmp_path / "out"
    out.mkdir()
    for name in ("f003.png", "f003_figure.png"):
        (out / name).write_bytes(b"an earlier run's map")
    summary = replay_folder(seg, tmp_path / "in", out, figures=True)
    assert not (out / "f003.png").exists() and not (out / "f003_figure.png").exists()
    assert summary["per_frame"][3]["stale_removed"] == ["f003.png", "f003_figure.png"]
    assert summary["complete"] and summary["not_reached"] == 0


def test_an_interrupted_run_says_so_in_its_summary(tmp_path, seg):
    """Ctrl-C (KeyboardInterrupt; SIGTERM raises it too in the CLIs) after two frames: the two
    maps stay, and summary.json says the run is incomplete and which frames were not reached."""
    raw_folder(tmp_path / "in")
    seen = []

    def stop_after_two(result, frames, registered):
        seen.append(result)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replay_folder(seg, tmp_path / "in", tmp_path / "out", on_frame=stop_after_two)
    d = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert d["complete"] is False and d["segmented"] == 2 and d["not_reached"] == 2 and d["frames"] == 4
    assert [r["id"] for r in d["per_frame"]] == ["f000", "f001"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["f000.png", "f001.png", "summary.json"]


def test_baseprod_folder(tmp_path, seg):
    root = tmp_path / "set"
    rgb_c, _, _ = baseprod_frame(root, "a", seed=5)
    summary = replay_folder(seg, root, tmp_path / "out")
    assert summary["layout"] == "baseprod" and summary["segmented"] == 1
    d = np.loadtxt(root / "depths" / "ad.csv", delimiter=",")
    t = np.loadtxt(root / "thermals" / "at.csv", delimiter=",")
    ref = seg.segment_registered(rgb_c, d, t)
    assert np.array_equal(cv2.imread(str(tmp_path / "out" / "a.png"))[..., ::-1], ref.colorize())


def test_video(tmp_path, seg):
    raw_folder(tmp_path / "in")
    with VideoSink(tmp_path / "run.mp4", fps=5) as sink:
        replay_folder(seg, tmp_path / "in", tmp_path / "out", on_frame=figure_writer(seg, sink))
    assert sink.frames == 3
    cap = cv2.VideoCapture(str(tmp_path / "run.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 3


def test_refusals(tmp_path, seg):
    with pytest.raises(InputError, match="does not exist"):
        replay_folder(seg, tmp_path / "nope", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="neither the BASEPROD layout"):
        replay_folder(seg, tmp_path / "empty", tmp_path / "out")
    raw_folder(tmp_path / "in", n=1)
    summary = replay_folder(seg, tmp_path / "in", tmp_path / "new" / "deeper" / "out", modalities=("rgb", "depth"))
    assert summary["segmented"] == 1 and (tmp_path / "new" / "deeper" / "out" / "summary.json").is_file()
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        replay_folder(seg, tmp_path / "in", tmp_path / "file")
    with pytest.raises(InputError, match="unsupported extension"):
        VideoSink(tmp_path / "v.gif", fps=5)
    with pytest.raises(InputError, match="cannot be made: .*file is not a folder"):
        VideoSink(tmp_path / "file" / "v.mp4", fps=5)
    os.mkfifo(tmp_path / "fifo.mp4")
    with pytest.raises(InputError, match=r"is not a regular file \(a FIFO\)"):
        VideoSink(tmp_path / "fifo.mp4", fps=5)
    with VideoSink(tmp_path / "made" / "v.mp4", fps=5) as sink:
        sink.add(np.zeros((8, 8, 3), np.uint8))
    assert (tmp_path / "made" / "v.mp4").is_file()
    with pytest.raises(InputError, match="frame rate"):
        VideoSink(tmp_path / "v.mp4", fps=float("nan"))
