"""What the export refuses before any work (no model built, no graph exported): INT8 frames
that cannot be used (``--int8-frames DIR``) and an agreement target that is no fraction
(``--min-agreement 99``). Each refusal is one line naming what was wrong."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge.errors import ExportError

from ..conftest import SMALL_SIZE

H, W = SMALL_SIZE


@pytest.fixture
def no_work(monkeypatch):
    """The export's first steps, each failing the test if reached: a refusal must come first."""
    from omniunet_export import exporter

    def reached(*a, **k):
        raise AssertionError("the export started work before refusing")

    for name in ("untrained_model", "load_checkpoint", "_export_proto", "_lower"):
        monkeypatch.setattr(exporter, name, reached)
    return exporter


def frames(root, n):
    from ..replay.test_folder import baseprod_frame

    for k in range(n):
        baseprod_frame(root, str(k), seed=50 + k, fmt="%.2f")
    return root


def refused(exporter, tmp_path, **kwargs) -> str:
    kwargs = {"height": H, "width": W, "precision": "int8", "untrained": True, **kwargs}
    with pytest.raises(ExportError) as err:
        exporter.export_onnx(None, tmp_path / "out" / "m.onnx", **kwargs)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_unusable_int8_frames_are_refused_before_any_work(no_work, tmp_path):
    (tmp_path / "empty").mkdir()
    assert "no imgs/ folder" in refused(no_work, tmp_path, int8_frames=tmp_path / "empty")
    (tmp_path / "empty" / "imgs").mkdir()
    assert refused(no_work, tmp_path, int8_frames=tmp_path / "empty").startswith("int8 frames: no images in ")
    assert "does not exist" in refused(no_work, tmp_path, int8_frames=tmp_path / "nowhere")
    one = frames(tmp_path / "one", 1)
    assert refused(no_work, tmp_path, int8_frames=one).endswith("need at least 2 frames (calibration and held-out),"
                                                                 " found 1")
    # FP16's gate holds frames out of the same folder: refused first there too.
    assert "found 1" in refused(no_work, tmp_path, int8_frames=one, precision="fp16")


def test_a_wrong_size_thermal_csv_is_named_with_both_sizes(no_work, tmp_path):
    root = frames(tmp_path / "set", 3)
    bad = root / "thermals" / "1t.csv"
    np.savetxt(bad, np.zeros((H - 2, W)), delimiter=",", fmt="%.1f")
    msg = refused(no_work, tmp_path, int8_frames=root)
    assert msg == (f"int8 frames: {bad}: the thermal frame is {H - 2}x{W}, expected {H}x{W} (the model's input size;"
                   " registered frames; --height/--width set the export's size)")
    np.savetxt(bad, np.zeros((H, W)), delimiter=",", fmt="%.1f")
    (root / "depths" / "2d.csv").write_text("1,2\nx,y\n")  # unreadable: the reader names it
    assert f"{root / 'depths' / '2d.csv'}" in refused(no_work, tmp_path, int8_frames=root)


def test_frames_that_can_be_used_pass_the_check(tmp_path):
    from omniunet_export.precision import check_int8_frames

    n, evidence = check_int8_frames(frames(tmp_path / "set", 3), H, W)
    assert n == 3 and evidence.distinct == 3 and evidence.varied == {"rgb": 3, "depth": 3, "thermal": 3}
    assert evidence.refusal() is None


@pytest.fixture
def no_export(monkeypatch):
    """The export's graph work, failing the test if reached (the model itself may be built:
    its sensors decide which of the frames' sensors must vary)."""
    from omniunet_export import exporter

    def reached(*a, **k):
        raise AssertionError("the export started its graph work before refusing")

    for name in ("_export_proto", "_lower"):
        monkeypatch.setattr(exporter, name, reached)
    return exporter


def test_identical_frames_are_no_evidence(no_export, tmp_path):
    """Twelve copies of one frame: the gate would certify agreement on one scene."""
    root = tmp_path / "same"
    for k in range(12):
        from ..replay.test_folder import baseprod_frame

        baseprod_frame(root, str(k), seed=7, fmt="%.2f")
    msg = refused(no_export, tmp_path, int8_frames=root)
    assert msg.startswith(f"int8 frames: {root}: the frames carry no evidence: 1 distinct frame (at least 2 needed)")
    assert "(12 frames, 1 distinct; rgb varied in 12, depth in 12, thermal in 12)" in msg


