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
    assert "flagged 1 (thermal_absent 1)" in out
    assert "omniunet-segment: warning: thermal missing for 1 of 4 frames (f002)" in err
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
    (["--frames", "{tmp}/in", "-o", "{tmp}/in/rgb"], "is inside the input"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out"], "no frame has depth (depth/ is missing) or thermal (thermal/ is"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out", "--modalities", "rgb,thermal"], "--modalities rgb"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/in"], "is inside the input"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/file/out"], "file is not a folder"),
    (["--frames", "{tmp}/in", "-o", "/proc/self/omniunet-out"], "is not writable"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/dangling"], "is a dangling symbolic link"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out", "--video", "{tmp}/v.gif"], "unsupported extension"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out", "--video", "{tmp}/in/v.mp4"], "is inside the input"),
    (["--frames", "{tmp}/in", "-o", "{tmp}/out", "--overlay"], "are for one frame"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/in"], "exists already"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/in/out"], "inside the input bag"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/dangling"], "is a dangling symbolic link"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/out", "--video", "{tmp}/out/v.mp4"], "a bag folder holds the bag alone"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/out", "--modalities", "rgb,thermal"], "--bag needs depth"),
    (["--bag", "{tmp}/in", "-o", "{tmp}/out", "--namespace", "a b"], "is not a ROS name"),
    (["--rgb", "{tmp}/in/rgb/0.png", "-o", "{tmp}/in/rgb/0.png"], "is inside the input --rgb"),
])
def test_replay_refusals_before_the_model_loads(tmp_path, capsys, args, message):
    """Each refused in one line before anything is read or the model loads (the model named
    does not exist: a later refusal would say so instead)."""
    (tmp_path / "in" / "rgb").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "in" / "rgb" / "0.png"), np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "file").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    before = (tmp_path / "in" / "rgb" / "0.png").read_bytes()
    rc = cli.main(["--model", str(tmp_path / "no_model_needed_yet.onnx"), *[a.format(tmp=tmp_path) for a in args]])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and message in err[0], err
    assert (tmp_path / "in" / "rgb" / "0.png").read_bytes() == before
    assert sorted(p.name for p in (tmp_path / "in").iterdir()) == ["rgb"]


def test_output_into_the_traverse_leaves_the_recorded_frames_untouched(small_onnx, cal_file, tmp_path, capsys):
    raw_folder(tmp_path / "in")
    before = {p: p.read_bytes() for p in (tmp_path / "in").rglob("*") if p.is_file()}
    for out in ("in/rgb", "in", "in/depth/maps"):
        rc = cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "--frames", str(tmp_path / "in"),
                       "-o", str(tmp_path / out), "--no-progress"])
        assert rc == 1 and "is inside the input" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in (tmp_path / "in").rglob("*") if p.is_file()} == before
    assert not (tmp_path / "in" / "depth" / "maps").exists()


