"""frames.read_frame / read_mask / LabelledSet on hostile files: corrupt, empty, a folder, a
FIFO, a device, huge (by size or by header): one-line InputError, never a hang or a
traceback. Real files only."""

from __future__ import annotations

import os
import struct
import threading
import zlib

import cv2
import numpy as np
import pytest

from omniunet_edge import frames
from omniunet_edge.contract import BASEPROD_CLASSES
from omniunet_edge.errors import InputError
from omniunet_edge.frames import LabelledSet, read_bytes, read_frame, read_mask


def refused(fn, *args, match: str) -> str:
    with pytest.raises(InputError, match=match) as err:
        fn(*args)
    msg = str(err.value)
    assert "\n" not in msg and len(msg) < 600, msg
    return msg


def in_thread(fn, *args, timeout: float = 10.0):
    """Run ``fn`` in a thread; fail (instead of hanging the suite) if it blocks."""
    box: dict = {}

    def run():
        try:
            box["value"] = fn(*args)
        except Exception as exc:  # noqa: BLE001 - handed back to the test
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        pytest.fail(f"{fn.__name__}{args} blocked")
    return box


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_header_only(width: int, height: int) -> bytes:
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + png_chunk(b"IEND", b""))


def npy_header(shape, descr="<f8") -> bytes:
    import io

    f = io.BytesIO()
    np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False, "shape": shape})
    return f.getvalue()


# -- files that are not what their name says -------------------------------------------


@pytest.mark.parametrize("suffix,kind", [(".png", "rgb"), (".csv", "depth"), (".npy", "thermal"), (".jpg", "rgb")])
def test_empty_file(tmp_path, suffix, kind):
    (tmp_path / f"x{suffix}").write_bytes(b"")
    refused(read_frame, tmp_path / f"x{suffix}", kind, match="is empty")


@pytest.mark.parametrize("suffix", [".png", ".csv", ".npy", ".tif"])
def test_directory(tmp_path, suffix):
    (tmp_path / f"d{suffix}").mkdir()
    refused(read_frame, tmp_path / f"d{suffix}", "depth", match=r"not a regular file \(a directory\)")


@pytest.mark.parametrize("suffix", [".png", ".csv", ".npy"])
def test_fifo_does_not_block(tmp_path, suffix):
    fifo = tmp_path / f"f{suffix}"
    os.mkfifo(fifo)
    box = in_thread(read_frame, fifo, "thermal")
    assert isinstance(box.get("error"), InputError) and "a FIFO" in str(box["error"])


@pytest.mark.parametrize("suffix", [".png", ".csv", ".npy"])
def test_link_to_dev_zero_is_not_read(tmp_path, suffix):
    link = tmp_path / f"z{suffix}"
    link.symlink_to("/dev/zero")
    box = in_thread(read_frame, link, "depth")
    assert isinstance(box.get("error"), InputError) and "a device" in str(box["error"])


def test_dangling_link_and_missing(tmp_path):
    (tmp_path / "gone.png").symlink_to(tmp_path / "nowhere.png")
    refused(read_frame, tmp_path / "gone.png", "rgb", match="is a dangling symbolic link")
    (tmp_path / "loop.png").symlink_to(tmp_path / "loop.png")
    refused(read_frame, tmp_path / "loop.png", "rgb", match="is a symbolic link loop")
    refused(read_frame, tmp_path / "none.csv", "depth", match="does not exist")


