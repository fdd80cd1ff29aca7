"""Replay a ROS 2 bag through a Segmenter and record the node's outputs in a new bag.

Reads rosbag2 recordings (sqlite3 or MCAP storage: the bag folder, or its ``.mcap``/``.db3``
file) with the ``rosbags`` library, pure Python: no ROS installation is needed. The colour
(``sensor_msgs/Image``, or ``CompressedImage`` jpeg/png), aligned depth and thermal topics
(defaults: the drivers', :data:`~omniunet_edge.ros.messages.DRIVER_TOPICS`) are paired by
header stamp as the node pairs them (:mod:`.sync`), converted by the node's own message
layer (:mod:`omniunet_edge.ros.messages`), segmented, and written as ``ros2 bag record``
would store the node's outputs: its relative topics resolved under ``namespace`` (default
the root, as ``deploy/ros2`` launches it: ``/raw_segmentation_mask`` (mono8),
``/colored_segmentation_mask`` (rgb8), ``/confidence`` and ``/cost_map`` (32FC1),
``/camera_info`` (the cropped images' geometry, :func:`~omniunet_edge.ros.messages.camera_info`))
and ``/diagnostics``, each stamped with the colour frame's header and recorded at the colour
message's bag time. An untrained model's every status is WARN and names the model's sha256,
as the images' banner does.

What cannot be used is reported and skipped, never the end of the run: a frame that fails
(``/diagnostics`` ERROR, ``failed``), a message that does not decode (``damaged``: topic, bag
time, reason). Damage at the storage level (a truncated or garbled sqlite3/MCAP file, or
fewer messages than its index lists) refuses the bag before anything is written, or with
``salvage`` segments what came before it and returns ``complete=False``. An output that
cannot be completed is removed. Every file is checked to be a regular file (with ``stat``)
before rosbags opens it, and ``-o`` inside the input is refused before anything is read.

Two passes over the input: the first reads the stamps, the second segments, keeping only
the messages of the sets not yet complete, so memory does not grow with the recording. Both
decode through :func:`.bagfile.decode`, so the arrival ordinals that pair the sets count the
same messages.
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..contract import sha256_file
from ..errors import InputError, one_line
from ..ros.messages import (
    DRIVER_TOPICS,
    OPTRIS_16BIT,
    OUTPUT_TOPICS,
    SYNC_SLOP_S,
    THERMAL_TIMEOUT_S,
    TOPIC_CAMERA_INFO,
    TOPIC_DIAGNOSTICS,
    resolve_topic,
    stamp_seconds,
)
from .bagfile import (
    COMPRESSED_IMAGE,
    SENSOR_TYPES,
    Stream,
    check_bag_path,
    check_output_bag,
    decode,
    decode_errors,
)
from .bagout import Output
from .sync import synchronise

#: rosbag2 storage plugins by name.
STORAGES = ("sqlite3", "mcap")
SENSORS = ("rgb", "depth", "thermal")
#: Entries of a summary's lists kept in ``to_dict`` (the counts are always whole).
LIST_CAP = 100


def _rosbags():
    try:
        from rosbags.rosbag2 import Reader, StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("reading ROS 2 bags needs the replay extra: pip install '.[replay]' in the omniunet-edge checkout") from None
    return Reader, Writer, StoragePlugin, get_typestore(Stores.ROS2_HUMBLE)


@dataclass
class BagSummary:
    """What a replay read, paired, segmented and wrote, and what it could not use."""

    read: dict[str, int] = field(default_factory=dict)  # decodable messages per sensor
    synchronised: int = 0
    segmented: int = 0
    flagged: int = 0  # segmented with a degraded-input flag
    flags: dict[str, int] = field(default_factory=dict)  # flag -> sets that carry it
    failed: list[tuple[float, str]] = field(default_factory=list)  # (stamp, reason)
    dropped: list[tuple[float, str]] = field(default_factory=list)
    damaged: list[tuple[str, int, str]] = field(default_factory=list)  # (topic, bag time ns, reason)
    #: sensor -> colour stamps of the sets that ran without it (a sensor dropping out mid-run)
    without: dict[str, list[float]] = field(default_factory=dict)
    latency_ms: list[float] = field(default_factory=list)
    written: dict[str, int] = field(default_factory=dict)  # messages per output topic
    complete: bool = True  # False: storage damage ended the read (``salvage``)
    storage_error: str | None = None

    def to_dict(self) -> dict:
        lat = np.asarray(self.latency_ms, np.float64)
        return {
            "read": self.read, "synchronised": self.synchronised, "segmented": self.segmented,
            "flagged": self.flagged, "flags": self.flags, "failed": len(self.failed), "dropped": len(self.dropped),
            "damaged": len(self.damaged), "complete": self.complete, "storage_error": self.storage_error,
            "without": {s: len(v) for s, v in self.without.items()},
            "without_stamps": {s: v[:LIST_CAP] for s, v in self.without.items()},
            "mean_latency_ms": float(lat.mean()) if lat.size else None,
            "written": self.written,
            "failures": [{"stamp": s, "reason": r} for s, r in self.failed],
            "drops": [{"stamp": s, "reason": r} for s, r in self.dropped[:LIST_CAP]],
            "damage": [{"topic": t, "bag_time_ns": n, "reason": r} for t, n, r in self.damaged[:LIST_CAP]],
        }

    def line(self) -> str:
        d = self.to_dict()
        lat = f"{d['mean_latency_ms']:.1f} ms" if d["mean_latency_ms"] is not None else "-"
        top = sorted(self.flags.items(), key=lambda kv: -kv[1])
        note = f" ({', '.join(f'{k} {n}' for k, n in top[:4])}{', ...' if len(top) > 4 else ''})" if top else ""
        gaps = "".join(f", without {s} {len(v)}" for s, v in self.without.items() if v)
        return (f"read {', '.join(f'{k} {v}' for k, v in self.read.items())}; synchronised {self.synchronised},"
                f" segmented {self.segmented}, flagged {self.flagged}{note}, failed {d['failed']},"
                f" dropped {d['dropped']}, damaged {d['damaged']}{gaps}; mean latency {lat}"
                + ("" if self.complete else f"; INCOMPLETE: {self.storage_error}"))


def replay_bag(
    seg,
    in_bag: str | Path,
    out_bag: str | Path,
    *,
    topics: Mapping[str, str] | None = None,
    modalities: Iterable[str] = SENSORS,
    storage: str | None = None,
    namespace: str = "/",
    slop_s: float = SYNC_SLOP_S,
    thermal_timeout_s: float = THERMAL_TIMEOUT_S,
    thermal_scale: tuple[float, float] = OPTRIS_16BIT,
    void_cost: float | None = None,
    salvage: bool = False,
    max_damaged: int | None = None,
    on_frame: Callable[[object, tuple, bool], None] | None = None,
    progress: Callable[[Iterable], Iterable] | None = None,
    warn: Callable[[str], None] | None = None,
) -> BagSummary:
    """Segment every synchronised set of ``in_bag`` with ``seg`` (a Segmenter with a
    calibration: the frames are raw) and write the node's outputs to ``out_bag``.

    The synchronised sets, in order, are a fresh stream
    (:meth:`~omniunet_edge.segmenter.Segmenter.reset_stream`): a stuck camera is flagged.

    Args:
        topics: sensor ("rgb", "depth", "thermal") -> topic; missing ones take the defaults.
        modalities: the sensors to read (default all three; rgb and depth always). One
            asked for and absent for the whole bag is an error; leave it out to run without.
        storage: "sqlite3" or "mcap" for the output; default the input's.
        namespace: the node's namespace the output topics resolve under (default the root).
        salvage: on storage damage, segment the messages before it (``complete=False``)
            instead of refusing the bag.
        max_damaged: refuse the bag when more messages than this do not decode (the wrong
            bag, or garbage); default no limit.
        on_frame: called with (result, (rgb, depth, thermal), False) for each segmented
            set (the video writer).
        progress: wraps the list of synchronised sets (a progress bar).
        warn: called once with a line for each thing worth saying during the run (a
            sensor dropping out, damaged messages).

    Raises:
        InputError: the bag cannot be read, is damaged at the storage level (without
            ``salvage``), lacks a topic asked for, has one of a type it cannot read, or the
            output bag exists already, lies in the input or cannot be written.
    """
    _, Writer, StoragePlugin, ts = _rosbags()
    in_bag, out_bag = Path(in_bag), Path(out_bag)
    topics = {**DRIVER_TOPICS, **(topics or {})}
    mods = tuple(m for m in SENSORS if m in set(modalities))
    if set(modalities) - set(SENSORS) or not {"rgb", "depth"} <= set(mods):
        raise InputError(f"a bag replay reads rgb and depth (the node pairs colour with depth) and, if asked,"
                         f" thermal; got modalities {','.join(modalities)}")
    if seg.calibration is None:
        raise InputError("a bag holds raw frames: the Segmenter needs a calibration")
    out_names = {t: resolve_topic(t, namespace) for t in (*OUTPUT_TOPICS, TOPIC_CAMERA_INFO, TOPIC_DIAGNOSTICS)}
    check_output_bag(out_bag, in_bag)
    reader, in_storage = _open(in_bag, salvage)
    say = warn or (lambda line: None)
    summary = BagSummary()
    try:
        conns = _connections(reader, topics, mods, in_bag)
        by_conn = {c.id: s for s, cs in conns.items() for c in cs}
        wanted = [c for cs in conns.values() for c in cs]
        errors = decode_errors()
        # Pass 1: header stamps, per sensor, in arrival order (decodable messages only).
        stamps: dict[str, list[float]] = {s: [] for s in mods}
        stream = Stream(reader, wanted)
        per_conn = {c.id: 0 for c in wanted}
        for conn, t, raw in stream:
            per_conn[conn.id] += 1
            msg, why = decode(ts, conn.msgtype, raw, errors)
            if msg is None:
                summary.damaged.append((conn.topic, int(t), why))
                if max_damaged is not None and len(summary.damaged) > max_damaged:
                    raise InputError(one_line(f"bag {in_bag}: more than {max_damaged} messages do not decode (the"
                                              f" first on {summary.damaged[0][0]}: {summary.damaged[0][2]}): is it"
                                              " the right bag?"))
                continue
            stamps[by_conn[conn.id]].append(stamp_seconds(msg.header))
        error = stream.error or _short(wanted, per_conn)
        if error is not None:
            if not salvage:
                raise InputError(one_line(f"bag {in_bag} is damaged: {error}; nothing was written (--salvage"
                                          f" segments the {stream.count} messages before the damage)"))
            summary.complete, summary.storage_error = False, error
            say(f"bag {in_bag} is damaged after {stream.count} messages: {error}; segmenting those")
        summary.read = {s: len(v) for s, v in stamps.items()}
        for s in mods:
            if not stamps[s]:
                raise InputError(one_line(f"bag {in_bag} is damaged ({error}) before its first {s} message; nothing"
                                          " was written") if error else
                                 f"bag {in_bag}: no {s} message on {topics[s]} could be decoded"
                                 f" ({sum(1 for d in summary.damaged if d[0] == topics[s])} damaged)")
        if summary.damaged:
            t0, n0, r0 = summary.damaged[0]
            say(f"{len(summary.damaged)} damaged messages skipped (the first on {t0} at bag time {n0} ns: {r0})")
        for s in SENSORS:
            stamps.setdefault(s, [])
        order = {s: sorted(range(len(v)), key=v.__getitem__) for s, v in stamps.items()}
        sorted_stamps = {s: [stamps[s][i] for i in order[s]] for s in SENSORS}
        matches, dropped = synchronise(sorted_stamps["rgb"], sorted_stamps["depth"], sorted_stamps["thermal"],
                                       slop_s, thermal_timeout_s if "thermal" in mods else 0.0)
        summary.synchronised = len(matches)
        summary.dropped = [(sorted_stamps["rgb"][d.colour], d.reason) for d in dropped]
        if dropped:
            why = Counter(r.split(" (")[0] for _, r in summary.dropped)
            say(f"{len(dropped)} of {len(sorted_stamps['rgb'])} colour frames dropped, as the node would: "
                + ", ".join(f"{r} ({n})" for r, n in why.most_common()))
        if "thermal" in mods:
            summary.without["thermal"] = [sorted_stamps["rgb"][m.colour] for m in matches if m.thermal is None]
            gone = summary.without["thermal"]
            if gone:
                say(f"thermal missing for {len(gone)} of {len(matches)} sets (stamps {gone[0]:.3f} to {gone[-1]:.3f} s):"
                    " they ran on colour and depth (flagged thermal_absent)")
        # Arrival ordinal per sensor of each set's messages.
        sets = [{"rgb": order["rgb"][m.colour], "depth": order["depth"][m.depth],
                 **({"thermal": order["thermal"][m.thermal]} if m.thermal is not None else {})} for m in matches]
        owner = {(s, k): n for n, st in enumerate(sets) for s, k in st.items()}
        plugin = StoragePlugin.MCAP if (storage or in_storage) == "mcap" else StoragePlugin.SQLITE3
        untrained = sha256_file(seg.model_path) if seg.info.untrained else None
        out = Output(ts, seg, out_names, summary, thermal_scale, void_cost, untrained)
        seg.reset_stream()  # the bag is a stream of its own (health: a stuck camera, drift)
        existed = os.path.lexists(out_bag)  # only a bag this run makes is removed
        write_errors = (OSError, *_writer_errors())
        try:
            with Writer(out_bag, version=9, storage_plugin=plugin) as writer:
                out.open(writer)
                pending: dict[int, dict[str, tuple[object, int, str]]] = {}
                seen = {s: 0 for s in SENSORS}
                bar = iter(progress(range(len(sets)))) if progress else None
                if bar is not None:
                    next(bar, None)
                again = Stream(reader, wanted, limit=stream.count)
                for conn, t, raw in again:
                    msg, _why = decode(ts, conn.msgtype, raw, errors)
                    if msg is None:
                        continue  # counted in pass 1
                    s = by_conn[conn.id]
                    k, seen[s] = seen[s], seen[s] + 1
                    n = owner.get((s, k))
                    if n is None:
                        continue
                    pending.setdefault(n, {})[s] = (msg, t, conn.msgtype)
                    if len(pending[n]) == len(sets[n]):
                        out.segment(pending.pop(n), on_frame)
                        if bar is not None:
                            next(bar, None)
                if again.error is not None:
                    raise InputError(one_line(f"bag {in_bag} could not be read again: {again.error}"))
        except BaseException as exc:  # an output that cannot be completed is removed
            if not existed:
                shutil.rmtree(out_bag, ignore_errors=True)
            if isinstance(exc, write_errors):  # a full disk, a folder gone: not a bug, one line
                raise InputError(one_line(f"cannot write bag {out_bag} ({type(exc).__name__}: {exc});"
                                          " the partial bag was removed")) from None
            raise
    finally:
        reader.close()
    return summary


def _writer_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag2 import WriterError
    from rosbags.serde import SerdeError

    return WriterError, SerdeError


def _open(in_bag: Path, salvage: bool = False):
    """An open rosbags Reader of ``in_bag`` (checked first) and its storage plugin."""
    Reader = _rosbags()[0]
    source, storage = check_bag_path(in_bag)
    try:
        reader = Reader(source)
        reader.open()
    except Exception as exc:  # rosbags raises its own reader errors
        # A bag cut short where its file cannot even be opened (sqlite's header or index,
        # MCAP's end magic) has nothing --salvage could read message by message.
        why = ("; --salvage cannot help: the storage cannot be opened at all, so no message before the damage"
               " can be read (nothing was written)" if salvage else "")
        raise InputError(one_line(f"cannot read bag {in_bag}: {type(exc).__name__}: {exc}{why}")) from None
    return reader, storage


def check_bag(in_bag: str | Path, topics: Mapping[str, str] | None = None, modalities: Iterable[str] = SENSORS) -> None:
    """What :func:`replay_bag` checks of its input before it reads a message (the files, the
    index, the topics and their types), for a tool to call before it loads a model.

    Raises:
        InputError: as :func:`replay_bag` for those.
    """
    reader, _ = _open(Path(in_bag))
    try:
        _connections(reader, {**DRIVER_TOPICS, **(topics or {})}, tuple(m for m in SENSORS if m in set(modalities)),
                     Path(in_bag))
    finally:
        reader.close()


def _connections(reader, topics: Mapping[str, str], mods: tuple[str, ...], in_bag: Path) -> dict[str, list]:
    """The connections of each sensor's topic, every one of a type the replay reads.

    Raises:
        InputError: a topic asked for is absent (the bag's topics named), or of another type.
    """
    have = sorted({c.topic for c in reader.connections})
    conns = {s: [c for c in reader.connections if c.topic == topics[s]] for s in mods}
    for s in mods:
        if not conns[s]:
            hint = "; to run without thermal, give --modalities rgb,depth" if s == "thermal" else ""
            raise InputError(one_line(f"bag {in_bag} has no topic {topics[s]} ({s}); its topics are"
                                      f" {', '.join(have) or '(none)'}{hint}", 2000))
        for c in conns[s]:
            if c.msgtype not in SENSOR_TYPES[s]:
                also = " (compressedDepth is not decoded: record the raw topic)" if c.msgtype == COMPRESSED_IMAGE else ""
                raise InputError(f"bag {in_bag}: topic {c.topic} ({s}) is {c.msgtype}; a {s} topic is"
                                 f" {' or '.join(SENSOR_TYPES[s])}{also}")
    return conns


def _short(wanted, per_conn: Mapping[int, int]) -> str | None:
    """Where the storage yielded fewer messages than its index lists (a damaged chunk the
    reader skipped without a word), the first such topic."""
    for c in wanted:
        if c.msgcount and per_conn[c.id] < c.msgcount:
            return f"its index lists {c.msgcount} messages on {c.topic}, {per_conn[c.id]} could be read"
    return None
