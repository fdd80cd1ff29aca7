"""FIFOs and other special files where a tool expects a model, a bag's metadata or a frame,
run as a user runs the tools (a subprocess, with a timeout so that a regression fails instead
of hanging the suite): one line on stderr, exit status 1, never a block or a traceback. And
the broadcast view that once made ``segment_tensor`` copy 2^44 values."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE

#: Seconds a tool may take to refuse a special file (it starts Python, imports, refuses).
REFUSE_S = 120


def tool(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True,
                          timeout=REFUSE_S, stdin=subprocess.DEVNULL)


def one_error_line(proc: subprocess.CompletedProcess, prog: str) -> str:
    lines = [line for line in proc.stderr.splitlines() if not line.startswith(("INFO:", "WARNING:"))]
    assert proc.returncode == 1 and len(lines) == 1 and lines[0].startswith(f"{prog}: "), proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def test_a_fifo_as_the_model(tmp_path):
    """The metadata reader opened the model before the regular-file check: a FIFO blocked
    omniunet-segment and omniunet-check for ever."""
    os.mkfifo(tmp_path / "model.onnx")
    seg = one_error_line(tool("omniunet_edge.cli.segment", "--model", str(tmp_path / "model.onnx"),
                              "-o", str(tmp_path / "t.png")), "omniunet-segment")
    assert "model.onnx" in seg and "is not a regular file" in seg
    check = one_error_line(tool("omniunet_edge.cli.check", str(tmp_path / "model.onnx")), "omniunet-check")
    assert "model.onnx" in check and "is not a regular file" in check


def test_the_metadata_reader_never_blocks_on_a_fifo(tmp_path):
    from omniunet_edge.onnxfile import graph_op_types, metadata

    os.mkfifo(tmp_path / "m.onnx")
    for reader in (metadata, graph_op_types):
        box: list[BaseException] = []
        t = threading.Thread(target=lambda: box.append(pytest.raises(OSError, reader, tmp_path / "m.onnx").value),
                             daemon=True)
        t.start()
        t.join(30)
        assert not t.is_alive(), f"{reader.__name__} blocked on a FIFO"
        assert "is not a regular file (a FIFO)" in str(box[0])


def test_a_fifo_as_the_bag_metadata(tmp_path, small_onnx):
    pytest.importorskip("rosbags")
    from ..replay.test_bag_damage import make_bag
    from ..replay.test_bag import scenes

    bag = make_bag(tmp_path / "in", "sqlite3", scenes(1))
    (bag / "metadata.yaml").unlink()
    os.mkfifo(bag / "metadata.yaml")
    line = one_error_line(tool("omniunet_edge.cli.segment", "--model", str(small_onnx), "--bag", str(bag),
                               "-o", str(tmp_path / "out"), "--no-progress"), "omniunet-segment")
    assert "metadata.yaml is not a regular file (a FIFO)" in line and not (tmp_path / "out").exists()


def test_a_fifo_as_a_frame_is_one_skipped_frame(tmp_path, small_onnx):
    from ..replay.test_folder_hostile import folder

    root = folder(tmp_path / "in", 2)
    os.mkfifo(root / "rgb" / "0007.png")
    proc = tool("omniunet_edge.cli.segment", "--model", str(small_onnx), "--frames", str(root),
                "-o", str(tmp_path / "out"), "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert f"omniunet-segment: frame 0007 skipped: rgb file {root / 'rgb' / '0007.png'} is not a regular file (a FIFO)" \
        in proc.stderr
    assert "segmented 2" in proc.stdout and "skipped 1" in proc.stdout


def test_a_broadcast_view_as_modalities_is_refused_before_any_copy(small_onnx):
    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    image = np.zeros((1, 5, *SMALL_SIZE), np.float32)
    huge = np.broadcast_to(np.float32(1), (1 << 44,))  # 64 TiB if it were copied
    with pytest.raises(InputError, match=r"modalities must be 3 weights .* got \(17592186044416,\) float32"):
        seg.segment_tensor(image, huge)
    with pytest.raises(InputError, match="modalities must be 3 weights"):
        seg.segment_tensor(image, np.broadcast_to(np.float32(1), (1 << 22, 1 << 22)))
    assert seg.segment_tensor(image, np.broadcast_to(np.float32(1), (3,))).labels.shape == SMALL_SIZE
