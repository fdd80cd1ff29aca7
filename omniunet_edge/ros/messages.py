"""ROS 2 message conversion for the OmniUnet node, in plain Python.

Everything the node does with message fields lives here, so it is tested without ROS: any
object with the ``sensor_msgs/Image`` fields (``header``, ``height``, ``width``,
``encoding``, ``is_bigendian``, ``step``, ``data``) is accepted, and outgoing messages are
filled into objects the caller makes (``sensor_msgs.msg.Image()`` in the node). The rclpy
node in ``deploy/ros2`` is a thin shell over these functions.

Encodings follow ``sensor_msgs/image_encodings``: rgb8, bgr8, rgba8, bgra8, mono8, mono16,
8UC1, 8UC3, 16UC1, 32FC1, 64FC1.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..checks import OPTRIS_16BIT
from ..errors import InputError
from ..confidence import summary as confidence_summary
from ..result import Segmentation

#: encoding -> (dtype, channels)
ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4), "8UC3": ("u1", 3),
    "mono8": ("u1", 1), "8UC1": ("u1", 1), "mono16": ("u2", 1), "16UC1": ("u2", 1),
    "32FC1": ("f4", 1), "64FC1": ("f8", 1),
}

# Topic names of the node's outputs, as Isaac ROS segmentation names them where it has one.
# Relative names: they resolve under the node's namespace (:func:`resolve_topic`).
TOPIC_RAW = "raw_segmentation_mask"
TOPIC_COLOURED = "colored_segmentation_mask"
TOPIC_COST = "cost_map"
TOPIC_CONFIDENCE = "confidence"
#: The unknown pixels (``Segmentation.unknown``: calibrated confidence below the fitted
#: threshold), mono8: 255 unknown, 0 known (all 255 on an unusable map).
TOPIC_UNKNOWN = "unknown_mask"
#: Every image topic the node publishes, in this order.
OUTPUT_TOPICS = (TOPIC_RAW, TOPIC_COLOURED, TOPIC_COST, TOPIC_CONFIDENCE, TOPIC_UNKNOWN)
#: The geometry of those images (sensor_msgs/CameraInfo): the colour camera's intrinsics
#: with the registration crop applied (:func:`camera_info`); the images' sibling, as
#: image_transport pairs an image with ``camera_info`` in its namespace.
TOPIC_CAMERA_INFO = "camera_info"
#: The node's input topics (relative names, remapped to the drivers' in the launch file).
INPUT_TOPICS = {"rgb": "image", "depth": "depth", "thermal": "thermal"}
#: The drivers' topics: realsense2_camera (4.x, align_depth on) and optris_drivers2. The
#: launch file remaps the node's inputs to these; replay reads them from a bag.
DRIVER_TOPICS = {
    "rgb": "/camera/camera/color/image_raw",
    "depth": "/camera/camera/aligned_depth_to_color/image_raw",
    "thermal": "/thermal_image",
}
#: Topic of the node's diagnostic_msgs/DiagnosticArray (absolute: the diagnostic
#: aggregator listens there, whatever the node's namespace), and the name of its status.
TOPIC_DIAGNOSTICS = "/diagnostics"
DIAGNOSTIC_NAME = "omniunet: segmentation"
#: The synchroniser's window (s) and how long without thermal before colour + depth run alone.
SYNC_SLOP_S = 0.05
THERMAL_TIMEOUT_S = 1.0


def image_to_array(msg) -> NDArray:
    """The pixels of an Image message as an (H, W) or (H, W, C) array, in native byte order.

    Row padding (``step`` > width x pixel size) is dropped. The result is a read-only view
    of the message buffer where the byte order allows it.

    Raises:
        InputError: unknown encoding, a step or data length that does not fit the size.
    """
    enc = msg.encoding
    if enc not in ENCODINGS:
        raise InputError(f"image encoding {enc!r} is not supported; use one of {sorted(ENCODINGS)}")
    kind, channels = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    row_bytes = w * channels * dtype.itemsize
    if h <= 0 or w <= 0:
        raise InputError(f"image is {w}x{h}: empty")
    if step < row_bytes:
        raise InputError(f"image step {step} is shorter than a {enc} row of {w} pixels ({row_bytes} bytes)")
    buf = memoryview(msg.data).cast("B") if not isinstance(msg.data, (list, tuple)) else memoryview(bytes(msg.data))
    if len(buf) < step * (h - 1) + row_bytes:
        raise InputError(f"image data has {len(buf)} bytes; {h} rows of step {step} need {step * (h - 1) + row_bytes}")
    rows = np.frombuffer(buf, dtype=np.uint8, count=step * (h - 1) + row_bytes)
    pixels = np.lib.stride_tricks.as_strided(rows, shape=(h, row_bytes), strides=(step, 1))
    arr = pixels.view(dtype).reshape(h, w, channels) if channels > 1 else pixels.view(dtype).reshape(h, w)
    if not dtype.isnative:
        arr = arr.astype(dtype.newbyteorder("="))
    return arr


def colour_frame(msg) -> NDArray[np.uint8]:
    """An RGB frame (H, W, 3) uint8 from an rgb8/bgr8/rgba8/bgra8/8UC3 (BGR, as OpenCV) image."""
    arr = image_to_array(msg)
    if arr.ndim != 3 or arr.dtype != np.uint8:
        raise InputError(f"colour image must be 8-bit with 3 or 4 channels, got {msg.encoding}")
    if msg.encoding in ("bgr8", "bgra8", "8UC3"):
        arr = arr[..., 2::-1]
    return np.ascontiguousarray(arr[..., :3])


def depth_frame(msg) -> NDArray:
    """Depth as the Segmenter takes it: 16UC1/mono16 stays uint16 (the Segmenter's
    ``depth_scale``, RealSense: 1 mm), 32FC1/64FC1 are metres."""
    arr = image_to_array(msg)
    if arr.ndim != 2 or arr.dtype.kind not in "uf" or arr.dtype == np.uint8:
        raise InputError(f"depth image must be 16UC1/mono16 or 32FC1/64FC1, got {msg.encoding}")
    return _quiet_nans(arr)


def _quiet_nans(arr: NDArray) -> NDArray:
    """A float frame with every NaN made a quiet NaN (a garbled message's bytes can hold
    signalling NaNs, which warn at every later cast); a copy only where there is a NaN. NaN
    pixels are the Segmenter's missing pixels either way."""
    if arr.dtype.kind != "f":
        return arr
    nan = np.isnan(arr)
    if not nan.any():
        return arr
    out = np.array(arr, copy=True)
    out[nan] = np.nan
    return out


