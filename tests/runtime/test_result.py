"""``Segmentation``'s outputs: arguments checked with one-line InputErrors, files written
atomically, an unusable map's convention."""

from __future__ import annotations

import math
import os
import stat

import cv2
import numpy as np
import pytest

from omniunet_edge import contract
from omniunet_edge import result as result_module
from omniunet_edge.errors import InputError
from omniunet_edge.result import UNKNOWN_COST, Segmentation


@pytest.fixture
def seg_result() -> Segmentation:
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 8, (12, 16), dtype=np.uint8)
    labels[0, 0] = 0
    return Segmentation(labels=labels, confidence=rng.uniform(0.2, 1, (12, 16)).astype(np.float32),
                        classes=contract.BASEPROD_CLASSES, modalities=("rgb",))


def one_line(fn, match=None) -> str:
    with pytest.raises(InputError, match=match) as err:
        fn()
    msg = str(err.value)
    assert msg and "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("void_cost", [math.nan, math.inf, -math.inf, -1, -1e-9, "10", True, [1], np.float32("nan")])
def test_bad_void_cost(seg_result, void_cost):
    one_line(lambda: seg_result.cost_map(void_cost=void_cost), match="void_cost")


def test_good_void_cost(seg_result):
    for v in (0, 255, 3.5, np.float32(7), np.int64(9)):
        cost = seg_result.cost_map(void_cost=v)
        assert cost[0, 0] == np.float32(v) and np.isfinite(cost).all()
    assert seg_result.cost_map()[0, 0] == 0


@pytest.mark.parametrize("alpha", ["0.5", math.nan, True, False, None, -0.1, 1.1, math.inf, [0.5]])
def test_bad_alpha(seg_result, alpha):
    one_line(lambda: seg_result.overlay(np.zeros((12, 16, 3), np.uint8), alpha), match="alpha")


def test_good_alpha(seg_result):
    rgb = np.full((12, 16, 3), 100, np.uint8)
    for a in (0, 1, 0.25, np.float64(0.5), np.float32(0.75)):
        assert seg_result.overlay(rgb, a).shape == (12, 16, 3)
    assert np.array_equal(seg_result.overlay(rgb, 0), rgb)


@pytest.mark.parametrize("name", ["map.txt", "map", "map.PNG.bak", "map.onnx", "map.", "map.npy"])
def test_save_unknown_extension(seg_result, tmp_path, name):
    msg = one_line(lambda: seg_result.save(tmp_path / name), match="unknown extension")
    assert ".png" in msg and ".npz" in msg
    assert list(tmp_path.iterdir()) == []


def test_save_into_a_missing_folder(seg_result, tmp_path):
    one_line(lambda: seg_result.save(tmp_path / "no" / "such" / "map.png"), match="does not exist")
    one_line(lambda: seg_result.save(tmp_path / "missing" / "map.npz"), match="does not exist")
    (tmp_path / "file").write_text("x")
    one_line(lambda: seg_result.save(tmp_path / "file" / "map.png"), match="does not exist")
    (tmp_path / "dir.png").mkdir()
    one_line(lambda: seg_result.save(tmp_path / "dir.png"), match="folder")
    one_line(lambda: seg_result.save(42), match="path")


@pytest.mark.parametrize("ext", [".png", ".jpg", ".jpeg", ".bmp", ".PNG"])
def test_save_images(seg_result, tmp_path, ext):
    p = seg_result.save(tmp_path / f"map{ext}")
    img = cv2.imread(str(p))[..., ::-1]
    if ext.lower() in (".png", ".bmp"):
        assert np.array_equal(img, seg_result.colorize())
    assert img.shape == (12, 16, 3)
    assert [x.name for x in tmp_path.iterdir()] == [p.name]  # no temporary left
    mode = stat.S_IMODE(os.stat(p).st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask  # a plain open()'s mode, not mkstemp's 0600


def test_save_npz(seg_result, tmp_path):
    npz = np.load(seg_result.save(str(tmp_path / "map.npz")))
    assert np.array_equal(npz["labels"], seg_result.labels) and np.array_equal(npz["cost"], seg_result.cost_map())
    assert bool(npz["usable"]) and np.array_equal(npz["confidence"], seg_result.confidence)


@pytest.mark.parametrize("ext", [".png", ".npz"])
def test_a_failed_save_leaves_no_partial_file(seg_result, tmp_path, monkeypatch, ext):
    target = tmp_path / f"map{ext}"
    target.write_bytes(b"the previous map")

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(result_module.os, "replace", failing_replace)
    one_line(lambda: seg_result.save(target), match="No space left")
    assert target.read_bytes() == b"the previous map"
    assert [x.name for x in tmp_path.iterdir()] == [target.name]


def test_a_write_that_fails_midway_leaves_nothing(seg_result, tmp_path, monkeypatch):
    def half_written(f, **arrays):
        f.write(b"PK\x03\x04 half an archive")
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(result_module.np, "savez_compressed", half_written)
    one_line(lambda: seg_result.save(tmp_path / "map.npz"), match="Input/output error")
    assert list(tmp_path.iterdir()) == []


def test_unusable_map_saves_and_costs_unknown(tmp_path):
    r = Segmentation.unusable((12, 16), contract.BASEPROD_CLASSES, ("rgb",), {}, 5)
    assert not r.usable and r.flags == {"model_output_invalid": 5}
    assert np.all(r.cost_map(void_cost=3) == UNKNOWN_COST) and UNKNOWN_COST == 255.0
    assert np.all(cv2.imread(str(r.save(tmp_path / "u.png"))) == 0)
    npz = np.load(r.save(tmp_path / "u.npz"))
    assert not bool(npz["usable"]) and np.all(npz["cost"] == UNKNOWN_COST) and not npz["labels"].any()
    one_line(lambda: r.cost_map(void_cost=math.nan), match="void_cost")  # arguments still checked


def test_unusable_map_of_a_table_without_costs():
    classes = tuple(contract.TerrainClass(c.index, c.name, c.color, None) for c in contract.BASEPROD_CLASSES)
    r = Segmentation.unusable((4, 4), classes, ("rgb",), {}, 16)
    assert np.all(r.cost_map() == UNKNOWN_COST)