def test_bag_cli_damage_and_missing_sensors_in_one_line(small_onnx, cal_file, tmp_path, capsys):
    pytest.importorskip("rosbags")
    from ..replay.test_bag_damage import make_bag, storage_file
    from ..replay.test_bag import scenes

    bag = make_bag(tmp_path / "in", "sqlite3", scenes(3))
    base = ["--model", str(small_onnx), "--calibration", str(cal_file), "--no-progress"]
    # a mistyped thermal topic: an error naming the topics there are
    rc = cli.main([*base, "--bag", str(bag), "-o", str(tmp_path / "o1"), "--thermal-topic", "/thermal_imgae"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "no topic /thermal_imgae" in err[0] and "/thermal_image" in err[0]
    assert not (tmp_path / "o1").exists()
    # said explicitly: runs without
    rc = cli.main([*base, "--bag", str(bag), "-o", str(tmp_path / "o2"), "--thermal-topic", "/thermal_imgae",
                   "--modalities", "rgb,depth"])
    assert rc == 0 and "segmented 3" in capsys.readouterr().out
    # the .mcap/.db3 file itself
    rc = cli.main([*base, "--bag", str(storage_file(bag)), "-o", str(tmp_path / "o3")])
    assert rc == 0 and "segmented 3" in capsys.readouterr().out
    # a truncated storage file: one line naming the bag, no output
    f = storage_file(bag)
    f.write_bytes(f.read_bytes()[:5000])
    rc = cli.main([*base, "--bag", str(bag), "-o", str(tmp_path / "o4")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and str(bag) in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o4").exists()


def test_bag_cli_reports_damaged_messages_and_the_bar_reaches_the_end(small_onnx, cal_file, tmp_path, capsys):
    pytest.importorskip("rosbags")
    from ..replay.test_bag_damage import make_bag
    from ..replay.test_bag import scenes

    bag = make_bag(tmp_path / "in", "mcap", scenes(4), raw={("depth", 1): b"\x00\x01\x00\x00garbage"})
    rc = cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "--bag", str(bag),
                   "-o", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert rc == 0 and "segmented 3" in out and "damaged 1" in out
    assert "omniunet-segment: warning: 1 damaged messages skipped (the first on" in err
    assert "omniunet-segment: message on /camera/camera/aligned_depth_to_color/image_raw at bag time" in err
    assert "3/3" in err  # the progress bar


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


def test_single_frame_output_makes_its_folder(small_onnx, tmp_path, capsys):
    out = tmp_path / "new" / "deeper" / "t.png"
    assert cli.main(["--model", str(small_onnx), "-o", str(out)]) == 0 and out.is_file()
    (tmp_path / "file").write_text("x")
    assert cli.main(["--model", str(small_onnx), "-o", str(tmp_path / "file" / "t.png")]) == 1
    assert "file is not a folder" in capsys.readouterr().err
    assert cli.main(["--model", str(small_onnx), "-o", str(tmp_path / "nope" / "t.gif")]) == 1
    assert not (tmp_path / "nope").exists()  # refused for its extension, nothing made
    assert cli.main(["--model", str(tmp_path / "no.onnx"), "-o", str(tmp_path / "later" / "t.png")]) == 1
    assert "no.onnx" in capsys.readouterr().err and not (tmp_path / "later").exists()  # made only when written


def test_a_failed_bag_replay_leaves_no_video(small_onnx, cal_file, tmp_path, capsys):
    pytest.importorskip("rosbags")
    from ..replay.test_bag_damage import make_bag, storage_file
    from ..replay.test_bag import scenes

    bag = make_bag(tmp_path / "in", "sqlite3", scenes(3))
    f = storage_file(bag)
    f.write_bytes(f.read_bytes()[:-2000] + b"\xff" * 2000)  # damage found while reading, after the checks
    rc = cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "--bag", str(bag),
                   "-o", str(tmp_path / "out"), "--video", str(tmp_path / "v.mp4"), "--no-progress"])
    assert rc == 1 and "is damaged" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "v.mp4").exists()


def test_a_folder_with_no_usable_frame_fails(small_onnx, cal_file, tmp_path, capsys):
    """Every thermal frame a raw 16-bit image: each is skipped with the conversion it needs,
    and a run that segmented nothing exits 1 (it exited 0 with "segmented 0")."""
    raw_folder(tmp_path / "in", n=2)
    for f in (tmp_path / "in" / "thermal").glob("*.npy"):
        np.save(f, np.full((SMALL_CALIBRATION.thermal.height, SMALL_CALIBRATION.thermal.width), 3000, np.uint16))
    rc = cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "--frames", str(tmp_path / "in"),
                   "-o", str(tmp_path / "out"), "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 1 and "segmented 0" in out and "skipped 3" in out  # f003: raw_folder's corrupt PNG
    assert "omniunet-segment: frame f000 skipped: thermal frame must be" in err
    assert "convert a raw integer image first (Optris 16-bit: raw * 0.1 - 100; check your driver's)" in err
    assert f"omniunet-segment: no frame of {tmp_path / 'in'} could be segmented (3 skipped, reasons above)" in err
