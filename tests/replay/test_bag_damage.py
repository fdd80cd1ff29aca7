"""Bags written with rosbags' own writer (sqlite3 and MCAP), then damaged: garbage CDR among
good messages, a 4 GB length field, bytes cut or garbled in the storage file, messages of
other types, compressed colour. Each is reported and skipped per message, or refused in one
line naming the bag, never a traceback, and no half-written output is left."""

from __future__ import annotations

import io
import shutil
import struct

import cv2
import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.ros import messages as rm
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION
from .test_bag import DIAG, RAW, T0, TS, image, read_bag, scenes

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from omniunet_edge.replay.bag import replay_bag  # noqa: E402
from omniunet_edge.replay.bagfile import decode, decode_errors  # noqa: E402

IMAGE = "sensor_msgs/msg/Image"


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def mm(depth):
    return np.round(depth * 1000).astype(np.uint16)


def make_bag(path, storage, frames, *, raw=None, colour_type=IMAGE, thermal_topic=rm.DRIVER_TOPICS["thermal"]):
    """Colour, depth, thermal at 10 Hz; ``raw[(sensor, i)]`` replaces that message's CDR
    bytes; ``colour_type`` CompressedImage writes the colour frames as PNG."""
    raw = raw or {}
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    topics = {**rm.DRIVER_TOPICS, "thermal": thermal_topic}
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = {s: w.add_connection(topics[s], colour_type if s == "rgb" else IMAGE, typestore=TS) for s in topics}
        for i, f in enumerate(frames):
            t = T0 + 0.1 * i
            if colour_type == IMAGE:
                colour = TS.serialize_cdr(image(f.rgb, "rgb8", t, "camera_color_optical_frame"), IMAGE)
            else:
                Compressed = TS.types[colour_type]
                h = image(f.rgb, "rgb8", t, "camera_color_optical_frame").header
                png = cv2.imencode(".png", f.rgb[..., ::-1])[1].reshape(-1)
                colour = TS.serialize_cdr(Compressed(header=h, format="rgb8; png compressed bgr8", data=png), colour_type)
            msgs = {"rgb": (colour, t),
                    "depth": (TS.serialize_cdr(image(mm(f.depth), "16UC1", t + 0.004, "c"), IMAGE), t + 0.004),
                    "thermal": (TS.serialize_cdr(image(f.thermal, "32FC1", t - 0.004, "t"), IMAGE), t - 0.004)}
            for s, (data, tt) in msgs.items():
                w.write(c[s], int(tt * 1e9), raw.get((s, i), data))
    return path


def storage_file(bag):
    return next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))


