"""``omniunet-fleet``: a campaign relabelled, or its labelled sets scored, on Ray. Thin over
:mod:`omniunet_edge.fleet` (the fleet extra: ``pip install '.[fleet]'``).

``omniunet-fleet relabel INPUT... -o OUT --model M.onnx``: every bag and frame folder named
(:mod:`omniunet_edge.fleet.inputs`) relabelled as ``omniunet-segment --bag/--frames`` would,
each under ``OUT/<name>/``, with ``OUT/campaign.json`` and ``OUT/campaign.png``. A re-run
skips the inputs already complete for this model. ``omniunet-fleet eval --model M --data
DIR...``: the paper's metrics per set and pooled.

Without ``--address`` a local Ray instance is started (loopback only, token authentication
on) and stopped at the end; ``--address auto`` or ``ray://HOST:PORT`` joins a running
cluster, where every node sees INPUT, OUT and the model at the same paths.

Exit status: 0 every input ok; 1 any input failed, damaged, empty or incomplete, or a
refusal before the run (one line on stderr); 2 a usage error; 130 interrupted (Ctrl-C;
143 SIGTERM): the workers are stopped, no half-written output is left, the local instance
is shut down.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from ..errors import OmniUnetError, one_line
from .common import add_calibration, add_device, entry, positive_float, positive_int, setup_logging

PROG = "omniunet-fleet"


def _cluster_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("where it runs")
    g.add_argument("--address", metavar="ADDR",
                   help="join a running Ray cluster: auto (the one on this machine) or ray://HOST:PORT; default: start"
                   " a local instance on this machine (loopback only) and stop it at the end")
    g.add_argument("--workers", type=positive_int, metavar="N",
                   help="workers (Ray actors), each with its own warm Segmenter (default: this machine's cores, or"
                   " the cluster's, over --cpus-per-worker)")
    g.add_argument("--cpus-per-worker", type=positive_int, default=1, metavar="C",
                   help="CPUs each worker reserves and its model's threads (default %(default)s)")
    g.add_argument("--gpus-per-worker", type=positive_float, metavar="G",
                   help="GPUs each worker reserves (Ray hides GPUs from a worker that reserves none)")
    add_device(g)
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    from .replay import modalities_arg

    p = argparse.ArgumentParser(prog=PROG, description="Relabel a campaign's traverses, or score labelled sets, with"
                                " an exported OmniUnet on a Ray cluster (a local one by default).")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("relabel", help="relabel bags and frame folders into OUT/<name>/ (as omniunet-segment)",
                       description="Each INPUT: a bag (folder or .mcap/.db3 file), a frame folder, a folder of them,"
                       " or a list file (one path a line).")
    r.add_argument("inputs", nargs="+", type=Path, metavar="INPUT")
    r.add_argument("-o", "--output", type=Path, required=True, metavar="OUT",
                   help="campaign folder: OUT/<name>/ per input, campaign.json, campaign.png")
    r.add_argument("--model", type=Path, required=True, help="exported .onnx")
    add_calibration(r)
    r.add_argument("--modalities", type=modalities_arg, default=("rgb", "depth", "thermal"), metavar="LIST",
                   help="sensors to use, as omniunet-segment (default rgb,depth,thermal)")
    r.add_argument("--figures", action="store_true", help="frame folders: also <id>_figure.png, as omniunet-segment")
    r.add_argument("--video", action="store_true",
                   help="each input's side-by-side figures as OUT/<name>.mp4, as omniunet-segment --video")
    r.add_argument("--fps", type=positive_float, default=10.0, help="--video frame rate (default %(default)s)")
    r.add_argument("--salvage", action="store_true",
                   help="bags damaged at the storage level: keep the sets before the damage (status incomplete)")
    r.add_argument("--max-damaged", type=positive_int, metavar="N",
                   help="refuse a bag with more than N messages that do not decode")
    _cluster_args(r)
    e = sub.add_parser("eval", help="the paper's metrics on several labelled sets, per set and pooled")
    e.add_argument("--model", type=Path, required=True, help="exported .onnx")
    e.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR",
                   help="labelled sets in the BASEPROD layout (as omniunet-eval --data)")
    e.add_argument("--modalities", type=modalities_arg, default=("rgb", "depth", "thermal"), metavar="LIST",
                   help="sensors to feed (default rgb,depth,thermal)")
    e.add_argument("--split", type=Path, help="file of image ids, one a line, for every set")
    e.add_argument("--limit", type=positive_int, metavar="N", help="the first N images of each set")
    e.add_argument("--json", type=Path, help="write every figure, per set and pooled, here (.json)")
    _cluster_args(e)
    return p


def _settings(args: argparse.Namespace) -> dict:
    return {"device": args.device, "backend": args.backend, "threads": args.cpus_per_worker,
            "calibration": str(args.calibration) if getattr(args, "calibration", None) else None}


def _check_model(model: Path) -> None:
    """The model is an OmniUnet export, read from its metadata, before Ray starts."""
    from ..contract import ModelInfo
    from ..engines import read_metadata
    from ..errors import ModelError
    from ..files import entry_problem

    problem = entry_problem(model)
    if problem is not None:
        raise ModelError(f"model {model} {problem}")
    ModelInfo.from_metadata(read_metadata(model))


def _start(args: argparse.Namespace):
    """(cluster, pool): Ray connected and the workers loaded."""
    from ..fleet.cluster import connect
    from ..fleet.pool import Pool

    cpw = args.cpus_per_worker
    workers = args.workers
    if args.address is None:
        workers = workers or max(1, (os.cpu_count() or 1) // cpw)
        cluster = connect(None, num_cpus=max(os.cpu_count() or 1, workers * cpw))
    else:
        cluster = connect(args.address)
        workers = workers or max(1, int(cluster.cpus // cpw))
    try:
        pool = Pool(args.model, _settings(args), workers, cpus_per_worker=cpw, gpus_per_worker=args.gpus_per_worker or 0)
    except BaseException:
        cluster.shutdown()
        raise
    return cluster, pool


def _cluster_info(cluster, args) -> dict:
    return {"address": cluster.address, "embedded": cluster.embedded, "start_s": round(cluster.start_s, 3),
            "cpus": cluster.cpus, "cpus_per_worker": args.cpus_per_worker}


def relabel_main(args: argparse.Namespace) -> int:
    from ..fleet.campaign import check_out, relabel
    from ..fleet.inputs import expand

    inputs, notes = expand(args.inputs, exclude=[args.output])
    check_out(args.output, inputs)
    _check_model(args.model)
    if any(i.kind == "bag" for i in inputs):
        from ..replay.bag import _rosbags

        _rosbags()  # the replay extra, before Ray starts
    for n in notes:
        print(f"{PROG}: note: {n}", file=sys.stderr)
    options = {"modalities": list(args.modalities), "figures": args.figures, "salvage": args.salvage,
               "max_damaged": args.max_damaged, **({"video": True, "fps": args.fps} if args.video else {})}
    cluster, pool = _start(args)
    try:
        s = relabel(inputs, args.output, args.model, pool, options=options, notes=notes,
                    progress=not args.no_progress, cluster=_cluster_info(cluster, args))
    finally:
        pool.close()
        cluster.shutdown()
    for r in s["inputs"]:
        if r["status"] != "ok":
            print(f"{PROG}: {r['name']} ({r['input']}): {r['status']}" + (f": {r['error']}" if r.get("error") else ""),
                  file=sys.stderr)
    t = s["totals"]
    status = ", ".join(f"{k} {v}" for k, v in sorted(s["status"].items()))
    rate = f"; {t['frames_per_s']:.1f} frames/s" if t["frames_per_s"] else ""
    print(f"relabelled {t['inputs']} inputs ({status}; {t['reused']} already complete): {t['segmented']} frames"
          f" segmented in {s['wall_s']:.1f} s on {len(pool.identities)} workers{rate}; outputs, campaign.json and"
          f" campaign.png in {args.output}")
    if any(i.get("untrained") for i in s["ray"]["workers"]):
        print("NOTE: the model is UNTRAINED (random weights): every map above is meaningless")
    return s["exit_status"]


def eval_main(args: argparse.Namespace) -> int:
    import json

    from ..eval.report import format_report
    from ..files import write_atomic
    from ..fleet.evalsets import evaluate_sets, pool_evaluations
    from .common import check_output

    if args.json is not None:
        check_output(args.json, (".json",), "--json")
    for d in args.data:
        if not d.is_dir():
            raise OmniUnetError(f"--data {d} is not a folder")
    _check_model(args.model)
    cluster, pool = _start(args)
    try:
        evs, failed = evaluate_sets(args.data, pool, modalities=args.modalities, split=args.split, limit=args.limit,
                                    progress=not args.no_progress)
    finally:
        pool.close()
        cluster.shutdown()
    for name, why in failed.items():
        print(f"{PROG}: set {name}: {why}", file=sys.stderr)
    if not evs:
        return 1
    pooled = pool_evaluations(evs)
    for name, ev in evs.items():
        r = ev.reading("void_excluded")
        print(f"{name}: {len(ev.ids)} images; mean IoU {100 * (r['mean_iou'] or 0):.2f}%, mean PA"
              f" {100 * (r['mean_pa'] or 0):.2f}%, total PA {100 * (r['total_pa'] or 0):.2f}% (void excluded)")
    print(f"\npooled over {len(evs)} sets:\n{format_report(pooled)}")
    if args.json is not None:
        from ..fleet.inputs import name_inputs

        paths = {i.name: str(i.path) for i in name_inputs([(d, "frames") for d in args.data])}
        doc = {"model": str(args.model), "sets": {n: {"data": paths[n], **ev.to_dict()} for n, ev in evs.items()},
               "failed": failed, "pooled": pooled.to_dict()}
        write_atomic(args.json, json.dumps(doc, indent=2) + "\n")
        print(f"\nJSON: {args.json}")
    return 1 if failed else 0


@entry(PROG)
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(logging.WARNING)
    try:
        import omniunet_edge.fleet  # noqa: F401  (one line where Ray is not installed)

        return relabel_main(args) if args.command == "relabel" else eval_main(args)
    except (OmniUnetError, OSError) as exc:  # OSError: a write below the library's own checks
        print(f"{PROG}: {one_line(str(exc), 4000)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