def thermal_frame(msg, scale_offset: tuple[float, float] = OPTRIS_16BIT) -> NDArray[np.float32]:
    """Thermal in Celsius: 32FC1/64FC1 as they are; 16-bit as ``raw * scale + offset``."""
    arr = image_to_array(msg)
    if arr.ndim != 2 or arr.dtype == np.uint8:
        raise InputError(f"thermal image must be 16UC1/mono16 (raw) or 32FC1/64FC1 (Celsius), got {msg.encoding}")
    if arr.dtype == np.uint16:
        scale, offset = scale_offset
        return (arr.astype(np.float32) * np.float32(scale) + np.float32(offset)).astype(np.float32)
    with np.errstate(over="ignore"):  # a 64FC1 value beyond float32: inf, flagged by the Segmenter
        return _quiet_nans(arr).astype(np.float32, copy=False)


def fill_image(msg, array: NDArray, encoding: str, header=None):
    """Fill an Image message (or any object with its fields) from an array; ``header`` is
    copied so the stamp and frame_id of the input frame travel with the output."""
    kind, channels = ENCODINGS[encoding]
    a = np.ascontiguousarray(array, dtype=np.dtype(kind).newbyteorder("="))
    if (a.ndim == 2 and channels != 1) or (a.ndim == 3 and a.shape[2] != channels) or a.ndim not in (2, 3):
        raise InputError(f"array {a.shape} does not fit encoding {encoding}")
    if header is not None:
        copy_header(header, msg.header)
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = int(np.little_endian is False)
    msg.step = int(a.shape[1] * channels * a.dtype.itemsize)
    msg.data = a.tobytes()
    return msg


