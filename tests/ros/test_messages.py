"""The ROS 2 conversion layer with plain objects that have the message fields, and the
node's shell when ROS 2 is installed."""

from __future__ import annotations

import array
import ast
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from omniunet_edge.ros import messages as rm
from omniunet_edge.errors import InputError
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE

ROS2 = Path(__file__).parents[2] / "deploy" / "ros2" / "omniunet_ros"


def header(sec=12, nanosec=345, frame_id="camera_color_optical_frame"):
    return SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id=frame_id)


def blank():
    return SimpleNamespace(header=header(0, 0, ""), height=0, width=0, encoding="", is_bigendian=0, step=0, data=b"")


def msg_from(arr, encoding, pad=0, bigendian=False, data_type=bytes):
    """An Image-like object as a driver would publish it, with ``pad`` bytes after each row."""
    a = np.ascontiguousarray(arr)
    if bigendian:
        a = a.astype(a.dtype.newbyteorder(">"))
    rows = a.reshape(a.shape[0], -1).view(np.uint8)
    padded = np.concatenate([rows, np.full((a.shape[0], pad), 0xAB, np.uint8)], axis=1)
    raw = padded.tobytes()
    data = array.array("B", raw) if data_type is array.array else (list(raw) if data_type is list else raw)
    return SimpleNamespace(header=header(), height=a.shape[0], width=a.shape[1], encoding=encoding,
                           is_bigendian=int(bigendian), step=padded.shape[1], data=data)


RNG = np.random.default_rng(0)


@pytest.mark.parametrize("data_type", [bytes, array.array, list])
@pytest.mark.parametrize("pad", [0, 3])
def test_colour_encodings(pad, data_type):
    rgb = RNG.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(rm.colour_frame(msg_from(rgb, "rgb8", pad, data_type=data_type)), rgb)
    assert np.array_equal(rm.colour_frame(msg_from(rgb[..., ::-1], "bgr8", pad)), rgb)
    rgba = np.concatenate([rgb, np.full((5, 7, 1), 9, np.uint8)], axis=2)
    assert np.array_equal(rm.colour_frame(msg_from(rgba, "rgba8", pad)), rgb)
    assert np.array_equal(rm.colour_frame(msg_from(rgba[..., [2, 1, 0, 3]], "bgra8", pad)), rgb)
    out = rm.colour_frame(msg_from(rgb, "rgb8", pad))
    assert out.flags.c_contiguous and out.dtype == np.uint8


@pytest.mark.parametrize("bigendian", [False, True])
def test_depth_and_thermal_encodings(bigendian):
    mm = RNG.integers(0, 10000, (4, 6), dtype=np.uint16)
    d = rm.depth_frame(msg_from(mm, "16UC1", 2, bigendian))
    assert d.dtype == np.uint16 and np.array_equal(d, mm)
    metres = RNG.random((4, 6), dtype=np.float32) * 10
    assert np.array_equal(rm.depth_frame(msg_from(metres, "32FC1", 4, bigendian)), metres)
    celsius = RNG.random((4, 6)).astype(np.float32) * 40
    assert np.array_equal(rm.thermal_frame(msg_from(celsius, "32FC1", 0, bigendian)), celsius)
    raw = np.array([[1000, 1250], [900, 1500]], np.uint16)  # Optris 16-bit: (raw - 1000) / 10
    assert np.allclose(rm.thermal_frame(msg_from(raw, "mono16", 0, bigendian)), [[0, 25], [-10, 50]], atol=1e-5)
    assert np.allclose(rm.thermal_frame(msg_from(raw, "16UC1"), (0.01, 0.0)), raw * 0.01)


@pytest.mark.parametrize("bad,match", [
    (dict(encoding="yuv422"), "not supported"),
    (dict(step=5), "step 5 is shorter"),
    (dict(data=b"\x00" * 10), "data has 10 bytes"),
    (dict(height=0), "empty"),
])
def test_malformed_messages(bad, match):
    m = msg_from(np.zeros((4, 6, 3), np.uint8), "rgb8")
    for k, v in bad.items():
        setattr(m, k, v)
    with pytest.raises(InputError, match=match):
        rm.colour_frame(m)


def test_wrong_kind_of_image_for_the_sensor():
    with pytest.raises(InputError, match="colour image"):
        rm.colour_frame(msg_from(np.zeros((4, 6), np.uint16), "16UC1"))
    with pytest.raises(InputError, match="depth image"):
        rm.depth_frame(msg_from(np.zeros((4, 6), np.uint8), "mono8"))
    with pytest.raises(InputError, match="thermal image"):
        rm.thermal_frame(msg_from(np.zeros((4, 6, 3), np.uint8), "rgb8"))