def test_decode_errors_are_pinned():
    """Every way rosbags fails on cut, garbled or random bytes is one of decode_errors(), so a
    damaged message is skipped, never the end of the run."""
    s = scenes(1)[0]
    good = bytes(TS.serialize_cdr(image(s.rgb, "rgb8", 1.0, "cam"), IMAGE))
    rng = np.random.default_rng(1)
    cases = [good[:n] for n in range(0, len(good), 211)] + [bytes(rng.integers(0, 256, n, dtype=np.uint8))
                                                           for n in (1, 7, 64, 4096)]
    for _ in range(200):
        b = bytearray(good)
        b[int(rng.integers(0, 64))] = int(rng.integers(0, 256))
        cases.append(bytes(b))
    errors, bad = decode_errors(), 0
    for c in cases:
        try:
            TS.deserialize_cdr(c, IMAGE)
        except Exception as exc:  # noqa: BLE001 - what is raised is the point
            assert isinstance(exc, errors), type(exc)
            bad += 1
    assert bad > 20
    msg, why = decode(TS, IMAGE, good[: len(good) // 2], errors)
    assert msg is None and why.startswith(f"cannot decode {len(good) // 2} bytes as {IMAGE}")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_damaged_messages_are_skipped_and_sets_still_pair_by_stamp(tmp_path, seg, storage):
    """One truncated colour message, one truncated depth message, one depth message whose
    data length says 4 GB: three entries in ``damaged``, and every later set is segmented
    from its own frames (the ordinal trap: both passes skip the same messages)."""
    frames = scenes(6)
    good_depth = bytes(TS.serialize_cdr(image(mm(frames[3].depth), "16UC1", T0 + 0.304, "c"), IMAGE))
    at = good_depth.find(struct.pack("<I", mm(frames[3].depth).nbytes))
    huge = good_depth[:at] + struct.pack("<I", 0xFFFFFFF0) + good_depth[at + 4:]
    colour1 = bytes(TS.serialize_cdr(image(frames[1].rgb, "rgb8", T0 + 0.1, "c"), IMAGE))
    make_bag(tmp_path / "in", storage, frames, raw={("rgb", 1): colour1[:100], ("depth", 2): good_depth[:57],
                                                    ("depth", 3): huge})
    lines = []
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out", warn=lines.append)
    assert [(t, n) for t, n, _ in summary.damaged] == [
        (rm.DRIVER_TOPICS["rgb"], int((T0 + 0.1) * 1e9)), (rm.DRIVER_TOPICS["depth"], int((T0 + 0.204) * 1e9)),
        (rm.DRIVER_TOPICS["depth"], int((T0 + 0.304) * 1e9))]
    assert all(r.startswith("cannot decode") for _, _, r in summary.damaged)
    assert summary.read == {"rgb": 5, "depth": 4, "thermal": 6} and summary.complete
    assert "damaged 3" in summary.line() and summary.to_dict()["damaged"] == 3
    assert any(line.startswith("3 damaged messages skipped") for line in lines)
    assert "2 of 5 colour frames dropped, as the node would: no depth frame within 50 ms (2)" in lines
    got = read_bag(tmp_path / "out")
    segmented = [0, 4, 5]  # 1: no colour; 2, 3: no depth (dropped)
    assert summary.segmented == 3 and len(got[RAW]) == 3
    for (bag_time, msg), i in zip(got[RAW], segmented):
        f = frames[i]
        assert bag_time == int((T0 + 0.1 * i) * 1e9)
        assert np.array_equal(rm.image_to_array(msg), seg.segment(f.rgb, mm(f.depth), f.thermal).labels)


@pytest.mark.parametrize("storage,damage", [
    ("sqlite3", "truncate"), ("sqlite3", "garble_end"), ("mcap", "truncate"), ("mcap", "garble_middle")])
def test_storage_damage_is_refused_in_one_line_and_nothing_is_written(tmp_path, seg, storage, damage):
    bag = make_bag(tmp_path / "in", storage, scenes(6))
    f = storage_file(bag)
    data = f.read_bytes()
    if damage == "truncate":
        data = data[: int(len(data) * 0.7)]
    elif damage == "garble_end":
        data = data[:-2000] + b"\xff" * 2000
    else:
        n = len(data) // 3
        data = data[:4096] + bytes(np.random.default_rng(0).integers(0, 256, n, dtype=np.uint8)) + data[4096 + n:]
    f.write_bytes(data)
    with pytest.raises(InputError) as err:
        replay_bag(seg, bag, tmp_path / "out")
    msg = str(err.value)
    assert "\n" not in msg and str(bag) in msg and ("cannot read bag" in msg or "is damaged" in msg)
    assert not (tmp_path / "out").exists()
    # With --salvage: either the sets before the damage, or one line saying why none can be.
    try:
        summary = replay_bag(seg, bag, tmp_path / "out", salvage=True)
    except InputError as exc:
        why = str(exc)
        assert "--salvage cannot help: the storage cannot be opened at all" in why or (
            "before its first" in why and "nothing was written" in why), why
        assert not (tmp_path / "out").exists()
    else:
        assert not summary.complete and (tmp_path / "out").is_dir()


def test_salvage_keeps_the_sets_before_the_damage(tmp_path, seg):
    """An MCAP file with a run of zeros 60% in: its reader stops early without a word; the
    count against the index finds it. Refused by default; with ``salvage`` the sets before
    the damage are segmented into a whole, readable bag (complete=False)."""
    bag = make_bag(tmp_path / "in", "mcap", scenes(6))
    f = storage_file(bag)
    data = f.read_bytes()
    at, n = int(len(data) * 0.6), len(data) // 20
    f.write_bytes(data[:at] + b"\x00" * n + data[at + n:])
    with pytest.raises(InputError, match="is damaged: its index lists 6 messages on .*; nothing was written"):
        replay_bag(seg, bag, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    lines = []
    summary = replay_bag(seg, bag, tmp_path / "out", salvage=True, warn=lines.append)
    assert not summary.complete and "could be read" in summary.storage_error and "INCOMPLETE" in summary.line()
    assert any(line.startswith(f"bag {bag} is damaged after") for line in lines)
    got = read_bag(tmp_path / "out")  # a whole, readable bag
    assert 1 <= len(got[RAW]) == summary.segmented < 6


def test_a_colour_topic_of_another_type_is_refused_before_anything_is_written(tmp_path, seg):
    with Writer(tmp_path / "in", version=9) as w:
        c = w.add_connection(rm.DRIVER_TOPICS["rgb"], "std_msgs/msg/String", typestore=TS)
        d = w.add_connection(rm.DRIVER_TOPICS["depth"], IMAGE, typestore=TS)
        w.write(c, T0 * 10**9, TS.serialize_cdr(TS.types["std_msgs/msg/String"](data="hello"), "std_msgs/msg/String"))
        w.write(d, T0 * 10**9, TS.serialize_cdr(image(mm(scenes(1)[0].depth), "16UC1", T0, "c"), IMAGE))
    with pytest.raises(InputError, match=r"topic /camera/camera/color/image_raw \(rgb\) is std_msgs/msg/String"):
        replay_bag(seg, tmp_path / "in", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_compressed_colour_is_decoded(tmp_path, seg):
    """sensor_msgs/CompressedImage colour (PNG, lossless): the same maps as the raw frames."""
    frames = scenes(3)
    make_bag(tmp_path / "in", "sqlite3", frames, colour_type="sensor_msgs/msg/CompressedImage")
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out")
    assert summary.segmented == 3 and not summary.failed
    for (_, msg), f in zip(read_bag(tmp_path / "out")[RAW], frames):
        assert np.array_equal(rm.image_to_array(msg), seg.segment(f.rgb, mm(f.depth), f.thermal).labels)


def test_a_garbled_compressed_frame_fails_alone(tmp_path, seg):
    frames = scenes(2)
    Compressed = TS.types["sensor_msgs/msg/CompressedImage"]
    h = image(frames[0].rgb, "rgb8", T0, "c").header
    junk = TS.serialize_cdr(Compressed(header=h, format="jpeg", data=np.frombuffer(b"\xff\xd8junk", np.uint8)),
                            "sensor_msgs/msg/CompressedImage")
    make_bag(tmp_path / "in", "mcap", frames, colour_type="sensor_msgs/msg/CompressedImage", raw={("rgb", 0): junk})
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out")
    assert summary.segmented == 1 and len(summary.failed) == 1 and "cannot decode" in summary.failed[0][1]
    assert [d.status[0].level for _, d in read_bag(tmp_path / "out")[DIAG]] == [2, 0]


def test_mistyped_thermal_topic_is_an_error_naming_the_topics(tmp_path, seg):
    make_bag(tmp_path / "in", "sqlite3", scenes(2))
    with pytest.raises(InputError) as err:
        replay_bag(seg, tmp_path / "in", tmp_path / "out", topics={"thermal": "/thermal_imgae"})
    msg = str(err.value)
    assert "has no topic /thermal_imgae (thermal)" in msg and rm.DRIVER_TOPICS["thermal"] in msg
    assert "--modalities rgb,depth" in msg and not (tmp_path / "out").exists()
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out", modalities=("rgb", "depth"))
    assert summary.segmented == 2 and "thermal" not in summary.read
    for _, d in read_bag(tmp_path / "out")[DIAG]:
        assert {kv.key: kv.value for kv in d.status[0].values}["modalities"] == "rgb,depth"


def test_thermal_dropping_out_mid_run_is_counted_and_warned_once(tmp_path, seg):
    frames = scenes(6)
    with Writer(tmp_path / "in", version=9) as w:
        c = {s: w.add_connection(rm.DRIVER_TOPICS[s], IMAGE, typestore=TS) for s in rm.DRIVER_TOPICS}
        for i, f in enumerate(frames):
            t = T0 + 0.6 * i  # 0.6 s apart: past the thermal timeout after one missing frame
            w.write(c["rgb"], int(t * 1e9), TS.serialize_cdr(image(f.rgb, "rgb8", t, "c"), IMAGE))
            w.write(c["depth"], int(t * 1e9), TS.serialize_cdr(image(mm(f.depth), "16UC1", t, "c"), IMAGE))
            if i < 2:
                w.write(c["thermal"], int(t * 1e9), TS.serialize_cdr(image(f.thermal, "32FC1", t, "t"), IMAGE))
    lines = []
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out", warn=lines.append)
    assert summary.segmented + len(summary.dropped) == 6
    gone = summary.without["thermal"]
    assert len(gone) == summary.segmented - 2 >= 1 and "without thermal" in summary.line()
    assert [line for line in lines if line.startswith("thermal missing")] == [
        f"thermal missing for {len(gone)} of {summary.synchronised} sets (stamps {gone[0]:.3f} to {gone[-1]:.3f} s):"
        " they ran on colour and depth (flagged thermal_absent)"]


def test_the_labelled_bag_is_a_good_ros_citizen(tmp_path, untrained_small):
    """Read back with rosbags: every topic fully qualified under the namespace (diagnostics
    absolute), a CameraInfo per set matching the cropped images (K shifted by the crop, the
    colour frame id), and an untrained model's every status WARN naming its sha256."""
    from omniunet_edge.contract import sha256_file

    seg = Segmenter(untrained_small, device="cpu", calibration=SMALL_CALIBRATION)
    make_bag(tmp_path / "in", "mcap", scenes(2))
    replay_bag(seg, tmp_path / "in", tmp_path / "out", namespace="rover")
    got = read_bag(tmp_path / "out")
    assert set(got) == {"/rover/raw_segmentation_mask", "/rover/colored_segmentation_mask", "/rover/confidence",
                        "/rover/cost_map", "/rover/unknown_mask", "/rover/camera_info", "/diagnostics"}
    (h, w), (x0, _), d = SMALL_CALIBRATION.output_size, SMALL_CALIBRATION.crop, SMALL_CALIBRATION.depth
    for (t_img, img), (t_info, info) in zip(got["/rover/raw_segmentation_mask"], got["/rover/camera_info"]):
        assert t_img == t_info and (info.height, info.width) == (img.height, img.width) == (h, w)
        assert info.header.frame_id == img.header.frame_id == "camera_color_optical_frame"
        assert info.header.stamp == img.header.stamp
        assert np.allclose(info.k, [d.fx, 0, d.cx - x0, 0, d.fy, d.cy, 0, 0, 1])
        assert np.allclose(info.p, [d.fx, 0, d.cx - x0, 0, 0, d.fy, d.cy, 0, 0, 0, 1, 0])
        assert info.distortion_model == "plumb_bob" and not np.any(info.d)
    sha = sha256_file(untrained_small)
    for _, diag in got["/diagnostics"]:
        st = diag.status[0]
        assert st.level == 1 and st.message.startswith(rm.UNTRAINED_MESSAGE) and sha[:12] in st.message
        assert {kv.key: kv.value for kv in st.values}["model_sha256"] == sha


def test_progress_reaches_the_end(tmp_path, seg):
    from tqdm import tqdm

    make_bag(tmp_path / "in", "sqlite3", scenes(4))
    buf = io.StringIO()
    replay_bag(seg, tmp_path / "in", tmp_path / "out", progress=lambda it: tqdm(it, file=buf, ascii=True))
    assert "4/4" in buf.getvalue()


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_the_storage_file_itself_is_a_bag(tmp_path, seg, storage):
    bag = make_bag(tmp_path / "in", storage, scenes(2))
    summary = replay_bag(seg, storage_file(bag), tmp_path / "out")
    assert summary.segmented == 2
    with pytest.raises(InputError, match="inside the input bag"):
        replay_bag(seg, storage_file(bag), bag / "out")
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(storage_file(bag), alone)
    assert replay_bag(seg, alone, tmp_path / "out2").segmented == 2  # a folder with one storage file, no metadata


def test_output_refusals(tmp_path, seg):
    make_bag(tmp_path / "in", "sqlite3", scenes(1))
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    with pytest.raises(InputError, match="is a dangling symbolic link"):
        replay_bag(seg, tmp_path / "in", tmp_path / "dangling")
    with pytest.raises(InputError, match="inside the input bag"):
        replay_bag(seg, tmp_path / "in", tmp_path / "in" / "out")
    (tmp_path / "loop").symlink_to(tmp_path / "loop")
    with pytest.raises(InputError, match="output bag .*loop is a symbolic link loop"):
        replay_bag(seg, tmp_path / "in", tmp_path / "loop")
    with pytest.raises(InputError, match="bag .*loop is a symbolic link loop"):
        replay_bag(seg, tmp_path / "loop", tmp_path / "out")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is not a folder"):
        replay_bag(seg, tmp_path / "in", tmp_path / "file" / "out")
    assert replay_bag(seg, tmp_path / "in", tmp_path / "new" / "parent" / "out").segmented == 1


def test_special_files_in_the_bag_are_refused_without_opening(tmp_path, seg):
    """A FIFO as metadata.yaml or as the storage file: refused by stat, never opened (an
    open would block for ever; the test would hang, not fail, before the fix)."""
    import os

    bag = make_bag(tmp_path / "in", "sqlite3", scenes(1))
    f = storage_file(bag)
    shutil.copytree(bag, tmp_path / "in2")
    f.unlink()
    os.mkfifo(f)
    with pytest.raises(InputError, match=rf"{f.name} is not a regular file \(a FIFO\)"):
        replay_bag(seg, bag, tmp_path / "out")
    bag = tmp_path / "in2"
    (bag / "metadata.yaml").unlink()
    os.mkfifo(bag / "metadata.yaml")
    with pytest.raises(InputError, match=r"metadata.yaml is not a regular file \(a FIFO\)"):
        replay_bag(seg, bag, tmp_path / "out")
    os.mkfifo(tmp_path / "fifo.mcap")
    with pytest.raises(InputError, match=r"is not a regular file \(a FIFO\)"):
        replay_bag(seg, tmp_path / "fifo.mcap", tmp_path / "out")
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def untrained_small(tmp_path_factory, small_config):
    from omniunet_export.exporter import export_onnx

    from ..conftest import SMALL_SIZE

    out = tmp_path_factory.mktemp("untrained") / "u.onnx"
    return export_onnx(None, out, height=SMALL_SIZE[0], width=SMALL_SIZE[1], untrained=True,
                       untrained_config=small_config, verify=False)


def test_max_damaged_refuses_a_bag_of_garbage(tmp_path, seg):
    make_bag(tmp_path / "in", "sqlite3", scenes(3), raw={("rgb", 0): b"\x00", ("rgb", 1): b"\x00\x01"})
    with pytest.raises(InputError, match=r"more than 1 messages do not decode \(the first on /camera/camera/color"):
        replay_bag(seg, tmp_path / "in", tmp_path / "out", max_damaged=1)
    assert not (tmp_path / "out").exists()
    assert replay_bag(seg, tmp_path / "in", tmp_path / "out", max_damaged=2).segmented == 1


def test_a_run_that_cannot_finish_removes_its_partial_bag(tmp_path, seg):
    """The video sink failing at the second set (a real InputError of the run's own) ends the
    run; the output bag, already holding the first set, is removed, not left half-written."""
    make_bag(tmp_path / "in", "mcap", scenes(3))
    calls = []

    def on_frame(result, frames, registered):
        calls.append(1)
        if len(calls) == 2:
            raise InputError("cannot open a video writer for v.mp4")

    with pytest.raises(InputError, match="cannot open a video writer"):
        replay_bag(seg, tmp_path / "in", tmp_path / "out", on_frame=on_frame)
    assert len(calls) == 2 and not (tmp_path / "out").exists()
