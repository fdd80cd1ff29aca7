"""omniunet-segment never replaces what the user has without being told: a non-empty
--frames -o folder and an existing --video are refused in one line naming --overwrite (they
were overwritten without a word); --overwrite allows both. A bag or frames output named like
a file (-o out/x.png) is refused (it made a folder x.png). Frames of the model's size given
without --registered are told about --registered."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from omniunet_edge.cli import segment as cli
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE
from ..replay.test_folder import baseprod_frame


def _one_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("omniunet-segment:")]
    assert len(err) == 1, err  # log lines aside, one refusal
    return err[0]


def test_a_non_empty_output_folder_is_refused_without_overwrite(small_onnx, tmp_path, capsys):
    baseprod_frame(tmp_path / "in", "0000", seed=1)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "0000.png").write_bytes(b"the user's own picture")
    (mine / "summary.json").write_text('{"mine": true}')
    base = ["--model", str(small_onnx), "--frames", str(tmp_path / "in"), "-o", str(mine), "--no-progress"]
    assert cli.main(base) == 1
    line = _one_line(capsys)
    assert line.startswith(f"omniunet-segment: output folder {mine} is not empty") and "--overwrite" in line
    assert (mine / "0000.png").read_bytes() == b"the user's own picture"
    assert json.loads((mine / "summary.json").read_text()) == {"mine": True}
    assert cli.main([*base, "--overwrite"]) == 0
    assert json.loads((mine / "summary.json").read_text())["segmented"] == 1
    assert cv2.imread(str(mine / "0000.png")).shape == (*SMALL_SIZE, 3)
    (tmp_path / "empty").mkdir()  # an empty folder is no one's data
    assert cli.main([*base[:-3], "-o", str(tmp_path / "empty"), "--no-progress"]) == 0


def test_an_existing_video_is_refused_without_overwrite(small_onnx, tmp_path, capsys):
    baseprod_frame(tmp_path / "in", "0000", seed=1)
    video = tmp_path / "run.mp4"
    video.write_bytes(b"last week's video")
    base = ["--model", str(small_onnx), "--frames", str(tmp_path / "in"), "--video", str(video), "--no-progress"]
    assert cli.main([*base, "-o", str(tmp_path / "o1")]) == 1
    line = _one_line(capsys)
    assert line == f"omniunet-segment: --video {video} exists already; give --overwrite to replace it, or name another"
    assert video.read_bytes() == b"last week's video" and not (tmp_path / "o1").exists()
    assert cli.main([*base, "-o", str(tmp_path / "o2"), "--overwrite"]) == 0
    assert video.read_bytes() != b"last week's video"


@pytest.mark.parametrize("name", ["x.png", "x.JPG", "x.mcap", "x.db3", "x.mp4", "x.json"])
def test_a_bag_output_named_like_a_file_is_refused(tmp_path, capsys, name):
    pytest.importorskip("rosbags")
    from ..replay.test_bag import scenes, write_bag

    write_bag(tmp_path / "in", "mcap", scenes(1))
    out = tmp_path / "out" / name
    assert cli.main(["--model", str(tmp_path / "not_loaded_yet.onnx"), "--bag", str(tmp_path / "in"),
                     "-o", str(out)]) == 1
    line = _one_line(capsys)
    assert f"output bag {out} is named like a" in line and "written as a folder" in line
    assert not (tmp_path / "out").exists()


def test_a_frames_output_named_like_an_image_is_refused(tmp_path, capsys):
    baseprod_frame(tmp_path / "in", "0000", seed=1)
    assert cli.main(["--model", str(tmp_path / "not_loaded_yet.onnx"), "--frames", str(tmp_path / "in"),
                     "-o", str(tmp_path / "map.png")]) == 1
    assert "output folder" in _one_line(capsys) and not (tmp_path / "map.png").exists()


def test_model_sized_frames_without_registered_are_told_about_it(small_onnx, tmp_path, capsys):
    s = synthetic_scene(SMALL_CALIBRATION, seed=2)
    reg = Registrar(SMALL_CALIBRATION)
    d = s.depth.astype(np.float64)
    np.save(tmp_path / "rgb.npy", np.ascontiguousarray(reg.crop(s.rgb)))
    np.save(tmp_path / "depth.npy", reg.crop(d))
    np.save(tmp_path / "thermal.npy", reg.register(s.thermal, d))
    frames = ["--rgb", str(tmp_path / "rgb.npy"), "--depth", str(tmp_path / "depth.npy"),
              "--thermal", str(tmp_path / "thermal.npy")]
    assert cli.main(["--model", str(small_onnx), "--device", "cpu", *frames, "-o", str(tmp_path / "m.png")]) == 1
    line = _one_line(capsys)
    h, w = SMALL_SIZE
    assert "RGB frame must be" in line and f"a {h}x{w} frame is the model's input size" in line
    assert line.endswith("give --registered")
    assert cli.main(["--model", str(small_onnx), "--device", "cpu", *frames, "--registered", "-o", str(tmp_path / "m.png")]) == 0
    # a frame of neither size: the plain refusal, no --registered
    np.save(tmp_path / "odd.npy", np.zeros((h + 1, w, 3), np.uint8))
    capsys.readouterr()
    assert cli.main(["--model", str(small_onnx), "--device", "cpu", "--rgb", str(tmp_path / "odd.npy"), "-o", str(tmp_path / "m.png")]) == 1
    assert "--registered" not in _one_line(capsys)