def test_fill_image_round_trip_and_header():
    h = header(99, 123456789, "color")
    for arr, enc in ((RNG.integers(0, 8, (3, 5), dtype=np.uint8), "mono8"),
                     (RNG.integers(0, 256, (3, 5, 3), dtype=np.uint8), "rgb8"),
                     (RNG.random((3, 5), dtype=np.float32), "32FC1")):
        m = rm.fill_image(blank(), arr, enc, h)
        assert (m.height, m.width, m.encoding, m.is_bigendian) == (3, 5, enc, 0)
        assert m.step == 5 * arr.itemsize * (3 if arr.ndim == 3 else 1)
        assert m.header.frame_id == "color" and (m.header.stamp.sec, m.header.stamp.nanosec) == (99, 123456789)
        assert np.array_equal(rm.image_to_array(m), arr)
    with pytest.raises(InputError, match="does not fit"):
        rm.fill_image(blank(), np.zeros((3, 5, 3), np.uint8), "mono8")


@pytest.fixture(scope="module")
def seg(small_onnx):
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, deadline_ms=1e-3)


def test_messages_in_segmenter_out(seg):
    """RealSense bgr8 + 16UC1 and Optris 16-bit messages -> the four outputs, equal to the
    Segmenter on the same frames, each with the colour frame's header."""
    s = synthetic_scene(SMALL_CALIBRATION)
    mm = np.round(s.depth * 1000).astype(np.uint16)
    raw_t = np.round(s.thermal * 10 + 1000).astype(np.uint16)
    colour = msg_from(s.rgb[..., ::-1], "bgr8", pad=8)
    colour.header = header(1700000000, 5, "camera_color_optical_frame")
    result = seg.segment(rm.colour_frame(colour), rm.depth_frame(msg_from(mm, "16UC1")),
                         rm.thermal_frame(msg_from(raw_t, "mono16")))
    direct = seg.segment(s.rgb, mm, (raw_t.astype(np.float32) * np.float32(0.1) + np.float32(-100.0)))
    assert np.array_equal(result.labels, direct.labels)
    out = rm.output_images(result, colour.header, blank)
    assert set(out) == {rm.TOPIC_RAW, rm.TOPIC_COLOURED, rm.TOPIC_COST, rm.TOPIC_CONFIDENCE, rm.TOPIC_UNKNOWN}
    assert np.array_equal(rm.image_to_array(out[rm.TOPIC_RAW]), result.labels)
    assert np.array_equal(rm.image_to_array(out[rm.TOPIC_COLOURED]), result.colorize())
    assert np.array_equal(rm.image_to_array(out[rm.TOPIC_COST]), result.cost_map())
    assert np.array_equal(rm.image_to_array(out[rm.TOPIC_CONFIDENCE]), result.confidence)
    assert all(m.header.stamp.sec == 1700000000 and m.header.frame_id == "camera_color_optical_frame"
               for m in out.values())
    assert (out[rm.TOPIC_RAW].height, out[rm.TOPIC_RAW].width) == SMALL_SIZE
    d = rm.diagnostic(result, seg.stats())
    assert d.level == 1 and d.message.startswith("late:")  # the 1 us deadline
    keys = dict(d.values)
    assert {"register_ms", "infer_ms", "total_ms", "infer_p99_ms", "frames_late", "modalities"} <= set(keys)
    assert keys["flag_late"] == "1"
    err = rm.diagnostic(None, seg.stats(), error="RGB frame must be ...")
    assert err.level == 2 and err.message == "RGB frame must be ..."
    from omniunet_edge.result import Segmentation

    broken = Segmentation.unusable(SMALL_SIZE, result.classes, result.modalities, {}, bad_pixels=12)
    bad = rm.diagnostic(broken, seg.stats())
    assert bad.level == 2 and bad.message.startswith("model output invalid")
    assert dict(bad.values)["flag_model_output_invalid"] == "12"


def test_thermal_fallback_rule():
    assert rm.thermal_missing(None, 10.0, 1.0)
    assert not rm.thermal_missing(9.5, 10.0, 1.0)
    assert rm.thermal_missing(8.5, 10.0, 1.0)


def test_ros2_package_files():
    """The package is complete: the node's entry point, launch file, parameters."""
    yaml = pytest.importorskip("yaml")
    params = yaml.safe_load((ROS2 / "config" / "omniunet.yaml").read_text())["omniunet"]["ros__parameters"]
    tree = ast.parse((ROS2 / "omniunet_ros" / "node.py").read_text())
    declared = {n.elts[0].value for n in ast.walk(tree)
                if isinstance(n, ast.Tuple) and len(n.elts) == 2 and isinstance(n.elts[0], ast.Constant)
                and isinstance(n.elts[0].value, str) and n.elts[0].value in params}
    assert declared == set(params)  # every parameter in the file is one the node declares
    compile((ROS2 / "launch" / "omniunet.launch.py").read_text(), "omniunet.launch.py", "exec")
    assert "omniunet_node = omniunet_ros.node:main" in (ROS2 / "setup.py").read_text()
    assert "<build_type>ament_python</build_type>" in (ROS2 / "package.xml").read_text()


def test_node_shell_imports_with_ros2():
    pytest.importorskip("rclpy", reason="ROS 2 is not installed here")
    import sys

    sys.path.insert(0, str(ROS2))
    from omniunet_ros import node

    assert node.OUTPUTS == (rm.TOPIC_RAW, rm.TOPIC_COLOURED, rm.TOPIC_COST, rm.TOPIC_CONFIDENCE, rm.TOPIC_UNKNOWN)


