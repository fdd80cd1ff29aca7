"""The ROS 2 message layer against a real ROS 2 codec: ``sensor_msgs/msg/Image`` and the
node's diagnostics serialised to CDR and back with ``rosbags``' typestore."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.ros import messages as rm

pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
Image = TS.types["sensor_msgs/msg/Image"]
Header = TS.types["std_msgs/msg/Header"]
Time = TS.types["builtin_interfaces/msg/Time"]
RNG = np.random.default_rng(7)


def wire(arr: np.ndarray, encoding: str, *, pad: int = 0, bigendian: bool = False, little_endian_cdr: bool = True):
    """An Image as a driver publishes it (rows padded by ``pad`` bytes, data in the stated
    byte order), through CDR and back: what a subscriber receives."""
    a = np.ascontiguousarray(arr)
    if bigendian:
        a = a.astype(a.dtype.newbyteorder(">"))
    rows = a.reshape(a.shape[0], -1).view(np.uint8)
    data = np.concatenate([rows, np.full((a.shape[0], pad), 0xEE, np.uint8)], axis=1).reshape(-1)
    msg = Image(header=Header(stamp=Time(sec=1_700_000_123, nanosec=456_789), frame_id="camera_color_optical_frame"),
                height=a.shape[0], width=a.shape[1], encoding=encoding, is_bigendian=int(bigendian),
                step=rows.shape[1] + pad, data=data)
    raw = TS.serialize_cdr(msg, "sensor_msgs/msg/Image", little_endian=little_endian_cdr)
    return TS.deserialize_cdr(raw, "sensor_msgs/msg/Image")


INPUTS = {  # encoding -> (array, converter, expected)
    "rgb8": lambda: (RNG.integers(0, 256, (6, 9, 3), dtype=np.uint8), rm.colour_frame, lambda a: a),
    "bgr8": lambda: (RNG.integers(0, 256, (6, 9, 3), dtype=np.uint8), rm.colour_frame, lambda a: a[..., ::-1]),
    "16UC1": lambda: (RNG.integers(0, 65535, (6, 9), dtype=np.uint16), rm.depth_frame, lambda a: a),
    "mono16": lambda: (RNG.integers(0, 65535, (6, 9), dtype=np.uint16), rm.depth_frame, lambda a: a),
    "32FC1": lambda: (RNG.uniform(0, 10, (6, 9)).astype(np.float32), rm.depth_frame, lambda a: a),
}


@pytest.mark.parametrize("little_endian_cdr", [True, False])
@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("pad", [0, 5])
@pytest.mark.parametrize("encoding", sorted(INPUTS))
def test_inputs_through_cdr(encoding, pad, bigendian, little_endian_cdr):
    if bigendian and encoding in ("rgb8", "bgr8"):
        pytest.skip("byte order does not apply to 8-bit data")
    arr, convert, expected = INPUTS[encoding]()
    got = convert(wire(arr, encoding, pad=pad, bigendian=bigendian, little_endian_cdr=little_endian_cdr))
    assert got.dtype.isnative and np.array_equal(got, expected(arr))


@pytest.mark.parametrize("bigendian", [False, True])
def test_thermal_through_cdr(bigendian):
    celsius = RNG.uniform(-10, 60, (6, 9)).astype(np.float32)
    assert np.array_equal(rm.thermal_frame(wire(celsius, "32FC1", pad=3, bigendian=bigendian)), celsius)
    raw = RNG.integers(0, 2000, (6, 9), dtype=np.uint16)
    got = rm.thermal_frame(wire(raw, "mono16", bigendian=bigendian))
    scale, offset = rm.OPTRIS_16BIT
    assert np.allclose(got, raw * scale + offset, atol=1e-4) and got.dtype == np.float32


@pytest.mark.parametrize("encoding,array", [
    ("mono8", RNG.integers(0, 8, (6, 9), dtype=np.uint8)),
    ("rgb8", RNG.integers(0, 256, (6, 9, 3), dtype=np.uint8)),
    ("32FC1", RNG.uniform(0, 1, (6, 9)).astype(np.float32)),
])
def test_outputs_through_cdr(encoding, array):
    """fill_image's message, as the node publishes it, read back by a subscriber."""
    src = wire(np.zeros((1, 1, 3), np.uint8), "rgb8")  # for its header
    blank = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""))
    out = rm.fill_image(blank, array, encoding, src.header)
    h = out.header
    msg = Image(header=Header(stamp=Time(sec=h.stamp.sec, nanosec=h.stamp.nanosec), frame_id=h.frame_id),
                height=out.height, width=out.width, encoding=out.encoding, is_bigendian=out.is_bigendian,
                step=out.step, data=np.frombuffer(out.data, np.uint8))
    back = TS.deserialize_cdr(TS.serialize_cdr(msg, "sensor_msgs/msg/Image"), "sensor_msgs/msg/Image")
    assert back.header.stamp.sec == 1_700_000_123 and back.header.frame_id == "camera_color_optical_frame"
    assert back.encoding == encoding and np.array_equal(rm.image_to_array(back), array)


def test_truncated_data_through_cdr():
    m = wire(RNG.integers(0, 256, (6, 9, 3), dtype=np.uint8), "rgb8")
    m = Image(header=m.header, height=m.height, width=m.width, encoding=m.encoding, is_bigendian=0,
              step=m.step, data=m.data[:-1])
    with pytest.raises(InputError, match="image data has"):
        rm.colour_frame(TS.deserialize_cdr(TS.serialize_cdr(m, "sensor_msgs/msg/Image"), "sensor_msgs/msg/Image"))