def copy_header(src, dst) -> None:
    """stamp (sec, nanosec) and frame_id from one header to another."""
    dst.frame_id = src.frame_id
    dst.stamp.sec = src.stamp.sec
    dst.stamp.nanosec = src.stamp.nanosec


def resolve_topic(name: str, namespace: str = "/") -> str:
    """The fully qualified name of topic ``name`` for a node in ``namespace``, as ROS 2
    resolves it (and ``ros2 bag record`` stores it): an absolute name stays, a relative one
    goes under the namespace (``raw_segmentation_mask`` in ``/rover`` -> ``/rover/raw_segmentation_mask``).

    Raises:
        InputError: a namespace or name that is not a ROS name (letters, digits, ``_``, ``/``).
    """
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    for what, text in (("namespace", ns), ("topic", name)):
        parts = text.strip("/").split("/") if text.strip("/") else []
        if any(not p or not (p[0].isalpha() or p[0] == "_") or not all(c.isalnum() or c == "_" for c in p)
               for p in parts) or (what == "topic" and not parts):
            raise InputError(f"{what} {text!r} is not a ROS name (tokens of letters, digits and _ between /)")
    return name if name.startswith("/") else f"{ns}/{name}"


def camera_info(msg, calibration, size: tuple[int, int], header=None):
    """Fill a sensor_msgs/CameraInfo (or any object with its fields) for the node's output
    images: ``size`` (H, W) pixels cut from the colour image at the calibration's crop
    columns. The aligned depth grid is the colour camera's, so its intrinsics are the colour
    camera's; the crop moves the principal point left by the first crop column
    (``cx - crop[0]``) and nothing else, so a consumer projects an output pixel with K as it
    stands. The frame id stays the colour camera's (the crop is no new optical frame). No
    distortion: the rig's calibration holds none (plumb_bob, zeros). ``roi`` is left
    empty (REP 104: the image is the whole of what this K describes).

    Raises:
        InputError: ``size`` is not the calibration's cropped size.
    """
    if tuple(size) != tuple(calibration.output_size):
        raise InputError(f"camera_info for {size[0]}x{size[1]} images, but the calibration crops to"
                         f" {calibration.output_size[0]}x{calibration.output_size[1]}")
    d, x0 = calibration.depth, calibration.crop[0]
    fx, fy, cx, cy = float(d.fx), float(d.fy), float(d.cx) - x0, float(d.cy)
    if header is not None:
        copy_header(header, msg.header)
    msg.height, msg.width = int(size[0]), int(size[1])
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    msg.binning_x = msg.binning_y = 0
    return msg


def compressed_colour_frame(msg) -> NDArray[np.uint8]:
    """An RGB frame (H, W, 3) uint8 from a sensor_msgs/CompressedImage (``format`` "jpeg"
    or "png", as image_transport's compressed plugin writes it: "rgb8; jpeg compressed
    bgr8"). The image's size is read from its header and bounded before it is decoded.

    Raises:
        InputError: another format (compressedDepth, ...), or data that does not decode.
    """
    from ..frames import decode_image

    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt or not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise InputError(f"compressed colour image of format {msg.format!r}: only jpeg and png are decoded")
    arr = decode_image(bytes(memoryview(msg.data).cast("B")) if not isinstance(msg.data, (list, tuple))
                       else bytes(msg.data), "compressed colour image")
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise InputError(f"compressed colour image decodes to {arr.shape} {arr.dtype}; expected 8-bit colour")
    return np.ascontiguousarray(arr[..., 2::-1])  # OpenCV decodes to BGR(A)


def stamp_seconds(header) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def unknown_mask(result: Segmentation) -> NDArray[np.uint8]:
    """(H, W) uint8: 255 where the pixel is unknown (every pixel of an unusable map), else 0."""
    if not result.usable:
        return np.full(result.labels.shape, 255, np.uint8)
    if result.unknown is None:
        return np.zeros(result.labels.shape, np.uint8)
    return result.unknown.astype(np.uint8) * np.uint8(255)


