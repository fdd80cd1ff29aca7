"""``omniunet-segment --frames DIR`` / ``--bag IN_BAG``: a recorded traverse through the
Segmenter (:mod:`omniunet_edge.replay`), with a progress bar and a summary at the end. Part
of ``omniunet-segment``; its output checks run before the model loads."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputError
from ..ros.messages import DRIVER_TOPICS, SYNC_SLOP_S, THERMAL_TIMEOUT_S
from .common import positive_float


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("replay a traverse (instead of one frame; -o is then a folder or a bag)")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--frames", type=Path, metavar="DIR",
                     help="a folder of frames: the BASEPROD layout (imgs/, depths/, thermals/) or raw rgb/, depth/,"
                     " thermal/ paired by file name; -o OUT_DIR gets a PNG per frame and summary.json")
    src.add_argument("--bag", type=Path, metavar="IN_BAG",
                     help="a ROS 2 bag (sqlite3 or MCAP); -o OUT_BAG gets the node's output topics")
    g.add_argument("--figures", action="store_true", help="--frames: also write <id>_figure.png side by side")
    g.add_argument("--video", type=Path, metavar="OUT.mp4", help="the side-by-side figures as a video (.mp4, .avi)")
    g.add_argument("--fps", type=positive_float, default=10.0, help="--video frame rate (default %(default)s)")
    g.add_argument("--storage", choices=("sqlite3", "mcap"), help="--bag: output storage (default: the input's)")
    for sensor, flag in (("rgb", "--rgb-topic"), ("depth", "--depth-topic"), ("thermal", "--thermal-topic")):
        g.add_argument(flag, default=DRIVER_TOPICS[sensor], help=f"--bag: {sensor} topic (default %(default)s)")
    g.add_argument("--slop", type=positive_float, default=SYNC_SLOP_S,
                   help="--bag: synchroniser window, s (default %(default)s, as the node)")
    g.add_argument("--thermal-timeout", type=positive_float, default=THERMAL_TIMEOUT_S,
                   help="--bag: s without thermal before colour + depth run alone (default %(default)s)")


def wanted(args: argparse.Namespace) -> bool:
    return args.frames is not None or args.bag is not None


def check_outputs(args: argparse.Namespace) -> None:
    """The replay's outputs, before anything slow."""
    from ..replay.folder import check_output_dir
    from ..replay.video import check_video_path

    if args.output is None:
        raise InputError("--frames/--bag need -o: the output folder (--frames) or bag (--bag)")
    if args.overlay or args.figure or args.mask or args.registered or args.rgb or args.depth or args.thermal:
        raise InputError("--frames/--bag replay a traverse: --rgb/--depth/--thermal, --registered, --overlay,"
                         " --figure and --mask are for one frame")
    if args.frames is not None:
        check_output_dir(args.output)
    else:
        from ..replay.bag import _rosbags, check_output_bag

        _rosbags()  # the extra, before the model loads
        check_output_bag(args.output)
    if args.video is not None:
        check_video_path(args.video)


def run(args: argparse.Namespace, seg, progress) -> int:
    """The replay itself; prints its summary line and where everything went."""
    from ..replay.video import VideoSink, figure_writer

    sink = VideoSink(args.video, args.fps) if args.video else None
    on_frame = figure_writer(seg, sink) if sink else None
    try:
        if args.frames is not None:
            from ..replay.folder import replay_folder

            s = replay_folder(seg, args.frames, args.output, figures=args.figures, on_frame=on_frame,
                              progress=progress, stamp=seg.info.untrained)
            print(f"replayed {s['frames']} frames of {args.frames} ({s['layout']} layout): segmented {s['segmented']},"
                  f" flagged {s['flagged']}, skipped {s['skipped']}"
                  + (f"; mean {s['mean_total_ms']:.1f} ms" if s["mean_total_ms"] is not None else "")
                  + f"; maps and summary.json in {args.output}")
            for r in s["per_frame"]:
                if "error" in r:
                    print(f"omniunet-segment: frame {r['id']} skipped: {r['error']}", file=sys.stderr)
        else:
            from ..replay.bag import replay_bag

            topics = {"rgb": args.rgb_topic, "depth": args.depth_topic, "thermal": args.thermal_topic}
            s = replay_bag(seg, args.bag, args.output, topics=topics, storage=args.storage, slop_s=args.slop,
                           thermal_timeout_s=args.thermal_timeout, on_frame=on_frame, progress=progress)
            print(f"replayed {args.bag} -> {args.output}: {s.line()}")
            for stamp, reason in s.failed:
                print(f"omniunet-segment: frame at {stamp:.3f} s failed: {reason}", file=sys.stderr)
    finally:
        if sink is not None:
            sink.close()
    if sink is not None:
        print(f"wrote {args.video} ({sink.frames} frames at {args.fps:g} fps)")
    if seg.info.untrained:
        print("NOTE: the model is UNTRAINED (random weights): every map above is meaningless")
    return 0
