"""``omniunet-segment --frames DIR`` / ``--bag IN_BAG``: a recorded traverse through the
Segmenter (:mod:`omniunet_edge.replay`), with a progress bar and a summary at the end. Part
of ``omniunet-segment``; its output checks (new, writable, outside the input) run before
anything is read and before the model loads.

What the run could not use is said on stderr, one line each (capped), and in the summary:
frames skipped, messages damaged, sensors missing for some frames. A sensor asked for (by
default all three) that is missing for the whole run is an error: ``--modalities`` says
which to run without. Exit status 1 when a bag was damaged at the storage level
(``--salvage`` keeps what came before the damage, still status 1).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import Counter
from pathlib import Path

from ..errors import InputError
from ..ros.messages import DRIVER_TOPICS, SYNC_SLOP_S, THERMAL_TIMEOUT_S
from .common import positive_float, positive_int

SENSORS = ("rgb", "depth", "thermal")
#: Lines of one kind (skipped frames, damaged messages) printed before "... and N more".
MAX_LINES = 20


def modalities_arg(text: str) -> tuple[str, ...]:
    """argparse type: a comma list of sensors, rgb among them (``rgb,depth``)."""
    mods = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in mods if m not in SENSORS]
    if bad or "rgb" not in mods:
        raise argparse.ArgumentTypeError(f"must list rgb and any of depth, thermal (comma-separated), got {text!r}")
    return tuple(m for m in SENSORS if m in mods)


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("replay a traverse (instead of one frame; -o is then a folder or a bag)")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--frames", type=Path, metavar="DIR",
                     help="a folder of frames: the BASEPROD layout (imgs/, depths/, thermals/) or raw rgb/, depth/,"
                     " thermal/ paired by file name (README: 'Replay a traverse'); -o OUT_DIR gets a PNG per frame"
                     " and summary.json")
    src.add_argument("--bag", type=Path, metavar="IN_BAG",
                     help="a ROS 2 bag (sqlite3 or MCAP): its folder or its .mcap/.db3 file; -o OUT_BAG (a new"
                     " folder) gets the node's output topics")
    g.add_argument("--modalities", type=modalities_arg, default=SENSORS, metavar="LIST",
                   help="sensors to use, e.g. rgb,depth (default rgb,depth,thermal): one asked for and missing for"
                   " the whole traverse is an error")
    g.add_argument("--figures", action="store_true", help="--frames: also write <id>_figure.png side by side")
    g.add_argument("--video", type=Path, metavar="OUT.mp4", help="the side-by-side figures as a video (.mp4, .avi)")
    g.add_argument("--fps", type=positive_float, default=10.0, help="--video frame rate (default %(default)s)")
    g.add_argument("--storage", choices=("sqlite3", "mcap"), help="--bag: output storage (default: the input's)")
    for sensor, flag in (("rgb", "--rgb-topic"), ("depth", "--depth-topic"), ("thermal", "--thermal-topic")):
        g.add_argument(flag, default=DRIVER_TOPICS[sensor], help=f"--bag: {sensor} topic (default %(default)s)")
    g.add_argument("--namespace", default="/",
                   help="--bag: the node's namespace the output topics resolve under (default %(default)s, as"
                   " deploy/ros2 launches it)")
    g.add_argument("--slop", type=positive_float, default=SYNC_SLOP_S,
                   help="--bag: synchroniser window, s (default %(default)s, as the node)")
    g.add_argument("--thermal-timeout", type=positive_float, default=THERMAL_TIMEOUT_S,
                   help="--bag: s without thermal before colour + depth run alone (default %(default)s)")
    g.add_argument("--salvage", action="store_true",
                   help="--bag: a bag damaged at the storage level (truncated, garbled): segment the messages"
                   " before the damage and keep that output (exit status still 1)")
    g.add_argument("--max-damaged", type=positive_int, metavar="N",
                   help="--bag: refuse the bag when more than N messages do not decode (default: no limit)")


def wanted(args: argparse.Namespace) -> bool:
    return args.frames is not None or args.bag is not None


def check_outputs(args: argparse.Namespace) -> None:
    """Before the model loads: the replay's outputs (-o and --video new or writable, their
    parents made where missing, neither inside the input traverse), checked before anything
    is read; then a bag's files, index and topics (a mistyped topic fails here, at once)."""
    from ..files import within
    from ..replay.folder import check_output_dir
    from ..replay.video import check_video_path

    if args.output is None:
        raise InputError("--frames/--bag need -o: the output folder (--frames) or bag (--bag)")
    if args.overlay or args.figure or args.mask or args.registered or args.rgb or args.depth or args.thermal:
        raise InputError("--frames/--bag replay a traverse: --rgb/--depth/--thermal, --registered, --overlay,"
                         " --figure and --mask are for one frame")
    if args.frames is not None:
        check_output_dir(args.output, inputs=[args.frames])
        _check_folder_name(args.output, "output folder", "a PNG per frame and summary.json")
        if not args.overwrite:
            _check_empty(args.output)
        source = args.frames
    else:
        from ..replay.bag import _rosbags
        from ..replay.bagfile import check_output_bag, input_root
        from ..ros.messages import resolve_topic

        _rosbags()  # the extra, before the model loads
        check_output_bag(args.output, args.bag)
        _check_folder_name(args.output, "output bag", "metadata.yaml and its storage file")
        resolve_topic("x", args.namespace)
        if "depth" not in args.modalities:
            raise InputError("--bag needs depth (the node pairs colour with depth): --modalities rgb,depth at least")
        source = input_root(args.bag)
    if args.video is not None:
        if within(args.video, source):
            raise InputError(f"--video {args.video} is inside the input {source}: choose a path outside it")
        if args.bag is not None and within(args.video, args.output):
            raise InputError(f"--video {args.video} is inside the output bag {args.output}: a bag folder holds the"
                             " bag alone; choose a path beside it")
        check_video_path(args.video)
        if os.path.lexists(args.video) and not args.overwrite:
            raise InputError(f"--video {args.video} exists already; give --overwrite to replace it, or name another")
    if args.bag is not None:
        from ..replay.bag import check_bag

        check_bag(args.bag, _topics(args), args.modalities)
    else:
        from ..replay.folder import check_folder

        check_folder(args.frames, args.modalities)


