"""``omniunet_node``: RealSense colour + aligned depth + Optris thermal in, terrain maps out.

A thin rclpy shell in the style of Isaac ROS segmentation: every message field is handled
by ``omniunet_edge.ros.messages`` (tested without ROS); this file only wires topics,
parameters and the synchroniser. It keeps one ``Segmenter`` warm for its lifetime.

Subscribes (remap as needed):
    image (sensor_msgs/Image)  colour, rgb8/bgr8, aligned to depth
    depth (sensor_msgs/Image)  aligned depth, 16UC1 (mm) or 32FC1 (m)
    thermal (sensor_msgs/Image)  32FC1 Celsius or 16-bit raw (thermal_scale/offset)
Publishes:
    raw_segmentation_mask (mono8), colored_segmentation_mask (rgb8), cost_map (32FC1),
    confidence (32FC1), camera_info (their geometry: the colour camera cropped), all with
    the colour frame's header; /diagnostics (every status WARN with an untrained model).
"""

from __future__ import annotations

import time

import message_filters
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image

from omniunet_edge.calibration import Calibration
from omniunet_edge.contract import sha256_file
from omniunet_edge.errors import OmniUnetError
from omniunet_edge.registration import REALSENSE_DEPTH_SCALE
from omniunet_edge.ros.messages import (
    DIAGNOSTIC_NAME,
    INPUT_TOPICS,
    OPTRIS_16BIT,
    OUTPUT_TOPICS,
    SYNC_SLOP_S,
    THERMAL_TIMEOUT_S,
    TOPIC_CAMERA_INFO,
    TOPIC_DIAGNOSTICS,
    camera_info,
    colour_frame,
    depth_frame,
    diagnostic,
    output_images,
    stamp_seconds,
    thermal_frame,
    thermal_missing,
)
from omniunet_edge.segmenter import Segmenter
from omniunet_edge.session import OWN_PROCESS_FLUSH_DENORMALS


class OmniUnetNode(Node):
    def __init__(self) -> None:
        super().__init__("omniunet")
        p = {name: self.declare_parameter(name, default).value for name, default in (
            ("model", ""), ("device", "auto"), ("calibration_file", ""), ("deadline_ms", 0.0),
            ("depth_scale", REALSENSE_DEPTH_SCALE), ("thermal_scale", OPTRIS_16BIT[0]),
            ("thermal_offset", OPTRIS_16BIT[1]),
            ("slop_s", SYNC_SLOP_S), ("queue_size", 5), ("thermal_timeout_s", THERMAL_TIMEOUT_S), ("void_cost", -1.0),
        )}
        if not p["model"]:
            raise OmniUnetError("parameter 'model' (path of the exported .onnx) is required")
        calibration = Calibration.load(p["calibration_file"]) if p["calibration_file"] else None
        self.seg = Segmenter(p["model"], device=p["device"], calibration=calibration,
                             depth_scale=p["depth_scale"], deadline_ms=p["deadline_ms"] or None,
                             flush_denormals=OWN_PROCESS_FLUSH_DENORMALS)
        self.get_logger().info(f"warming up {p['model']} on {self.seg.providers[0]}")
        self.get_logger().info(f"first run {self.seg.warmup():.0f} ms")
        self.thermal_scale = (p["thermal_scale"], p["thermal_offset"])
        self.void_cost = None if p["void_cost"] < 0 else p["void_cost"]
        self.thermal_timeout = p["thermal_timeout_s"]
        self.last_triple: float | None = None
        self.pubs = {t: self.create_publisher(Image, t, 2) for t in OUTPUT_TOPICS}
        self.info = self.create_publisher(CameraInfo, TOPIC_CAMERA_INFO, 2)
        self.untrained = sha256_file(self.seg.model_path) if self.seg.info.untrained else None
        self.diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        colour, depth, thermal = (
            message_filters.Subscriber(self, Image, INPUT_TOPICS[m], qos_profile=qos_profile_sensor_data)
            for m in ("rgb", "depth", "thermal")
        )
        q, slop = p["queue_size"], p["slop_s"]
        self.sync3 = message_filters.ApproximateTimeSynchronizer([colour, depth, thermal], q, slop)
        self.sync3.registerCallback(self.on_triple)
        # Colour + depth alone keep the maps coming when the thermal camera drops out.
        self.sync2 = message_filters.ApproximateTimeSynchronizer([colour, depth], q, slop)
        self.sync2.registerCallback(self.on_pair)

    def on_triple(self, colour: Image, depth: Image, thermal: Image) -> None:
        self.last_triple = time.monotonic()
        self.run(colour, depth, thermal)

    def on_pair(self, colour: Image, depth: Image) -> None:
        if thermal_missing(self.last_triple, time.monotonic(), self.thermal_timeout):
            self.run(colour, depth, None)

    def run(self, colour: Image, depth: Image, thermal: Image | None) -> None:
        try:
            t = thermal_frame(thermal, self.thermal_scale) if thermal is not None else None
            result = self.seg.segment(colour_frame(colour), depth_frame(depth), t)
        except OmniUnetError as exc:  # a bad frame: report it, keep running
            self.publish_diagnostic(diagnostic(None, self.seg.stats(), error=str(exc), untrained_sha256=self.untrained),
                                    colour.header)
            return
        for topic, msg in output_images(result, colour.header, Image, self.void_cost).items():
            self.pubs[topic].publish(msg)
        if self.seg.calibration is not None:
            self.info.publish(camera_info(CameraInfo(), self.seg.calibration, result.labels.shape, colour.header))
        self.publish_diagnostic(diagnostic(result, self.seg.stats(), untrained_sha256=self.untrained), colour.header)
        if result.late:
            self.get_logger().warn(f"late frame at {stamp_seconds(colour.header):.3f}: {result.timings['total']:.0f} ms")

    def publish_diagnostic(self, d, header) -> None:
        status = DiagnosticStatus(level=bytes([d.level]), name=DIAGNOSTIC_NAME, message=d.message,
                                  hardware_id=self.seg.providers[0])
        status.values = [KeyValue(key=k, value=v) for k, v in d.values]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = header.stamp
        self.diag.publish(arr)


def main(args=None) -> None:
    rclpy.init(args=args)
    try:
        node = OmniUnetNode()
    except OmniUnetError as exc:
        print(f"omniunet_node: {exc}")
        rclpy.shutdown()
        raise SystemExit(1) from None
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
