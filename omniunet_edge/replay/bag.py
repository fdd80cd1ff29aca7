"""Replay a ROS 2 bag through a Segmenter and record the node's outputs in a new bag.

Reads rosbag2 recordings (sqlite3 or MCAP storage) with the ``rosbags`` library, pure Python:
no ROS installation is needed. The colour, aligned depth and thermal topics (defaults: the
drivers', :data:`~omniunet_edge.ros.messages.DRIVER_TOPICS`) are paired by header stamp as
the node pairs them (:mod:`.sync`), converted by the node's own message layer
(:mod:`omniunet_edge.ros.messages`), segmented, and written with the node's output topics:
``raw_segmentation_mask`` (mono8), ``colored_segmentation_mask`` (rgb8), ``confidence``
(32FC1), ``cost_map`` (32FC1) and ``/diagnostics``, each stamped with the colour frame's
header and recorded at the colour message's bag time. A frame that fails is reported on
``/diagnostics`` (ERROR) and in the summary, never the end of the run.

Two passes over the input: the first reads the stamps, the second segments, keeping only
the messages of the sets not yet complete, so memory does not grow with the recording.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..errors import InputError, OmniUnetError, one_line
from ..ros.messages import (
    DIAGNOSTIC_NAME,
    DRIVER_TOPICS,
    OPTRIS_16BIT,
    OUTPUT_TOPICS,
    SYNC_SLOP_S,
    THERMAL_TIMEOUT_S,
    TOPIC_DIAGNOSTICS,
    colour_frame,
    depth_frame,
    diagnostic,
    output_images,
    stamp_seconds,
    thermal_frame,
)
from .sync import synchronise

#: rosbag2 storage plugins by name.
STORAGES = ("sqlite3", "mcap")
IMAGE = "sensor_msgs/msg/Image"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
SENSORS = ("rgb", "depth", "thermal")


def _rosbags():
    try:
        from rosbags.rosbag2 import Reader, StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("reading ROS 2 bags needs the replay extra: pip install '.[replay]' in the omniunet-edge checkout") from None
    return Reader, Writer, StoragePlugin, get_typestore(Stores.ROS2_HUMBLE)


@dataclass
class BagSummary:
    """What a replay read, paired, segmented and wrote."""

    read: dict[str, int] = field(default_factory=dict)  # messages per sensor
    synchronised: int = 0
    segmented: int = 0
    flagged: int = 0  # segmented with a degraded-input flag
    failed: list[tuple[float, str]] = field(default_factory=list)  # (stamp, reason)
    dropped: list[tuple[float, str]] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    written: dict[str, int] = field(default_factory=dict)  # messages per output topic

    def to_dict(self) -> dict:
        lat = np.asarray(self.latency_ms, np.float64)
        return {
            "read": self.read, "synchronised": self.synchronised, "segmented": self.segmented,
            "flagged": self.flagged, "failed": len(self.failed), "dropped": len(self.dropped),
            "mean_latency_ms": float(lat.mean()) if lat.size else None,
            "written": self.written,
            "failures": [{"stamp": s, "reason": r} for s, r in self.failed],
            "drops": [{"stamp": s, "reason": r} for s, r in self.dropped[:100]],
        }

    def line(self) -> str:
        d = self.to_dict()
        lat = f"{d['mean_latency_ms']:.1f} ms" if d["mean_latency_ms"] is not None else "-"
        return (f"read {', '.join(f'{k} {v}' for k, v in self.read.items())}; synchronised {self.synchronised},"
                f" segmented {self.segmented}, flagged {self.flagged}, failed {d['failed']},"
                f" dropped {d['dropped']}; mean latency {lat}")


def check_output_bag(path: Path) -> None:
    if path.exists():
        raise InputError(f"output bag {path} exists already; rosbag2 writes a new folder")
    if not path.parent.is_dir():
        raise InputError(f"output bag {path}: folder {path.parent} does not exist")


def _storage_of(reader_path: Path) -> str:
    return "mcap" if any(p.suffix == ".mcap" for p in reader_path.iterdir()) else "sqlite3"


def replay_bag(
    seg,
    in_bag: str | Path,
    out_bag: str | Path,
    *,
    topics: Mapping[str, str] | None = None,
    storage: str | None = None,
    slop_s: float = SYNC_SLOP_S,
    thermal_timeout_s: float = THERMAL_TIMEOUT_S,
    thermal_scale: tuple[float, float] = OPTRIS_16BIT,
    void_cost: float | None = None,
    on_frame: Callable[[object, tuple, bool], None] | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
) -> BagSummary:
    """Segment every synchronised set of ``in_bag`` with ``seg`` (a Segmenter with a
    calibration: the frames are raw) and write the node's outputs to ``out_bag``.

    Args:
        topics: sensor ("rgb", "depth", "thermal") -> topic; missing ones take the defaults.
        storage: "sqlite3" or "mcap" for the output; default the input's.
        on_frame: called with (result, (rgb, depth, thermal), False) for each segmented
            set (the video writer).
        progress: wraps the list of synchronised sets (a progress bar).

    Raises:
        InputError: the bag cannot be read, lacks the colour or depth topic, or the output
            bag exists already.
    """
    Reader, Writer, StoragePlugin, ts = _rosbags()
    in_bag, out_bag = Path(in_bag), Path(out_bag)
    topics = {**DRIVER_TOPICS, **(topics or {})}
    check_output_bag(out_bag)
    if not in_bag.exists():
        raise InputError(f"bag {in_bag} does not exist")
    summary = BagSummary()
    try:
        reader = Reader(in_bag)
        reader.open()
    except Exception as exc:  # rosbags raises its own reader errors
        raise InputError(one_line(f"cannot read bag {in_bag}: {type(exc).__name__}: {exc}")) from None
    try:
        conns = {s: [c for c in reader.connections if c.topic == topics[s]] for s in SENSORS}
        for s in ("rgb", "depth"):
            if not conns[s]:
                raise InputError(f"bag {in_bag} has no topic {topics[s]} ({s}); it has"
                                 f" {sorted({c.topic for c in reader.connections})}")
        by_conn = {c.id: s for s, cs in conns.items() for c in cs}
        wanted = [c for cs in conns.values() for c in cs]
        # Pass 1: header stamps, per sensor, in arrival order.
        stamps: dict[str, list[float]] = {s: [] for s in SENSORS}
        for conn, _t, raw in reader.messages(connections=wanted):
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            stamps[by_conn[conn.id]].append(stamp_seconds(msg.header))
        summary.read = {s: len(v) for s, v in stamps.items()}
        order = {s: sorted(range(len(v)), key=v.__getitem__) for s, v in stamps.items()}
        sorted_stamps = {s: [stamps[s][i] for i in order[s]] for s in SENSORS}
        matches, dropped = synchronise(sorted_stamps["rgb"], sorted_stamps["depth"], sorted_stamps["thermal"],
                                       slop_s, thermal_timeout_s)
        summary.synchronised = len(matches)
        summary.dropped = [(sorted_stamps["rgb"][d.colour], d.reason) for d in dropped]
        # Arrival ordinal per sensor of each set's messages.
        sets = [{"rgb": order["rgb"][m.colour], "depth": order["depth"][m.depth],
                 **({"thermal": order["thermal"][m.thermal]} if m.thermal is not None else {})} for m in matches]
        owner = {(s, k): n for n, st in enumerate(sets) for s, k in st.items()}
        plugin = StoragePlugin.MCAP if (storage or _storage_of(in_bag)) == "mcap" else StoragePlugin.SQLITE3
        with Writer(out_bag, version=9, storage_plugin=plugin) as writer:
            out_conns = {t: writer.add_connection(t, IMAGE, typestore=ts) for t in OUTPUT_TOPICS}
            out_conns[TOPIC_DIAGNOSTICS] = writer.add_connection(TOPIC_DIAGNOSTICS, DIAGNOSTIC_ARRAY, typestore=ts)
            summary.written = {t: 0 for t in out_conns}
            pending: dict[int, dict[str, tuple[object, int]]] = {}
            seen = {s: 0 for s in SENSORS}
            bar = iter(progress(range(len(sets)))) if progress else None
            for conn, t, raw in reader.messages(connections=wanted):
                s = by_conn[conn.id]
                k, seen[s] = seen[s], seen[s] + 1
                n = owner.get((s, k))
                if n is None:
                    continue
                pending.setdefault(n, {})[s] = (ts.deserialize_cdr(raw, conn.msgtype), t)
                if len(pending[n]) == len(sets[n]):
                    _segment_one(seg, pending.pop(n), writer, out_conns, ts, summary, thermal_scale, void_cost, on_frame)
                    if bar is not None:
                        next(bar, None)
    finally:
        reader.close()
    return summary


def _segment_one(seg, msgs, writer, out_conns, ts, summary: BagSummary, thermal_scale, void_cost, on_frame) -> None:
    colour, bag_time = msgs["rgb"]
    header = colour.header
    stamp = stamp_seconds(header)
    try:
        frames = (colour_frame(colour), depth_frame(msgs["depth"][0]),
                  thermal_frame(msgs["thermal"][0], thermal_scale) if "thermal" in msgs else None)
        result = seg.segment(*frames)
    except OmniUnetError as exc:  # a bad frame: reported, the replay goes on
        summary.failed.append((stamp, str(exc)))
        _write(writer, out_conns[TOPIC_DIAGNOSTICS], bag_time,
               _diagnostic_array(ts, diagnostic(None, seg.stats(), error=str(exc)), header, seg.providers[0]),
               DIAGNOSTIC_ARRAY, ts, summary)
        return
    summary.segmented += 1
    summary.flagged += bool(result.flags)
    summary.latency_ms.append(result.timings["total"])
    for topic, msg in output_images(result, header, _blank_image, void_cost).items():
        _write(writer, out_conns[topic], bag_time, _to_image(ts, msg), IMAGE, ts, summary)
    _write(writer, out_conns[TOPIC_DIAGNOSTICS], bag_time,
           _diagnostic_array(ts, diagnostic(result, seg.stats()), header, seg.providers[0]), DIAGNOSTIC_ARRAY, ts,
           summary)
    if on_frame is not None:
        on_frame(result, frames, False)


def _write(writer, conn, bag_time: int, msg, msgtype: str, ts, summary: BagSummary) -> None:
    writer.write(conn, bag_time, ts.serialize_cdr(msg, msgtype))
    summary.written[conn.topic] += 1


def _blank_image() -> SimpleNamespace:
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""),
                           height=0, width=0, encoding="", is_bigendian=0, step=0, data=b"")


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
