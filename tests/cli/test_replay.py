"""omniunet-segment --frames / --bag / --video end to end, and the newcomer's stumbles of
the single-frame mode (each failed on the code before this change)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from omniunet_edge.cli import segment as cli
from omniunet_edge.eval.figure import UNTRAINED_STAMP

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE
from ..replay.test_folder import raw_folder


@pytest.fixture(scope="module")
def cal_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "small.json"
    SMALL_CALIBRATION.save(path)
    return path


@pytest.fixture(scope="module")
def untrained_small(tmp_path_factory, small_config):
    from omniunet_export.exporter import export_onnx

    out = tmp_path_factory.mktemp("untrained") / "u.onnx"
    return export_onnx(None, out, height=SMALL_SIZE[0], width=SMALL_SIZE[1], untrained=True,
                       untrained_config=small_config, verify=False)


def test_frames_folder_with_video(small_onnx, cal_file, tmp_path, capsys):
    raw_folder(tmp_path / "in")
    rc = cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "--frames", str(tmp_path / "in"),
                   "-o", str(tmp_path / "out"), "--figures", "--video", str(tmp_path / "v.mp4"), "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "replayed 4 frames" in out and "segmented 3" in out and "skipped 1" in out
    assert "omniunet-segment: frame f003 skipped:" in err  # one bad frame is reported, not the end of the run
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["segmented"] == 3 and (tmp_path / "out" / "f000_figure.png").is_file()
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    cap.release()


def test_bag_through_the_cli(small_onnx, cal_file, tmp_path, capsys):
    pytest.importorskip("rosbags")
    from ..replay.test_bag import read_bag, scenes, write_bag

    write_bag(tmp_path / "in", "mcap", scenes(3))
    rc = cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "--bag", str(tmp_path / "in"),
                   "-o", str(tmp_path / "out"), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "synchronised 3, segmented 3, flagged 0, failed 0, dropped 0" in out
    assert len(read_bag(tmp_path / "out")["/raw_segmentation_mask"]) == 3


@pytest.mark.parametrize("args,message", [
    (["--frames", "{tmp}/in"], "--frames/--bag need -o"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/missing/out"], "parent"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out", "--video", "{tmp}/v.gif"], "unsupported extension"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out", "--overlay"], "are for one frame"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/in"], "exists already"),
])
def test_replay_refusals_before_the_model_loads(tmp_path, capsys, args, message):
    (tmp_path / "in").mkdir()
    rc = cli.main(["--model", str(tmp_path / "no_model_needed_yet.onnx"), *[a.format(tmp=tmp_path) for a in args]])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and message in err[0]


def test_untrained_output_is_stamped(untrained_small, cal_file, tmp_path, capsys):
    out = tmp_path / "t.png"
    assert cli.main(["--model", str(untrained_small), "--calibration", str(cal_file), "-o", str(out)]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith(f"wrote {out} (UNTRAINED model, random weights: the map is meaningless;")
    img = cv2.imread(str(out))[..., ::-1]
    assert img.shape == (*SMALL_SIZE, 3) and np.all(img[1, :, 0] >= 190)  # the red banner across the top
    assert UNTRAINED_STAMP.startswith("UNTRAINED")


def test_the_built_in_rig_of_the_size_is_the_default(small_onnx, tmp_path, capsys):
    """As omniunet-check, -bench and -soak: a 72x104 model runs on the synthetic sample of
    the small rig without --calibration."""
    assert cli.main(["--model", str(small_onnx), "-o", str(tmp_path / "t.png")]) == 0
    assert cv2.imread(str(tmp_path / "t.png")).shape == (*SMALL_SIZE, 3)


def test_trained_output_is_not_stamped(small_onnx, cal_file, tmp_path, capsys):
    out = tmp_path / "t.png"
    assert cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "-o", str(out)]) == 0
    assert "UNTRAINED" not in capsys.readouterr().out


def test_messages_in_cli_terms(small_onnx, small_state_dict, tmp_path, capsys):
    """No API vocabulary on the command line: a model without a rig names --calibration and
    --registered; a folder as --rgb says it is a folder; a checkpoint as --model says to export."""
    from omniunet_export.exporter import export_onnx

    s = __import__("omniunet_edge.sample", fromlist=["x"]).synthetic_scene(SMALL_CALIBRATION)
    np.save(tmp_path / "rgb.npy", s.rgb)
    no_rig = export_onnx(small_state_dict, tmp_path / "m64.onnx", height=64, width=96, verify=False)  # no built-in rig
    assert cli.main(["--model", str(no_rig), "--rgb", str(tmp_path / "rgb.npy")]) == 1
    err = capsys.readouterr().err
    assert "--calibration FILE" in err and "--registered" in err and "calibration=" not in err
    (tmp_path / "frames").mkdir()
    assert cli.main(["--model", str(small_onnx), "--rgb", str(tmp_path / "frames")]) == 1
    assert "is not a regular file (a directory)" in capsys.readouterr().err
    import torch

    torch.save({"w": torch.zeros(1)}, tmp_path / "model.pt")
    assert cli.main(["--model", str(tmp_path / "model.pt"), "--rgb", str(tmp_path / "rgb.npy")]) == 1
    err = capsys.readouterr().err
    assert "looks like a PyTorch checkpoint" in err and "omniunet-export" in err


def test_eval_missing_data_folder_says_it_does_not_exist(small_onnx, tmp_path, capsys):
    from omniunet_edge.cli import eval as eval_cli

    assert eval_cli.main(["--model", str(small_onnx), "--data", str(tmp_path / "missing"), "--no-progress"]) == 1
    assert "does not exist" in capsys.readouterr().err