def _file_suffixes() -> frozenset[str]:
    """Suffixes that name a file, never a folder: images, frames, arrays, videos, bag storage."""
    from ..replay.bagfile import STORAGE_SUFFIXES
    from ..replay.folder import FRAME_SUFFIXES
    from ..replay.video import CODECS
    from .common import IMAGE_OUTPUTS

    return frozenset((*IMAGE_OUTPUTS, *FRAME_SUFFIXES, *CODECS, *STORAGE_SUFFIXES, ".npz", ".json", ".yaml"))


def _check_folder_name(out: Path, what: str, holds: str) -> None:
    """Refuse a new folder output named like a file (``-o out/x.png``: a folder x.png)."""
    suffix = out.suffix.lower()
    if suffix in _file_suffixes() and not out.is_dir():
        raise InputError(f"{what} {out} is named like a {suffix} file, but it is written as a folder ({holds});"
                         f" name a folder, e.g. {out.with_suffix('')}")


def _check_empty(out: Path) -> None:
    """Refuse an existing folder that holds anything: its maps and summary.json would be replaced."""
    try:
        names = sorted(os.listdir(out))
    except FileNotFoundError:
        return
    except OSError as exc:
        raise InputError(f"output folder {out} cannot be listed: {exc.strerror or exc}") from None
    if names:
        raise InputError(f"output folder {out} is not empty ({len(names)} entries, e.g. {names[0]}): its maps and"
                         " summary.json would be replaced; give --overwrite to write into it, or name a new folder")


