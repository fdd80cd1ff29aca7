"""The output bag of a replay: its connections, named as ``ros2 bag record`` stores the
node's topics, and what one synchronised set writes into them (the four images, the
camera_info, the diagnostic), as rosbags messages."""

from __future__ import annotations

from collections.abc import Mapping
from types import SimpleNamespace

import numpy as np

from ..errors import OmniUnetError
from ..ros.messages import (
    DIAGNOSTIC_NAME,
    OUTPUT_TOPICS,
    TOPIC_CAMERA_INFO,
    TOPIC_DIAGNOSTICS,
    camera_info,
    colour_frame,
    compressed_colour_frame,
    depth_frame,
    diagnostic,
    output_images,
    stamp_seconds,
    thermal_frame,
)
from .bagfile import CAMERA_INFO, COMPRESSED_IMAGE, DIAGNOSTIC_ARRAY, IMAGE


class Output:
    """The output bag's connections and what one set writes into them."""

    def __init__(self, ts, seg, names: Mapping[str, str], summary, thermal_scale, void_cost,
                 untrained_sha256: str | None) -> None:
        self.ts, self.seg, self.names, self.summary = ts, seg, names, summary
        self.thermal_scale, self.void_cost, self.untrained = thermal_scale, void_cost, untrained_sha256

    def open(self, writer) -> None:
        self.writer = writer
        types = {**{t: IMAGE for t in OUTPUT_TOPICS}, TOPIC_CAMERA_INFO: CAMERA_INFO, TOPIC_DIAGNOSTICS: DIAGNOSTIC_ARRAY}
        self.conns = {t: writer.add_connection(self.names[t], types[t], typestore=self.ts) for t in types}
        self.types = types
        self.summary.written = {self.names[t]: 0 for t in types}

    def write(self, topic: str, bag_time: int, msg) -> None:
        self.writer.write(self.conns[topic], bag_time, self.ts.serialize_cdr(msg, self.types[topic]))
        self.summary.written[self.names[topic]] += 1

    def diagnostic(self, result, header, bag_time: int, error: str | None = None) -> None:
        d = diagnostic(result, self.seg.stats(), error, untrained_sha256=self.untrained)
        self.write(TOPIC_DIAGNOSTICS, bag_time, _diagnostic_array(self.ts, d, header, self.seg.providers[0]))

    def segment(self, msgs, on_frame) -> None:
        colour, bag_time, colour_type = msgs["rgb"]
        header = colour.header
        stamp = stamp_seconds(header)
        summary = self.summary
        try:
            rgb = compressed_colour_frame(colour) if colour_type == COMPRESSED_IMAGE else colour_frame(colour)
            frames = (rgb, depth_frame(msgs["depth"][0]),
                      thermal_frame(msgs["thermal"][0], self.thermal_scale) if "thermal" in msgs else None)
            result = self.seg.segment(*frames)
        except OmniUnetError as exc:  # a bad frame: reported, the replay goes on
            summary.failed.append((stamp, str(exc)))
            self.diagnostic(None, header, bag_time, error=str(exc))
            return
        summary.segmented += 1
        summary.flagged += bool(result.flags)
        for k in result.flags:
            summary.flags[k] = summary.flags.get(k, 0) + 1
        summary.latency_ms.append(result.timings["total"])
        for topic, msg in output_images(result, header, _blank_image, self.void_cost).items():
            self.write(topic, bag_time, _to_image(self.ts, msg))
        info = camera_info(_blank_camera_info(), self.seg.calibration, result.labels.shape, header)
        self.write(TOPIC_CAMERA_INFO, bag_time, _to_camera_info(self.ts, info))
        self.diagnostic(result, header, bag_time)
        if on_frame is not None:
            on_frame(result, frames, False)


def _blank_image() -> SimpleNamespace:
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""),
                           height=0, width=0, encoding="", is_bigendian=0, step=0, data=b"")


def _blank_camera_info() -> SimpleNamespace:
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""))


def _to_camera_info(ts, m):
    Info, Roi = ts.types[CAMERA_INFO], ts.types["sensor_msgs/msg/RegionOfInterest"]
    return Info(header=_header(ts, m.header), height=m.height, width=m.width, distortion_model=m.distortion_model,
                d=np.asarray(m.d, np.float64), k=np.asarray(m.k, np.float64), r=np.asarray(m.r, np.float64),
                p=np.asarray(m.p, np.float64), binning_x=m.binning_x, binning_y=m.binning_y,
                roi=Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def _header(ts, h):
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    return Header(stamp=Time(sec=int(h.stamp.sec), nanosec=int(h.stamp.nanosec)), frame_id=str(h.frame_id))


def _to_image(ts, m):
    Image = ts.types[IMAGE]
    return Image(header=_header(ts, m.header), height=m.height, width=m.width, encoding=m.encoding,
                 is_bigendian=m.is_bigendian, step=m.step, data=np.frombuffer(m.data, np.uint8))


def _diagnostic_array(ts, d, header, hardware_id: str):
    Array = ts.types[DIAGNOSTIC_ARRAY]
    Status = ts.types["diagnostic_msgs/msg/DiagnosticStatus"]
    KeyValue = ts.types["diagnostic_msgs/msg/KeyValue"]
    status = Status(level=d.level, name=DIAGNOSTIC_NAME, message=d.message, hardware_id=hardware_id,
                    values=[KeyValue(key=k, value=v) for k, v in d.values])
    return Array(header=_header(ts, header), status=[status])
