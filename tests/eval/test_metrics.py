"""omniunet-eval: the paper's metrics by hand, then the whole runner on generated sets in
the labelled BASEPROD layout."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from omniunet_edge.cli import eval as eval_cli
from omniunet_edge.contract import BASEPROD_CLASSES, TerrainClass
from omniunet_edge.errors import InputError
from omniunet_edge.eval.metrics import Evaluation, confusion, image_metrics
from omniunet_edge.frames import read_frame, read_mask
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE

THREE = tuple(TerrainClass(i, n, (40 * i, 0, 0)) for i, n in enumerate(("void", "a", "b")))

# Image 1 (2x4) and image 2 (2x2); the figures below are worked out by hand in the comments.
GT1 = np.array([[0, 1, 1, 2], [1, 1, 2, 2]])
PR1 = np.array([[1, 1, 2, 2], [1, 0, 2, 2]])
GT2 = np.ones((2, 2), int)
PR2 = np.ones((2, 2), int)


def test_image_metrics_by_hand():
    c = confusion(GT1, PR1, 3)
    ex = image_metrics(c, "void_excluded")
    # GT void pixel (0,0) not counted. a: TP 2 ((0,1),(1,0)), FN 2 ((0,2)->b, (1,1)->void), FP 0.
    assert ex["pa"][1] == 0.5 and ex["iou"][1] == 0.5 and ex["dice"][1] == pytest.approx(4 / 6)
    assert ex["precision"][1] == 1.0 and ex["recall"][1] == 0.5
    # b: TP 3, FN 0, FP 1 ((0,2)).
    assert ex["pa"][2] == 1.0 and ex["iou"][2] == 0.75 and ex["dice"][2] == pytest.approx(6 / 7)
    assert ex["precision"][2] == 0.75
    assert np.isnan(ex["pa"][0]) and ex["total_pa"] == pytest.approx(5 / 7)
    inc = image_metrics(c, "void_included")
    # void: TP 0, FN 1, FP 1 ((1,1)). a: TP 2, FN 2, FP 1 ((0,0)). b as above.
    assert inc["pa"][0] == 0 and inc["iou"][0] == 0 and inc["precision"][0] == 0
    assert inc["iou"][1] == pytest.approx(2 / 5) and inc["dice"][1] == pytest.approx(4 / 7)
    assert inc["precision"][1] == pytest.approx(2 / 3) and inc["total_pa"] == pytest.approx(5 / 8)


def test_class_absent_from_an_image_is_left_out():
    m = image_metrics(confusion(GT2, PR2, 3), "void_included")
    assert np.isnan(m["iou"][0]) and np.isnan(m["iou"][2]) and m["iou"][1] == 1.0
    # Predicted but not in the ground truth: IoU 0 and precision 0 count; PA is undefined.
    fp_only = image_metrics(confusion(GT2, np.array([[1, 2], [1, 1]]), 3), "void_excluded")
    assert fp_only["iou"][2] == 0 and fp_only["precision"][2] == 0 and np.isnan(fp_only["pa"][2])


def test_set_figures_by_hand():
    ev = Evaluation(THREE)
    ev.add("one", GT1, PR1)
    ev.add("two", GT2, PR2)
    ex = ev.reading("void_excluded")
    assert set(ex["classes"]) == {"a", "b"}
    a, b = ex["classes"]["a"], ex["classes"]["b"]
    assert a["pa"] == 0.75 and a["iou"] == 0.75 and a["dice"] == pytest.approx((4 / 6 + 1) / 2) and a["images"] == 2
    assert b["pa"] == 1.0 and b["iou"] == 0.75 and b["images"] == 1  # b is not in image two
    assert ex["mean_pa"] == pytest.approx(0.875) and ex["mean_iou"] == pytest.approx(0.75)
    assert ex["total_pa"] == pytest.approx((5 / 7 + 1) / 2) and ex["total_pa_pooled"] == pytest.approx(9 / 11)
    inc = ev.reading("void_included")
    assert inc["classes"]["void"] == {"pa": 0.0, "iou": 0.0, "dice": 0.0, "precision": 0.0, "recall": 0.0, "images": 1}
    assert inc["classes"]["a"]["iou"] == pytest.approx(0.7)
    assert inc["mean_pa"] == pytest.approx((0 + 0.75 + 1) / 3) and inc["mean_iou"] == pytest.approx((0 + 0.7 + 0.75) / 3)
    assert inc["total_pa"] == pytest.approx(0.8125) and inc["total_pa_pooled"] == pytest.approx(0.75)
    assert ev.total_confusion.sum() == 12
    with pytest.raises(InputError, match="no images"):
        Evaluation(THREE).reading("void_excluded")


# -- the runner on a generated labelled set -----------------------------------------------


def write_set(root, seg, classes, n=3, colour_masks=False, thermal=True, depth=True, shift=(1,)):
    """A labelled set in the BASEPROD layout from synthetic scenes. Masks: image 0 is the
    model's own prediction (all right); image k in ``shift`` is the prediction moved one
    class up, void never used (all wrong); the rest equal the prediction. Returns the
    predictions (read back from the files, as the runner reads them)."""
    for d in ("imgs", "depths", "thermals", "masks"):
        (root / d).mkdir(parents=True, exist_ok=True)
    reg = Registrar(SMALL_CALIBRATION)
    preds = []
    for k in range(n):
        s = synthetic_scene(SMALL_CALIBRATION, seed=k)
        d = s.depth.astype(np.float64)
        i = f"{k:04d}"
        cv2.imwrite(str(root / "imgs" / f"{i}.png"), np.ascontiguousarray(reg.crop(s.rgb))[..., ::-1])
        if depth:
            np.savetxt(root / "depths" / f"{i}d.csv", reg.crop(d), delimiter=",", fmt="%.2f")
        if thermal:
            np.savetxt(root / "thermals" / f"{i}t.csv", reg.register(s.thermal.astype(np.float64), d),
                       delimiter=",", fmt="%.2f")
        rgb = read_frame(root / "imgs" / f"{i}.png", "rgb")
        dep = read_frame(root / "depths" / f"{i}d.csv", "depth") if depth else None
        th = read_frame(root / "thermals" / f"{i}t.csv", "thermal") if thermal else None
        pred = seg.segment_registered(rgb, dep, th).labels
        preds.append(pred)
        gt = (pred % (len(classes) - 1)) + 1 if k in shift else pred
        if colour_masks:
            cv2.imwrite(str(root / "masks" / f"{i}_mask.png"),
                        np.array([c.color for c in classes], np.uint8)[gt][..., ::-1])
        else:
            cv2.imwrite(str(root / "masks" / f"{i}_mask.png"), gt.astype(np.uint8))
    return preds


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def test_omniunet_eval_on_a_generated_set(tmp_path, seg, small_onnx, capsys):
    preds = write_set(tmp_path / "set", seg, BASEPROD_CLASSES, n=3, shift=(1,))
    out = tmp_path / "out"
    out.mkdir()
    rc = eval_cli.main(["--model", str(small_onnx), "--data", str(tmp_path / "set"), "--device", "cpu",
                        "--json", str(out / "m.json"), "--csv", str(out / "m.csv"),
                        "--confusion", str(out / "c.png"), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0
    res = json.loads((out / "m.json").read_text())
    assert res["images"] == 3 and res["ids"] == ["0000", "0001", "0002"]
    for reading in ("void_excluded", "void_included"):
        r = res["readings"][reading]
        # Images 0 and 2 all right, image 1 all wrong (its mask has no void: the shift skips 0).
        assert r["total_pa"] == pytest.approx(2 / 3)
        gt1 = (preds[1] % 7) + 1
        if reading == "void_included":
            assert r["total_pa_pooled"] == pytest.approx(2 / 3)
        else:  # void pixels of images 0 and 2 are not counted
            right = sum(int(np.count_nonzero(p)) for p in (preds[0], preds[2]))
            assert r["total_pa_pooled"] == pytest.approx(right / (right + gt1.size))
        for c in BASEPROD_CLASSES:
            row = r["classes"].get(c.name)
            if row is None:
                continue
            in_gt = [c.index in np.unique(g) for g in (preds[0], gt1, preds[2])]
            if not any(in_gt):
                assert row["pa"] is None
                continue
            # PA: 1 in images 0 and 2 where c is in the mask, 0 in image 1.
            expect = [1.0, 0.0, 1.0]
            assert row["pa"] == pytest.approx(np.mean([e for e, g in zip(expect, in_gt) if g]))
    assert "paper PA" in text and "80.37" in text and "[void_excluded]" in text and "[void_included]" in text
    rows = list(csv.reader((out / "m.csv").open()))
    assert rows[0] == ["reading", "class", "index", "pa", "iou", "dice", "precision", "recall", "images"]
    png = cv2.imread(str(out / "c.png"))
    assert png is not None and png.shape[0] > 8 * 44


def test_eval_split_limit_and_missing_thermal(tmp_path, seg, small_onnx, capsys):
    write_set(tmp_path / "set", seg, BASEPROD_CLASSES, n=3, thermal=False, shift=())
    (tmp_path / "split.txt").write_text("# val\n0002\n0000\n")
    rc = eval_cli.main(["--model", str(small_onnx), "--data", str(tmp_path / "set"), "--device", "cpu",
                        "--split", str(tmp_path / "split.txt"), "--json", str(tmp_path / "m.json"),
                        "--confusion", str(tmp_path / "c.png"), "--no-progress"])
    assert rc == 0
    res = json.loads((tmp_path / "m.json").read_text())
    assert res["ids"] == ["0002", "0000"] and res["readings"]["void_excluded"]["total_pa"] == 1.0
    (tmp_path / "bad.txt").write_text("9999\n")
    assert eval_cli.main(["--model", str(small_onnx), "--data", str(tmp_path / "set"), "--split",
                          str(tmp_path / "bad.txt"), "--no-progress"]) == 1
    assert "lists 1 ids without an image" in capsys.readouterr().err


def test_eval_refuses_a_wrong_mask(tmp_path, seg, small_onnx, capsys):
    write_set(tmp_path / "set", seg, BASEPROD_CLASSES, n=1, shift=())
    cv2.imwrite(str(tmp_path / "set" / "masks" / "0000_mask.png"), np.full(SMALL_SIZE, 9, np.uint8))
    assert eval_cli.main(["--model", str(small_onnx), "--data", str(tmp_path / "set"), "--no-progress",
                          "--confusion", str(tmp_path / "c.png")]) == 1
    err = capsys.readouterr().err
    assert "image 0000: mask" in err and "holds class 9; the model has 8 classes" in err


def test_colour_mask_lookup(tmp_path):
    classes = tuple(TerrainClass(i, f"c{i}", (i * 10, 255 - i * 10, i)) for i in range(25))
    idx = np.arange(72 * 104).reshape(SMALL_SIZE) % 25
    cv2.imwrite(str(tmp_path / "m.png"), np.array([c.color for c in classes], np.uint8)[idx][..., ::-1])
    assert np.array_equal(read_mask(tmp_path / "m.png", classes), idx)
    rgb = np.zeros((*SMALL_SIZE, 3), np.uint8)
    rgb[:] = classes[0].color
    rgb[3, 4] = (1, 2, 3)
    cv2.imwrite(str(tmp_path / "bad.png"), rgb[..., ::-1])
    with pytest.raises(InputError, match=r"colour \(1, 2, 3\) at 1 pixels"):
        read_mask(tmp_path / "bad.png", classes)


def test_rugd_style_model_rgb_only(tmp_path, small_config, capsys):
    """25 classes, RGB only, colour masks: the RUGD case."""
    from dataclasses import replace

    from omniunet_export.exporter import export_onnx

    classes = tuple(TerrainClass(i, f"rugd{i}", ((37 * i) % 256, (91 * i) % 256, (13 * i) % 256)) for i in range(25))
    cfg = replace(small_config, n_classes=25, modalities=("rgb",))
    model = export_onnx(None, tmp_path / "rugd.onnx", height=SMALL_SIZE[0], width=SMALL_SIZE[1], classes=classes,
                        untrained=True, untrained_config=cfg, verify=False)
    seg = Segmenter(model, device="cpu", calibration=SMALL_CALIBRATION)
    assert seg.info.n_classes == 25 and seg.info.modalities == ("rgb",)
    write_set(tmp_path / "set", seg, classes, n=2, colour_masks=True, depth=False, thermal=False, shift=())
    rc = eval_cli.main(["--model", str(model), "--data", str(tmp_path / "set"), "--modalities", "rgb",
                        "--json", str(tmp_path / "m.json"), "--confusion", str(tmp_path / "c.png"), "--no-progress"])
    assert rc == 0
    res = json.loads((tmp_path / "m.json").read_text())
    assert len(res["classes"]) == 25 and res["modalities"] == ["rgb"]
    assert res["readings"]["void_included"]["total_pa"] == 1.0
    assert "paper: rugd" in capsys.readouterr().out
