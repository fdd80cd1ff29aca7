"""omniunet-segment and omniunet-eval fail closed on their readers and writers: a bad output
path is refused before the model is loaded, argument errors exit 2, every other refusal is
one line on stderr and exit 1; files are written atomically; a sensor folder the set lacks
is refused unless --modalities leaves it out, and the report names the sensors used.

Through ``main(argv)`` with capsys, and in a real subprocess."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys

import pytest

from omniunet_edge.cli import eval as eval_cli
from omniunet_edge.cli import segment as seg_cli
from omniunet_edge.cli.common import positive_int
from omniunet_edge.contract import BASEPROD_CLASSES

from ..conftest import SMALL_CALIBRATION

NO_MODEL = "/nonexistent/model.onnx"


def one_error_line(capsys, prog: str) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert err[0].startswith(f"{prog}: ")
    return err[0]


def usage_error(capsys, fn, argv, match: str) -> None:
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    assert exc.value.code == 2
    assert match in capsys.readouterr().err.splitlines()[-1]


# -- omniunet-segment --------------------------------------------------------------------


@pytest.mark.parametrize("out,overlay,match", [
    ("map.txt", False, "unknown extension .txt"),
    ("map", False, "unknown extension (none)"),
    ("file/map.png", False, "file is not a folder"),
    ("x.npz", True, "--overlay -o"),
    ("map.tiff", True, "unknown extension .tiff"),
])
def test_segment_output_refused_before_the_model(tmp_path, capsys, out, overlay, match):
    # The model does not exist: the output is checked first, so its error is the one given.
    (tmp_path / "file").write_text("x")
    argv = ["--model", NO_MODEL, "-o", str(tmp_path / out)] + (["--overlay"] if overlay else [])
    assert seg_cli.main(argv) == 1
    line = one_error_line(capsys, "omniunet-segment")
    assert match in line and NO_MODEL not in line
    assert not (tmp_path / out).exists()


def test_segment_output_is_a_folder_or_not_writable(tmp_path, capsys):
    (tmp_path / "m.png").mkdir()
    assert seg_cli.main(["--model", NO_MODEL, "-o", str(tmp_path / "m.png")]) == 1
    assert "is a folder" in one_error_line(capsys, "omniunet-segment")
    os.mkfifo(tmp_path / "f.png")
    assert seg_cli.main(["--model", NO_MODEL, "-o", str(tmp_path / "f.png")]) == 1
    assert "not a regular file" in one_error_line(capsys, "omniunet-segment")


def test_segment_output_folder_not_writable(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as root: every folder is writable")
        assert seg_cli.main(["--model", NO_MODEL, "-o", str(locked / "m.png")]) == 1
        assert "not writable" in one_error_line(capsys, "omniunet-segment")
    finally:
        locked.chmod(0o700)


@pytest.mark.parametrize("figure,match", [("file/fig.png", "--figure"), ("fig.npz", "unknown extension .npz"),
                                          ("fig.txt", "unknown extension .txt")])
def test_segment_figure_refused_before_the_model(tmp_path, capsys, figure, match):
    (tmp_path / "file").write_text("x")
    argv = ["--model", NO_MODEL, "-o", str(tmp_path / "m.png"), "--figure", str(tmp_path / figure)]
    assert seg_cli.main(argv) == 1
    assert match in one_error_line(capsys, "omniunet-segment")


def test_segment_same_file_twice_and_missing_mask(tmp_path, capsys):
    out = str(tmp_path / "m.png")
    assert seg_cli.main(["--model", NO_MODEL, "-o", out, "--figure", out]) == 1
    assert "both write" in one_error_line(capsys, "omniunet-segment")
    assert seg_cli.main(["--model", NO_MODEL, "-o", out, "--figure", str(tmp_path / "f.png"),
                         "--mask", str(tmp_path / "nomask.png")]) == 1
    assert "mask file" in one_error_line(capsys, "omniunet-segment")


def test_segment_frames_read_before_the_model(tmp_path, capsys):
    (tmp_path / "rgb.npy").write_bytes(b"\x93NUMPY\x01\x00\x76\x00{'descr': '<f8', 'fortran_order': False,"
                                       b" 'shape': (2097152, 2097152), }" + b" " * 50 + b"\n")
    assert seg_cli.main(["--model", NO_MODEL, "-o", str(tmp_path / "m.png"), "--rgb", str(tmp_path / "rgb.npy")]) == 1
    assert "2097152x2097152" in one_error_line(capsys, "omniunet-segment")


@pytest.mark.parametrize("argv,match", [
    (["--mask", "m.png"], "--mask"),
    (["--registered"], "--registered"),
    (["--depth-scale", "0"], "--depth-scale"),
    (["--depth-scale", "nan"], "--depth-scale"),
    (["--depth-scale", "-0.001"], "--depth-scale"),
])
def test_segment_argument_errors_exit_2(capsys, argv, match):
    usage_error(capsys, seg_cli.main, ["--model", NO_MODEL] + argv, match)


def test_segment_overlay_writes_atomically(small_onnx, tmp_path, capsys):
    cal = tmp_path / "cal.json"
    SMALL_CALIBRATION.save(cal)
    out = tmp_path / "over.jpg"
    assert seg_cli.main(["--model", str(small_onnx), "--calibration", str(cal), "-o", str(out), "--overlay"]) == 0
    import cv2

    assert cv2.imread(str(out)).shape == (*SMALL_CALIBRATION.output_size, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json", "over.jpg"]  # no temporary left
    capsys.readouterr()


def test_segment_in_a_subprocess(tmp_path):
    """No model and no frames: without the up-front check this would export a model for a
    minute first. It must refuse at once, one line, exit 1."""
    env = {**os.environ, "OMNIUNET_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-m", "omniunet_edge.cli.segment", "-o", str(tmp_path / "map.txt")],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode == 1, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("omniunet-segment: ") and "unknown extension .txt" in lines[0]
    assert not (tmp_path / "cache").exists()  # nothing was exported
    proc = subprocess.run([sys.executable, "-m", "omniunet_edge.cli.eval", "--model", NO_MODEL, "--data",
                           str(tmp_path), "--limit", "0"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert proc.returncode == 2 and "--limit" in proc.stderr.splitlines()[-1]


# -- omniunet-eval ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def seg(small_onnx):
    from omniunet_edge.segmenter import Segmenter

    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory, seg):
    from ..eval.test_metrics import write_set

    root = tmp_path_factory.mktemp("set") / "set"
    write_set(root, seg, BASEPROD_CLASSES, n=2, shift=())
    return root


def eval_argv(model, data, *extra):
    return ["--model", str(model), "--data", str(data), "--device", "cpu", "--no-progress", *extra]


@pytest.mark.parametrize("flag,name,match", [
    ("--json", "missing/m.json", "does not exist"),
    ("--csv", "missing/m.csv", "does not exist"),
    ("--confusion", "c.txt", "unknown extension .txt"),
    ("--confusion", "missing/c.png", "does not exist"),
    ("--json", "m.txt", "unknown extension .txt"),
    ("--csv", "m.json", "unknown extension .json"),
])
def test_eval_outputs_refused_before_the_model(tmp_path, labelled, capsys, flag, name, match):
    argv = eval_argv(NO_MODEL, labelled, flag, str(tmp_path / name))
    if flag != "--confusion":
        argv += ["--confusion", str(tmp_path / "c.png")]
    assert eval_cli.main(argv) == 1
    line = one_error_line(capsys, "omniunet-eval")
    assert flag in line and match in line
    assert list(tmp_path.iterdir()) == []


def test_eval_outputs_into_the_set_are_refused_and_the_labels_untouched(tmp_path, labelled, capsys):
    """A confusion image over a label mask, a JSON inside the set: refused before anything is
    read, the set unchanged."""
    masks = sorted((labelled / "masks").iterdir())
    before = {p: p.read_bytes() for p in masks}
    for argv in (["--confusion", str(masks[0])],
                 ["--json", str(labelled / "imgs" / "r.json"), "--confusion", str(tmp_path / "c.png")]):
        assert eval_cli.main(eval_argv(NO_MODEL, labelled, *argv)) == 1
        line = one_error_line(capsys, "omniunet-eval")
        assert "is inside the input --data" in line and "choose a path outside it" in line
    assert {p: p.read_bytes() for p in masks} == before and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("limit", ["0", "-1", "two", "1.5"])
def test_eval_limit_must_be_positive(labelled, capsys, limit):
    usage_error(capsys, eval_cli.main, eval_argv(NO_MODEL, labelled, "--limit", limit), "--limit")


def test_positive_int_type():
    assert positive_int("3") == 3
    for bad in ("0", "-2", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            positive_int(bad)


@pytest.mark.parametrize("mods", ["depth,thermal", "rgb,rgb", "rgb,sonar", ""])
def test_eval_bad_modalities_exit_2(labelled, capsys, mods):
    usage_error(capsys, eval_cli.main, eval_argv(NO_MODEL, labelled, "--modalities", mods), "--modalities")


@pytest.mark.parametrize("gone", ["depths", "thermals"])
def test_eval_missing_sensor_folder_is_refused(tmp_path, labelled, capsys, gone):
    data = tmp_path / "set"
    shutil.copytree(labelled, data)
    shutil.rmtree(data / gone)
    assert eval_cli.main(eval_argv(NO_MODEL, data, "--confusion", str(tmp_path / "c.png"))) == 1
    line = one_error_line(capsys, "omniunet-eval")
    keep = "rgb,thermal" if gone == "depths" else "rgb,depth"
    assert f"no {gone}/ folder" in line and f"--modalities {keep}" in line
    assert not (tmp_path / "c.png").exists()


def test_eval_without_depth_names_the_modalities(tmp_path, labelled, small_onnx, capsys):
    data = tmp_path / "set"
    shutil.copytree(labelled, data)
    shutil.rmtree(data / "depths")
    out = tmp_path / "m.json"
    argv = eval_argv(small_onnx, data, "--modalities", "thermal,rgb", "--json", str(out),
                     "--confusion", str(tmp_path / "c.png"))
    assert eval_cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "modalities fed: RGB-T (rgb, thermal)" in text
    assert "the paper's figures below are RGB-D-T; this run fed RGB-T" in text
    res = json.loads(out.read_text())
    assert res["modalities"] == ["rgb", "thermal"] and res["model_modalities"] == ["rgb", "depth", "thermal"]
    assert res["modality_images"] == {"rgb": 2, "thermal": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.png", "c_reliability.png", "m.json", "set"]  # no temporaries


def test_eval_full_set_reports_all_three(labelled, small_onnx, tmp_path, capsys):
    assert eval_cli.main(eval_argv(small_onnx, labelled, "--limit", "1", "--confusion", str(tmp_path / "c.png"),
                                   "--csv", str(tmp_path / "m.csv"))) == 0
    text = capsys.readouterr().out
    assert "modalities fed: RGB-D-T" in text and "not the same setting" not in text
    assert text.startswith("1 images")


def test_eval_failure_leaves_earlier_files_untouched(tmp_path, labelled, small_onnx, capsys):
    import cv2
    import numpy as np

    data = tmp_path / "set"
    shutil.copytree(labelled, data)
    cv2.imwrite(str(data / "masks" / "0001_mask.png"), np.full(SMALL_CALIBRATION.output_size, 9, np.uint8))
    old = tmp_path / "m.json"
    old.write_text("previous run\n")
    assert eval_cli.main(eval_argv(small_onnx, data, "--json", str(old), "--confusion", str(tmp_path / "c.png"))) == 1
    assert "image 0001" in one_error_line(capsys, "omniunet-eval")
    assert old.read_text() == "previous run\n" and not (tmp_path / "c.png").exists()


def test_evaluate_library_refuses_a_bad_limit_and_missing_folder(tmp_path, labelled, seg):
    from omniunet_edge.errors import InputError
    from omniunet_edge.eval.metrics import evaluate

    for limit in (0, -1, True):
        with pytest.raises(InputError, match="limit"):
            evaluate(seg, labelled, limit=limit)
    data = tmp_path / "set"
    shutil.copytree(labelled, data)
    shutil.rmtree(data / "thermals")
    with pytest.raises(InputError, match="no thermals/ folder"):
        evaluate(seg, data)
    assert evaluate(seg, data, modalities=("rgb", "depth")).modality_images == {"rgb": 2, "depth": 2}