def test_topics_resolve_as_ros_2_resolves_them():
    assert rm.resolve_topic(rm.TOPIC_RAW) == "/raw_segmentation_mask"
    assert rm.resolve_topic(rm.TOPIC_RAW, "rover/") == "/rover/raw_segmentation_mask"
    assert rm.resolve_topic(rm.TOPIC_CAMERA_INFO, "/a/b") == "/a/b/camera_info"
    assert rm.resolve_topic(rm.TOPIC_DIAGNOSTICS, "/rover") == "/diagnostics"  # absolute stays
    for bad in ("a b", "1rover", "ro-ver", "a//b"):
        with pytest.raises(InputError, match="is not a ROS name"):
            rm.resolve_topic(rm.TOPIC_RAW, bad)


def test_camera_info_matches_the_cropped_images():
    cal = SMALL_CALIBRATION
    info = rm.camera_info(SimpleNamespace(header=header(0, 0, "")), cal, cal.output_size, header())
    d, x0 = cal.depth, cal.crop[0]
    assert (info.height, info.width) == cal.output_size and info.header.frame_id == "camera_color_optical_frame"
    assert (info.header.stamp.sec, info.header.stamp.nanosec) == (12, 345)
    assert info.k == [d.fx, 0.0, d.cx - x0, 0.0, d.fy, d.cy, 0.0, 0.0, 1.0]
    assert info.p == [d.fx, 0.0, d.cx - x0, 0.0, 0.0, d.fy, d.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    # a point projected with the full image's K lands crop[0] columns further right than in the map
    X, Y, Z = 0.3, -0.1, 2.0
    u_full = d.fx * X / Z + d.cx
    u_map = info.k[0] * X / Z + info.k[2]
    assert u_full - u_map == pytest.approx(x0)
    with pytest.raises(InputError, match="the calibration crops to"):
        rm.camera_info(SimpleNamespace(header=header()), cal, (10, 10))


def test_compressed_colour_is_decoded_and_other_formats_refused():
    import cv2

    rgb = synthetic_scene(SMALL_CALIBRATION).rgb
    png = cv2.imencode(".png", rgb[..., ::-1])[1]
    msg = SimpleNamespace(header=header(), format="rgb8; png compressed bgr8", data=png.tobytes())
    assert np.array_equal(rm.compressed_colour_frame(msg), rgb)
    jpg = cv2.imencode(".jpg", rgb[..., ::-1])[1]
    msg = SimpleNamespace(header=header(), format="jpeg", data=array.array("B", jpg.tobytes()))
    assert np.array_equal(rm.compressed_colour_frame(msg), cv2.imdecode(jpg, cv2.IMREAD_COLOR)[..., ::-1])
    with pytest.raises(InputError, match="format '16UC1; compressedDepth'"):
        rm.compressed_colour_frame(SimpleNamespace(header=header(), format="16UC1; compressedDepth", data=png))
    with pytest.raises(InputError, match="cannot decode compressed colour image"):
        rm.compressed_colour_frame(SimpleNamespace(header=header(), format="jpeg", data=b"\xff\xd8\xff\x00junk"))
    mono = cv2.imencode(".png", rgb[..., 0])[1]
    with pytest.raises(InputError, match="expected 8-bit colour"):
        rm.compressed_colour_frame(SimpleNamespace(header=header(), format="png", data=mono.tobytes()))


def test_untrained_diagnostics_warn_with_the_hash():
    stats = {"total": {"p50": 1.0, "p99": 2.0}}
    ok = SimpleNamespace(timings={"total": 1.0}, modalities=("rgb",), flags={}, usable=True, late=False)
    d = rm.diagnostic(ok, stats, untrained_sha256="ab" * 32)
    assert d.level == 1 and d.message == f"{rm.UNTRAINED_MESSAGE} (model sha256 {'ab' * 6})"
    assert ("model_sha256", "ab" * 32) in d.values and ("model_untrained", "true") in d.values
    err = rm.diagnostic(None, stats, error="bad frame", untrained_sha256="ab" * 32)
    assert err.level == 2 and err.message.endswith("; bad frame")
    assert rm.diagnostic(ok, stats).level == 0


def test_signalling_nans_of_garbled_bytes_do_not_warn(recwarn):
    """Garbled float pixels can be signalling NaNs; every later cast would warn. They arrive
    as quiet NaNs (missing pixels), and a 64FC1 value beyond float32 as inf, silently."""
    import warnings

    snan = np.array([0x7FA00000, 0x3F800000] * 8, dtype="<u4").view("<f4").reshape(4, 4)
    m = msg_from(snan, "32FC1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = rm.thermal_frame(m)
        d = rm.depth_frame(m)
        t.astype(np.float64)
        d.astype(np.float64)
        big = rm.thermal_frame(msg_from(np.full((2, 2), 1e300), "64FC1"))
    assert np.isnan(t).sum() == 8 and np.isnan(d).sum() == 8 and np.all(np.isinf(big))
