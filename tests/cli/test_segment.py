"""omniunet-segment on the synthetic sample and on files written here."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from omniunet_edge.cli import segment as cli
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE


@pytest.fixture(scope="module")
def cal_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "small.json"
    SMALL_CALIBRATION.save(path)
    return path


def test_synthetic_sample(small_onnx, cal_file, tmp_path, capsys):
    out = tmp_path / "map.png"
    assert cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["source"].startswith("synthetic")
    assert summary["modalities"] == ["rgb", "depth", "thermal"]
    assert set(summary["timings_ms"]) == {"register", "normalise", "infer", "postprocess", "total"}
    assert abs(sum(summary["class_fractions"].values()) - 1) < 1e-3
    assert cv2.imread(str(out)).shape == (*SMALL_SIZE, 3)


def test_registered_csv_and_png_files(small_onnx, cal_file, tmp_path, capsys):
    scene = synthetic_scene(SMALL_CALIBRATION)
    reg = Registrar(SMALL_CALIBRATION)
    rgb = np.ascontiguousarray(reg.crop(scene.rgb))
    depth = np.round(reg.crop(scene.depth).astype(np.float64), 2)  # BASEPROD CSVs: 2 decimals
    thermal = reg.register(scene.thermal, scene.depth.astype(np.float64))
    cv2.imwrite(str(tmp_path / "0001.png"), rgb[..., ::-1])
    np.savetxt(tmp_path / "0001d.csv", depth, delimiter=",", fmt="%.2f")
    np.savetxt(tmp_path / "0001t.csv", thermal, delimiter=",")
    out = tmp_path / "overlay.png"
    args = ["--model", str(small_onnx), "--calibration", str(cal_file), "--registered", "--rgb", str(tmp_path / "0001.png"),
            "--depth", str(tmp_path / "0001d.csv"), "--thermal", str(tmp_path / "0001t.csv"), "-o", str(out), "--overlay"]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    assert "modalities rgb, depth, thermal" in printed and "timings ms: register" in printed
    assert cv2.imread(str(out)).shape == (*SMALL_SIZE, 3)
    # 16-bit PNG depth (millimetres) reads as uint16 and is scaled.
    cv2.imwrite(str(tmp_path / "d16.png"), np.round(depth * 1000).astype(np.uint16))
    assert cli.read_frame(tmp_path / "d16.png", "depth").dtype == np.uint16
    args[args.index(str(tmp_path / "0001d.csv"))] = str(tmp_path / "d16.png")
    assert cli.main(args[:-1] + ["--json"]) == 0
    assert json.loads(capsys.readouterr().out)["flags"] == {}


def test_raw_npy_files(small_onnx, cal_file, tmp_path, capsys):
    scene = synthetic_scene(SMALL_CALIBRATION, seed=1)
    for name, arr in (("rgb", scene.rgb), ("depth", scene.depth), ("thermal", scene.thermal)):
        np.save(tmp_path / f"{name}.npy", arr)
    args = ["--model", str(small_onnx), "--calibration", str(cal_file), "-o", str(tmp_path / "m.png"), "--json"]
    args += ["--rgb", str(tmp_path / "rgb.npy"), "--depth", str(tmp_path / "depth.npy")]
    assert cli.main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["modalities"] == ["rgb", "depth"] and summary["flags"] == {"thermal_absent": 1}


def test_bad_files_exit_1_with_one_line(small_onnx, cal_file, tmp_path, capsys):
    (tmp_path / "x.csv").write_text("1,2,oops\n")
    base = ["--model", str(small_onnx), "--calibration", str(cal_file), "-o", str(tmp_path / "m.png")]
    for extra in (["--rgb", str(tmp_path / "missing.png")],
                  ["--rgb", str(tmp_path / "x.csv")],
                  ["--depth", str(tmp_path / "x.csv")]):
        assert cli.main(base + extra) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("omniunet-segment: ")
    assert cli.main(["--model", str(tmp_path / "none.onnx")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_without_export_extra_says_what_to_install(tmp_path):
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['omniunet_export'] = None\n"
        "from omniunet_edge.cli import segment; sys.exit(segment.main(['-o', 'x.png']))"
    )
    env = {"OMNIUNET_CACHE": str(tmp_path), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 1
    assert "pip install '.[export]' in the omniunet-edge checkout" in proc.stderr


def test_figure_side_by_side(small_onnx, cal_file, tmp_path, capsys):
    """--figure: RGB, thermal, prediction and ground truth panels, each the map's size, with
    the prediction panel in the class colours; a legend below."""
    from omniunet_edge.segmenter import Segmenter

    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    scene = synthetic_scene(SMALL_CALIBRATION)
    labels = seg.segment(scene.rgb, scene.depth, scene.thermal).labels
    gt = labels.copy()
    gt[:10] = 3
    cv2.imwrite(str(tmp_path / "gt.png"), gt)
    fig = tmp_path / "fig.png"
    assert cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "-o", str(tmp_path / "m.png"),
                     "--figure", str(fig), "--mask", str(tmp_path / "gt.png")]) == 0
    capsys.readouterr()
    img = cv2.imread(str(fig))[..., ::-1]
    h, w = SMALL_SIZE
    title, gap = 28, 6
    assert img.shape[1] == 4 * w + 3 * gap and img.shape[0] > title + h
    palette = np.array([c.color for c in seg.info.classes], np.uint8)
    pred_panel = img[title:title + h, 2 * (w + gap):2 * (w + gap) + w]
    gt_panel = img[title:title + h, 3 * (w + gap):]
    assert np.array_equal(pred_panel, palette[labels]) and np.array_equal(gt_panel, palette[gt])
    rgb_panel = img[title:title + h, :w]
    assert np.array_equal(rgb_panel, scene.rgb[:, SMALL_CALIBRATION.crop[0]:SMALL_CALIBRATION.crop[1]])
    # A mask of the wrong size is refused.
    cv2.imwrite(str(tmp_path / "small.png"), gt[:-1])
    assert cli.main(["--model", str(small_onnx), "--calibration", str(cal_file), "-o", str(tmp_path / "m.png"),
                     "--figure", str(fig), "--mask", str(tmp_path / "small.png")]) == 1
    assert "the map is 72x104" in capsys.readouterr().err
