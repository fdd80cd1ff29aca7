"""Replay of ROS 2 bags written here with ``rosbags`` (sqlite3 and MCAP), read back with it."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.ros import messages as rm
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import Reader, StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from omniunet_edge.replay.bag import replay_bag  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
Image = TS.types["sensor_msgs/msg/Image"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
T0 = 1_700_000_000
#: The output topics as the bag stores them (the node in the root namespace).
RAW, COLOURED, CONFIDENCE, COST, INFO, UNKNOWN = (rm.resolve_topic(t) for t in (
    rm.TOPIC_RAW, rm.TOPIC_COLOURED, rm.TOPIC_CONFIDENCE, rm.TOPIC_COST, rm.TOPIC_CAMERA_INFO, rm.TOPIC_UNKNOWN))
DIAG = rm.TOPIC_DIAGNOSTICS


def image(arr: np.ndarray, encoding: str, stamp: float, frame_id: str) -> object:
    a = np.ascontiguousarray(arr)
    row = a.shape[1] * (a.shape[2] if a.ndim == 3 else 1) * a.dtype.itemsize
    sec = int(stamp)
    return Image(header=Header(stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id=frame_id),
                 height=a.shape[0], width=a.shape[1], encoding=encoding, is_bigendian=0, step=row,
                 data=a.reshape(-1).view(np.uint8).copy())


def scenes(n: int):
    return [synthetic_scene(SMALL_CALIBRATION, seed=i) for i in range(n)]


def write_bag(path, storage, frames, *, thermal_every=1, bad_at=None, jitter=0.004):
    """Colour (rgb8), aligned depth (16UC1, mm) and thermal (32FC1, every ``thermal_every``-th
    frame) at 10 Hz, stamped with a little jitter; frame ``bad_at`` has a wrong-size colour image."""
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    stamps = []
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = {s: w.add_connection(rm.DRIVER_TOPICS[s], "sensor_msgs/msg/Image", typestore=TS) for s in ("rgb", "depth", "thermal")}
        for i, f in enumerate(frames):
            t = T0 + 0.1 * i
            stamps.append(t)
            rgb = f.rgb[:-1] if i == bad_at else f.rgb
            depth_mm = np.round(f.depth * 1000).astype(np.uint16)
            msgs = [("rgb", image(rgb, "rgb8", t, "camera_color_optical_frame"), t),
                    ("depth", image(depth_mm, "16UC1", t + jitter, "camera_color_optical_frame"), t + jitter)]
            if i % thermal_every == 0:
                msgs.append(("thermal", image(f.thermal, "32FC1", t - jitter, "thermal_optical_frame"), t - jitter))
            for s, m, tt in msgs:
                w.write(c[s], int(tt * 1e9), TS.serialize_cdr(m, "sensor_msgs/msg/Image"))
    return stamps


def read_bag(path):
    out: dict[str, list] = {}
    with Reader(path) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, TS.deserialize_cdr(raw, conn.msgtype)))
    return out


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_replay_equals_the_segmenter(tmp_path, seg, storage):
    frames = scenes(4)
    stamps = write_bag(tmp_path / "in", storage, frames)
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out")
    assert summary.read == {"rgb": 4, "depth": 4, "thermal": 4}
    assert (summary.synchronised, summary.segmented, len(summary.failed), len(summary.dropped)) == (4, 4, 0, 0)
    assert any(p.suffix == (".mcap" if storage == "mcap" else ".db3") for p in (tmp_path / "out").iterdir())
    got = read_bag(tmp_path / "out")
    assert {t: len(v) for t, v in got.items()} == {t: 4 for t in (RAW, COLOURED, CONFIDENCE, COST, INFO, DIAG, UNKNOWN)}
    for i, f in enumerate(frames):
        ref = seg.segment(f.rgb, np.round(f.depth * 1000).astype(np.uint16), f.thermal)
        bag_time, raw = got[RAW][i]
        assert bag_time == int(stamps[i] * 1e9)  # recorded at the colour message's bag time
        assert raw.encoding == "mono8" and raw.header.frame_id == "camera_color_optical_frame"
        assert abs(rm.stamp_seconds(raw.header) - stamps[i]) < 1e-6
        assert np.array_equal(rm.image_to_array(raw), ref.labels)
        conf = got[CONFIDENCE][i][1]
        assert conf.encoding == "32FC1" and np.array_equal(rm.image_to_array(conf), ref.confidence)
        col = got[COLOURED][i][1]
        assert col.encoding == "rgb8" and np.array_equal(rm.image_to_array(col), ref.colorize())
        cost = got[COST][i][1]
        assert np.array_equal(rm.image_to_array(cost), ref.cost_map())
        diag = got[DIAG][i][1]
        assert diag.status[0].name == rm.DIAGNOSTIC_NAME and diag.status[0].level == 0


def test_thermal_dropout_and_a_bad_frame(tmp_path, seg):
    """Thermal on every other frame only: the rest wait (within the node's timeout) and are
    dropped; a malformed colour frame is reported on /diagnostics and the replay goes on."""
    frames = scenes(6)
    write_bag(tmp_path / "in", "sqlite3", frames, thermal_every=2, bad_at=2)
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out")
    assert summary.read == {"rgb": 6, "depth": 6, "thermal": 3}
    assert summary.synchronised == 3 and len(summary.dropped) == 3
    assert all("waiting for thermal" in r for _, r in summary.dropped)
    assert summary.segmented == 2 and len(summary.failed) == 1 and "RGB frame must be" in summary.failed[0][1]
    got = read_bag(tmp_path / "out")
    assert len(got[RAW]) == 2 and len(got[DIAG]) == 3
    assert sorted(d.status[0].level for _, d in got[DIAG]) == [0, 0, 2]


def test_no_thermal_topic_runs_on_colour_and_depth(tmp_path, seg):
    frames = scenes(2)
    write_bag(tmp_path / "in", "mcap", frames, thermal_every=10**9)  # only frame 0 has thermal
    summary = replay_bag(seg, tmp_path / "in", tmp_path / "out", thermal_timeout_s=0.05)
    assert summary.segmented == 2
    got = read_bag(tmp_path / "out")
    ref = seg.segment(frames[1].rgb, np.round(frames[1].depth * 1000).astype(np.uint16), None)
    assert np.array_equal(rm.image_to_array(got[RAW][1][1]), ref.labels)


def test_refusals(tmp_path, seg):
    write_bag(tmp_path / "in", "sqlite3", scenes(1))
    (tmp_path / "exists").mkdir()
    with pytest.raises(InputError, match="exists already"):
        replay_bag(seg, tmp_path / "in", tmp_path / "exists")
    with pytest.raises(InputError, match="does not exist"):
        replay_bag(seg, tmp_path / "missing", tmp_path / "out")
    with pytest.raises(InputError, match="has no topic /nope"):
        replay_bag(seg, tmp_path / "in", tmp_path / "out2", topics={"rgb": "/nope"})
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "metadata.yaml").write_text("not: [a bag")
    with pytest.raises(InputError, match="cannot read bag"):
        replay_bag(seg, tmp_path / "junk", tmp_path / "out3")