def test_blank_frames_are_no_evidence(no_export, tmp_path):
    """Black RGB, zero depth, constant thermal in every frame: every sensor named."""
    import cv2

    root = tmp_path / "blank"
    for sub in ("imgs", "depths", "thermals"):
        (root / sub).mkdir(parents=True)
    for k in range(6):
        cv2.imwrite(str(root / "imgs" / f"{k}.png"), np.zeros((H, W, 3), np.uint8))
        np.savetxt(root / "depths" / f"{k}d.csv", np.zeros((H, W)), delimiter=",", fmt="%.1f")
        np.savetxt(root / "thermals" / f"{k}t.csv", np.full((H, W), 20.0), delimiter=",", fmt="%.1f")
    msg = refused(no_export, tmp_path, int8_frames=root)
    assert "1 distinct frame (at least 2 needed); rgb and depth and thermal never varied" in msg, msg
    assert "rgb varied in 0 (constant in 6), depth in 0 (invalid: NaN or no depth in 6), thermal in 0 (constant in 6)" \
        in msg, msg


def test_thermal_nan_in_every_frame_is_no_evidence(no_export, tmp_path):
    """Frames that differ, but whose thermal is NaN throughout: the gate would never exercise
    thermal, so its agreement says nothing of it."""
    root = frames(tmp_path / "nan", 6)
    for k in range(6):
        np.savetxt(root / "thermals" / f"{k}t.csv", np.full((H, W), np.nan), delimiter=",", fmt="%.2f")
    msg = refused(no_export, tmp_path, int8_frames=root)
    assert msg.startswith(f"int8 frames: {root}: the frames carry no evidence: thermal never varied"), msg
    assert "6 frames, 6 distinct; rgb varied in 6, depth in 6, thermal in 0 (invalid: NaN or no depth in 6)" in msg
    assert "or no --int8-frames for the built-in scenes" in msg


@pytest.mark.parametrize("value", [99, 99.0, 0, 0.0, -0.5, 1.0001, float("nan"), float("inf")])
def test_min_agreement_outside_0_1_is_refused_before_any_work(no_work, tmp_path, value):
    msg = refused(no_work, tmp_path, min_agreement=value)
    assert msg.startswith("min_agreement is a fraction of the labels in (0, 1] (0.99 for 99 %)")
    if value == 99:
        assert msg.endswith("got 99; for 99 % pass 0.99")


def test_min_agreement_is_refused_by_the_library_and_at_parsing(tmp_path, capsys):
    from omniunet_export import cli
    from omniunet_export.precision import check_min_agreement, lower_precision

    assert check_min_agreement(0.99) == 0.99 and check_min_agreement(1) == 1.0 and check_min_agreement(None) is None
    with pytest.raises(ExportError, match="0.99 for 99 %"):
        lower_precision(tmp_path / "absent.onnx", tmp_path / "q.onnx", "int8", height=H, width=W, min_agreement=99)
    with pytest.raises(SystemExit) as err:
        cli.main(["--untrained", "--precision", "int8", "--min-agreement", "99"])
    assert err.value.code == 2
    line = capsys.readouterr().err.splitlines()[-1]
    assert line == ("omniunet-export: error: argument --min-agreement: min_agreement is a fraction of the labels in"
                    " (0, 1] (0.99 for 99 %), got 99; for 99 % pass 0.99")
    assert cli.build_parser().parse_args(["--untrained", "--min-agreement", "0.99"]).min_agreement == 0.99


@pytest.mark.parametrize("value", ["-1", "nan", "soon"])
def test_int8_budget_is_checked_at_parsing_and_by_the_library(no_work, tmp_path, value, capsys):
    from omniunet_export import cli

    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["--untrained", "--int8-budget-s", value])
    assert "--int8-budget-s" in capsys.readouterr().err
    if value != "soon":
        assert "budget must be at least 0 seconds" in refused(no_work, tmp_path, int8_budget_s=float(value))
    assert cli.build_parser().parse_args(["--untrained", "--int8-budget-s", "inf"]).int8_budget_s == float("inf")