def output_images(result: Segmentation, header, make: Callable[[], object],
                  void_cost: float | None = None) -> dict[str, object]:
    """The output messages of one result, keyed by topic: class ids (mono8), the map in
    class colours (rgb8), traversal cost (32FC1), confidence (32FC1) and the unknown mask
    (mono8, :func:`unknown_mask`); each carries the colour frame's header."""
    out = {
        TOPIC_RAW: fill_image(make(), result.labels, "mono8", header),
        TOPIC_COLOURED: fill_image(make(), result.colorize(), "rgb8", header),
        TOPIC_CONFIDENCE: fill_image(make(), result.confidence, "32FC1", header),
        TOPIC_UNKNOWN: fill_image(make(), unknown_mask(result), "mono8", header),
    }
    if all(c.cost is not None for c in result.classes) or void_cost is not None:
        out[TOPIC_COST] = fill_image(make(), result.cost_map(void_cost), "32FC1", header)
    return out


@dataclass(frozen=True)
class Diagnostic:
    """One diagnostic_msgs/DiagnosticStatus worth: level (0 OK, 1 WARN, 2 ERROR), message,
    key/value pairs."""

    level: int
    message: str
    values: tuple[tuple[str, str], ...]


#: The start of a diagnostic's message when the model is untrained (as the images' banner).
UNTRAINED_MESSAGE = "UNTRAINED model (random weights): the map is meaningless"


def diagnostic(result: Segmentation | None, stats: Mapping[str, Mapping[str, float]], error: str | None = None,
               *, untrained_sha256: str | None = None) -> Diagnostic:
    """Per-stage latency of the last frame and the rolling p50/p99, the modalities used,
    the flags; WARN for a degraded or late frame, ERROR when the frame failed or the model's
    output was invalid (the map is then unusable).

    ``untrained_sha256``: the model is untrained, and this is its file's sha256; every
    status is then at least WARN, its message starts with :data:`UNTRAINED_MESSAGE` and
    names the hash, and the values carry ``model_untrained`` and ``model_sha256``.
    """
    d = _diagnostic(result, stats, error)
    if untrained_sha256 is None:
        return d
    message = f"{UNTRAINED_MESSAGE} (model sha256 {untrained_sha256[:12]})" + ("" if d.message == "ok" else f"; {d.message}")
    return Diagnostic(max(d.level, 1), message,
                      (*d.values, ("model_untrained", "true"), ("model_sha256", untrained_sha256)))


def _diagnostic(result: Segmentation | None, stats: Mapping[str, Mapping[str, float]], error: str | None) -> Diagnostic:
    values: list[tuple[str, str]] = []
    for stage, s in stats.items():
        if stage == "frames":
            values += [(f"frames_{k}", f"{int(v)}") for k, v in s.items()]
        else:
            values += [(f"{stage}_p50_ms", f"{s['p50']:.2f}"), (f"{stage}_p99_ms", f"{s['p99']:.2f}")]
    if error is not None:
        return Diagnostic(2, error, tuple(values))
    assert result is not None
    values = [(f"{k}_ms", f"{v:.2f}") for k, v in result.timings.items()] + values
    values.append(("modalities", ",".join(result.modalities)))
    values += [(k, "none" if v is None else str(v).lower() if isinstance(v, bool) else str(v))
               for k, v in confidence_summary(result).items()]
    values += [(f"flag_{k}", str(v)) for k, v in result.flags.items()]
    if not result.usable:
        return Diagnostic(2, "model output invalid: the map is unusable (void, maximum cost)", tuple(values))
    if result.late:
        return Diagnostic(1, f"late: {result.timings['total']:.0f} ms > deadline {result.deadline_ms:.0f} ms", tuple(values))
    if result.flags:
        return Diagnostic(1, "degraded input: " + ", ".join(result.flags), tuple(values))
    return Diagnostic(0, "ok", tuple(values))


def thermal_missing(last_thermal_frame: float | None, now: float, timeout_s: float) -> bool:
    """Whether the node should run on colour + depth alone: no synchronised triple (with
    thermal) has come for ``timeout_s`` seconds, or none ever."""
    return last_thermal_frame is None or now - last_thermal_frame > timeout_s