def _topics(args: argparse.Namespace) -> dict[str, str]:
    return {"rgb": args.rgb_topic, "depth": args.depth_topic, "thermal": args.thermal_topic}


def _flag_note(flags: Counter) -> str:
    """" (thermal_absent 2, depth_constant 1)": which flags the flagged frames carry."""
    return f" ({', '.join(f'{k} {n}' for k, n in flags.most_common(4))}{', ...' if len(flags) > 4 else ''})" \
        if flags else ""


def _say(lines: list[str], what: str) -> None:
    for line in lines[:MAX_LINES]:
        print(f"omniunet-segment: {what}{line}", file=sys.stderr)
    if len(lines) > MAX_LINES:
        print(f"omniunet-segment: ... and {len(lines) - MAX_LINES} more (see the summary)", file=sys.stderr)


def run(args: argparse.Namespace, seg, progress) -> int:
    """The replay itself; prints its summary line and where everything went."""
    from ..replay.video import VideoSink, figure_writer

    sink = VideoSink(args.video, args.fps) if args.video else None
    on_frame = figure_writer(seg, sink) if sink else None

    def warn(line: str) -> None:
        print(f"omniunet-segment: warning: {line}", file=sys.stderr)

    rc = 0
    done = False
    try:
        if args.frames is not None:
            from ..replay.folder import replay_folder

            s = replay_folder(seg, args.frames, args.output, figures=args.figures, modalities=args.modalities,
                              on_frame=on_frame, progress=progress, stamp=seg.info.untrained, warn=warn)
            flags = Counter(k for r in s["per_frame"] for k in r.get("flags", {}))
            print(f"replayed {s['frames']} frames of {args.frames} ({s['layout']} layout): segmented {s['segmented']},"
                  f" flagged {s['flagged']}{_flag_note(flags)}, skipped {s['skipped']}"
                  + (f"; mean {s['mean_total_ms']:.1f} ms" if s["mean_total_ms"] is not None else "")
                  + f"; maps and summary.json in {args.output}")
            _say([f"{r['id']} skipped: {r['error']}" for r in s["per_frame"] if "error" in r], "frame ")
            if s["segmented"] == 0:  # nothing usable: a wrong folder, dtype or model size, not a run
                print(f"omniunet-segment: no frame of {args.frames} could be segmented ({s['skipped']} skipped,"
                      " reasons above)", file=sys.stderr)
                rc = 1
        else:
            from ..replay.bag import replay_bag

            s = replay_bag(seg, args.bag, args.output, topics=_topics(args), modalities=args.modalities,
                           storage=args.storage, namespace=args.namespace, slop_s=args.slop,
                           thermal_timeout_s=args.thermal_timeout, salvage=args.salvage,
                           max_damaged=args.max_damaged, on_frame=on_frame, progress=progress, warn=warn)
            print(f"replayed {args.bag} -> {args.output}: {s.line()}")
            _say([f"at {stamp:.3f} s failed: {reason}" for stamp, reason in s.failed], "frame ")
            _say([f"{topic} at bag time {t} ns skipped: {reason}" for topic, t, reason in s.damaged], "message on ")
            if s.segmented == 0 and s.complete:
                print(f"omniunet-segment: no set of {args.bag} could be segmented ({len(s.failed)} failed,"
                      f" {s.synchronised} synchronised)", file=sys.stderr)
                rc = 1
            if not s.complete:
                print(f"omniunet-segment: bag {args.bag} is damaged ({s.storage_error}); {args.output} holds the"
                      f" {s.segmented} sets segmented before the damage", file=sys.stderr)
                rc = 1
        done = True
    finally:
        if sink is not None:
            sink.close() if done else sink.discard()
    if sink is not None:
        print(f"wrote {args.video} ({sink.frames} frames at {args.fps:g} fps)")
    if seg.info.untrained:
        print("NOTE: the model is UNTRAINED (random weights): every map above is meaningless")
    return rc
