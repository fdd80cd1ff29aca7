"""Frame folders with entries the replay cannot use: symlink loops, dangling links, FIFOs,
names that do not pair, sensors missing for the whole run or some frames, outputs inside the
input. Each is said per entry (summary and ``warn``), or refused before anything is read."""

from __future__ import annotations

import hashlib
import json
import os

import cv2
import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.replay.folder import replay_folder
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def folder(root, n=3, *, names=None, thermal=True):
    """rgb/<id>.png, depth/<id>.png (16-bit mm), thermal/<id>.npy for ``names``."""
    names = names or [f"{i:04d}" for i in range(n)]
    for sub in ("rgb", "depth") + (("thermal",) if thermal else ()):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(names):
        s = synthetic_scene(SMALL_CALIBRATION, seed=k)
        cv2.imwrite(str(root / "rgb" / f"{name}.png"), s.rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{name}.png"), np.round(s.depth * 1000).astype(np.uint16))
        if thermal:
            np.save(root / "thermal" / f"{name}.npy", s.thermal)
    return root


def digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_special_entries_are_reported_per_frame(tmp_path, seg):
    root = folder(tmp_path / "in", 2)
    rgb = root / "rgb"
    os.symlink("0100.png", rgb / "0100.png")  # a loop
    os.symlink(tmp_path / "gone.png", rgb / "0101.png")  # dangling
    os.mkfifo(rgb / "0102.png")
    (root / "depth" / "0001.png").unlink()
    os.mkfifo(root / "depth" / "0001.png")  # frame 0001's depth: refused, not "missing"
    summary = replay_folder(seg, root, tmp_path / "out")
    errors = {r["id"]: r["error"] for r in summary["per_frame"] if "error" in r}
    assert summary["frames"] == 5 and summary["segmented"] == 1 and summary["skipped"] == 4
    assert errors["0100"] == f"rgb file {rgb / '0100.png'} is a symbolic link loop"
    assert errors["0101"] == f"rgb file {rgb / '0101.png'} is a dangling symbolic link"
    assert errors["0102"] == f"rgb file {rgb / '0102.png'} is not a regular file (a FIFO)"
    assert errors["0001"] == f"depth file {root / 'depth' / '0001.png'} is not a regular file (a FIFO)"


def test_unpaired_names_are_an_error_naming_the_entry(tmp_path, seg):
    """BASEPROD-style names in the raw layout (depth/0000d.png beside rgb/0000.png) pair
    with nothing: no frame has depth, which is an error unless asked for."""
    root = folder(tmp_path / "in", 2)
    for sub, tag in (("depth", "d"), ("thermal", "t")):
        for p in sorted((root / sub).iterdir()):
            p.rename(p.with_name(f"{p.stem}{tag}{p.suffix}"))
    with pytest.raises(InputError) as err:
        replay_folder(seg, root, tmp_path / "out")
    msg = str(err.value)
    assert "no frame has depth (no file pairs with a frame) or thermal (no file pairs with a frame)" in msg
    assert "depth/0000d.png pairs with no rgb/ frame" in msg and msg.endswith("--modalities rgb")
    assert not (tmp_path / "out").exists()
    lines = []
    summary = replay_folder(seg, root, tmp_path / "out", modalities=("rgb",), warn=lines.append)
    assert summary["segmented"] == 2 and summary["per_frame"][0]["modalities"] == ["rgb"]
    assert lines == summary["unused"] == []  # depth and thermal not asked for: nothing to pair


def test_a_sensor_missing_for_some_frames_is_counted_and_warned_once(tmp_path, seg):
    root = folder(tmp_path / "in", 4)
    (root / "thermal" / "0001.npy").unlink()
    (root / "thermal" / "0003.npy").unlink()
    np.save(root / "thermal" / "0009.npy", np.zeros((2, 2)))  # pairs with nothing
    lines = []
    summary = replay_folder(seg, root, tmp_path / "out", warn=lines.append)
    assert summary["missing"] == {"thermal": ["0001", "0003"]} and summary["segmented"] == 4
    assert summary["unused"] == ["thermal/0009.npy pairs with no rgb/ frame (raw files pair by the same name:"
                                 " rgb/0009<ext> with thermal/0009<ext>)"]
    assert lines == [*summary["unused"], "thermal missing for 2 of 4 frames (0001, 0003): they ran without it (flagged)"]
    assert summary["per_frame"][1]["flags"].get("thermal_absent") == 1


def test_a_sensor_folder_missing_for_the_whole_run_is_an_error(tmp_path, seg):
    root = folder(tmp_path / "in", 2, thermal=False)
    with pytest.raises(InputError, match=r"no frame has thermal \(thermal/ is missing\).*--modalities rgb,depth$"):
        replay_folder(seg, root, tmp_path / "out")
    summary = replay_folder(seg, root, tmp_path / "out", modalities=("rgb", "depth"))
    assert summary["segmented"] == 2 and summary["missing"] == {} and summary["modalities"] == ["rgb", "depth"]


@pytest.mark.parametrize("out", ["rgb", ".", "depth/new", "../in/thermal"])
def test_output_inside_the_input_is_refused_and_the_frames_are_untouched(tmp_path, seg, out):
    root = folder(tmp_path / "in", 2)
    before = digest(root)
    with pytest.raises(InputError, match="is inside the input"):
        replay_folder(seg, root, root / out)
    assert digest(root) == before and not (root / "depth" / "new").exists()


def test_a_summary_that_cannot_be_written_leaves_no_temporary_file(tmp_path, seg):
    root = folder(tmp_path / "in", 1)
    (tmp_path / "out" / "summary.json").mkdir(parents=True)
    with pytest.raises(InputError, match="summary .*summary.json cannot be written: it is a folder"):
        replay_folder(seg, root, tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["0000.png", "summary.json"]


def test_output_folder_refusals(tmp_path, seg):
    root = folder(tmp_path / "in", 1)
    (tmp_path / "link").symlink_to(tmp_path / "nowhere")
    with pytest.raises(InputError, match="is a dangling symbolic link"):
        replay_folder(seg, root, tmp_path / "link")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="cannot be made: .*file is not a folder"):
        replay_folder(seg, root, tmp_path / "file" / "out")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder")
def test_unwritable_output_is_refused(tmp_path, seg):
    root = folder(tmp_path / "in", 1)
    (tmp_path / "ro").mkdir(mode=0o555)
    with pytest.raises(InputError, match="is not writable"):
        replay_folder(seg, root, tmp_path / "ro" / "out")


def test_summary_lists_what_it_could_not_use(tmp_path, seg):
    root = folder(tmp_path / "in", 2)
    os.mkfifo(root / "rgb" / "0005.png")
    replay_folder(seg, root, tmp_path / "out")
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [r["id"] for r in on_disk["per_frame"] if "error" in r] == ["0005"]
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]


def test_baseprod_entries_that_do_not_pair_and_special_images(tmp_path, seg):
    from .test_folder import baseprod_frame

    root = tmp_path / "set"
    baseprod_frame(root, "a", seed=1, depth_name="a.csv")  # raw naming of the depth: pairs with nothing
    with pytest.raises(InputError, match=r"no frame has depth \(no file pairs with a frame\); e.g. depths/a.csv"
                                         r" pairs with no imgs/ frame .*--modalities rgb,thermal$"):
        replay_folder(seg, root, tmp_path / "out")
    (root / "depths" / "a.csv").rename(root / "depths" / "ad.csv")
    os.mkfifo(root / "imgs" / "b.png")
    (root / "imgs" / "c.png").symlink_to(tmp_path / "nowhere.png")
    summary = replay_folder(seg, root, tmp_path / "out", warn=lambda line: None)
    errors = {r["id"]: r["error"] for r in summary["per_frame"] if "error" in r}
    assert summary["segmented"] == 1 and errors == {
        "b": f"rgb file {root / 'imgs' / 'b.png'} is not a regular file (a FIFO)",
        "c": f"rgb file {root / 'imgs' / 'c.png'} is a dangling symbolic link"}