def test_corrupt_and_truncated_images(tmp_path):
    rgb = (np.arange(40 * 50 * 3) % 251).astype(np.uint8).reshape(40, 50, 3)
    png = cv2.imencode(".png", rgb)[1].tobytes()
    jpg = cv2.imencode(".jpg", rgb)[1].tobytes()
    (tmp_path / "noise.png").write_bytes(os.urandom(2000))
    refused(read_frame, tmp_path / "noise.png", "rgb", match="not a PNG, JPEG or TIFF")
    (tmp_path / "text.png").write_text("not an image")
    refused(read_frame, tmp_path / "text.png", "rgb", match="cannot decode")
    for cut in (9, 30, len(png) // 2, len(png) - 13):
        (tmp_path / "cut.png").write_bytes(png[:cut])
        refused(read_frame, tmp_path / "cut.png", "rgb", match="cannot decode")
    (tmp_path / "cut.jpg").write_bytes(jpg[:20])
    refused(read_frame, tmp_path / "cut.jpg", "rgb", match="cannot decode")
    # The untouched files still read.
    (tmp_path / "ok.png").write_bytes(png)
    (tmp_path / "ok.jpg").write_bytes(jpg)
    assert np.array_equal(read_frame(tmp_path / "ok.png", "rgb"), rgb[..., ::-1])
    assert read_frame(tmp_path / "ok.jpg", "rgb").shape == (40, 50, 3)


def test_png_header_declaring_a_huge_image_is_refused_before_decoding(tmp_path):
    (tmp_path / "bomb.png").write_bytes(png_header_only(100_000, 100_000))
    refused(read_frame, tmp_path / "bomb.png", "rgb", match=r"100000x100000; a frame is at most 16384")
    (tmp_path / "wide.png").write_bytes(png_header_only(20_000, 10))
    refused(read_frame, tmp_path / "wide.png", "rgb", match="at most 16384 pixels a side")
    refused(read_mask, tmp_path / "bomb.png", BASEPROD_CLASSES, match="100000x100000")


def test_oversized_file_is_refused_by_its_size(tmp_path):
    big = tmp_path / "big.csv"
    with open(big, "wb") as f:  # sparse: no disk space used, and never read
        f.truncate(frames.MAX_FRAME_BYTES + 1)
    refused(read_frame, big, "depth", match=f"at most {frames.MAX_FRAME_BYTES} are read")
    small = tmp_path / "small.txt"
    small.write_bytes(b"x" * 11)
    refused(read_bytes, small, "split file", 10, match="11 bytes; at most 10")


# -- CSV -------------------------------------------------------------------------------


@pytest.mark.parametrize("text,match", [
    ("  \n\n", "holds no values|cannot read depth file"),
    ("\n\n", "holds no values"),
    ("# only a comment\n", "holds no values"),
    ("1,2,3\n4,5\n", "cannot read depth file"),
    ("1,2,oops\n", "cannot read depth file"),
    ("\x00\x01\x02", "cannot read depth file"),
])
def test_bad_csv(tmp_path, text, match):
    (tmp_path / "d.csv").write_text(text)
    refused(read_frame, tmp_path / "d.csv", "depth", match=match)


def test_csv_binary_garbage(tmp_path):
    (tmp_path / "d.csv").write_bytes(b"\xff\xfe\x00\x81" * 100)
    refused(read_frame, tmp_path / "d.csv", "depth", match="cannot read depth file")


def test_csv_reads(tmp_path):
    (tmp_path / "d.csv").write_text("1.5,2\nnan,4\n")
    arr = read_frame(tmp_path / "d.csv", "depth")
    assert arr.shape == (2, 2) and np.isnan(arr[1, 0])


# -- NPY -------------------------------------------------------------------------------


def test_npy_header_declaring_32_tib_is_refused_before_loading(tmp_path):
    path = tmp_path / "huge.npy"
    path.write_bytes(npy_header((2**21, 2**21)) + b"\x00" * 64)  # 2^42 float64 = 32 TiB
    msg = refused(read_frame, path, "depth", match="2097152x2097152")
    assert "at most" in msg


def test_npy_header_over_the_value_cap(tmp_path):
    path = tmp_path / "long.npy"
    path.write_bytes(npy_header((4, 4, frames.MAX_FRAME_VALUES)) + b"\x00" * 8)
    refused(read_frame, path, "thermal", match="at most 16384 pixels a side and")


def test_npy_object_and_record_dtypes(tmp_path):
    obj = np.array([{"a": 1}, None], dtype=object)
    np.save(tmp_path / "obj.npy", obj, allow_pickle=True)
    refused(read_frame, tmp_path / "obj.npy", "rgb", match="holds dtype object")
    rec = np.zeros((4, 4), dtype=[("a", "<f4"), ("b", "<i4")])
    np.save(tmp_path / "rec.npy", rec)
    refused(read_frame, tmp_path / "rec.npy", "depth", match="no objects or records")
    np.save(tmp_path / "str.npy", np.array([["a", "b"]]))
    refused(read_frame, tmp_path / "str.npy", "depth", match="holds dtype <U1")


def test_npy_truncated_longer_and_garbled(tmp_path):
    np.save(tmp_path / "ok.npy", np.arange(12, dtype=np.float32).reshape(3, 4))
    data = (tmp_path / "ok.npy").read_bytes()
    (tmp_path / "cut.npy").write_bytes(data[:-5])
    refused(read_frame, tmp_path / "cut.npy", "depth", match="is truncated")
    (tmp_path / "long.npy").write_bytes(data + b"\x00" * 8)
    refused(read_frame, tmp_path / "long.npy", "depth", match="longer than its header says")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': 'zzz'}\n")
    refused(read_frame, tmp_path / "bad.npy", "depth", match="not a valid NPY file")
    (tmp_path / "magic.npy").write_bytes(b"PK\x03\x04 definitely not numpy")
    refused(read_frame, tmp_path / "magic.npy", "depth", match="not a valid NPY file")
    (tmp_path / "neg.npy").write_bytes(npy_header((3, 4)).replace(b"(3, 4)", b"(-3, 4)"))
    refused(read_frame, tmp_path / "neg.npy", "depth", match="shape")


def test_npy_reads_c_fortran_and_big_endian(tmp_path):
    a = np.arange(12, dtype=">f8").reshape(3, 4)
    for name, arr in (("c", a), ("f", np.asfortranarray(a))):
        np.save(tmp_path / f"{name}.npy", arr)
        out = read_frame(tmp_path / f"{name}.npy", "depth")
        assert np.array_equal(out, a) and out.flags.writeable


# -- masks and labelled sets -----------------------------------------------------------


def test_mask_hostile_files(tmp_path):
    (tmp_path / "m.png").mkdir()
    refused(read_mask, tmp_path / "m.png", BASEPROD_CLASSES, match="a directory")
    os.mkfifo(tmp_path / "f.png")
    box = in_thread(read_mask, tmp_path / "f.png", BASEPROD_CLASSES)
    assert isinstance(box.get("error"), InputError)
    (tmp_path / "e.png").write_bytes(b"")
    refused(read_mask, tmp_path / "e.png", BASEPROD_CLASSES, match="is empty")


def _small_set(root):
    for d in ("imgs", "depths", "thermals", "masks"):
        (root / d).mkdir(parents=True)
    cv2.imwrite(str(root / "imgs" / "0000.png"), np.zeros((4, 5, 3), np.uint8))
    return LabelledSet(root)


def test_labelled_set_refuses_what_is_not_a_file(tmp_path):
    ds = _small_set(tmp_path / "set")
    (tmp_path / "set" / "depths" / "0000d.csv").mkdir()  # a folder where a frame belongs: not "missing"
    refused(ds.frames, "0000", match="a directory")
    os.mkfifo(tmp_path / "set" / "thermals" / "0000t.csv")
    box = in_thread(ds.frames, "0000", ("rgb", "thermal"))
    assert isinstance(box.get("error"), InputError) and "a FIFO" in str(box["error"])
    # Missing files are still absent sensors.
    rgb, depth, thermal = ds.frames("0000", ("rgb",))
    assert rgb.shape == (4, 5, 3) and depth is None and thermal is None


def test_split_file_hostile(tmp_path):
    ds = _small_set(tmp_path / "set")
    os.mkfifo(tmp_path / "split.txt")
    box = in_thread(ds.ids, tmp_path / "split.txt")
    assert isinstance(box.get("error"), InputError) and "a FIFO" in str(box["error"])
    (tmp_path / "up.txt").write_text("../../etc/passwd\n")
    refused(ds.ids, tmp_path / "up.txt", match="not an image id")
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe\xfa")
    refused(ds.ids, tmp_path / "bin.txt", match="not text")
    (tmp_path / "ok.txt").write_text("# val\n0000\n")
    assert ds.ids(tmp_path / "ok.txt") == ["0000"]


def test_missing_folders():
    ds = LabelledSet(frames.Path("/nonexistent-set"))
    assert ds.missing_folders(("rgb", "depth", "thermal")) == ["depths/", "thermals/"]
    assert ds.missing_folders(("rgb",)) == []
