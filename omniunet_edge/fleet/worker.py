"""One worker of a campaign: a Ray actor (its class made remote in :mod:`.pool`) that loads
its :class:`~omniunet_edge.Segmenter` once, on its own host with ``device`` (default auto:
what that host has), and keeps it warm across the inputs it is given, one per task.

A task relabels one input with the library functions ``omniunet-segment`` calls
(:func:`~omniunet_edge.replay.folder.replay_folder`, :func:`~omniunet_edge.replay.bag.replay_bag`),
so its outputs are exactly the one-machine replay's, written under a name of its own below
``OUT/.fleet/partial/`` (the driver renames them into place: :mod:`.campaign`); or scores one
labelled set (:func:`~omniunet_edge.eval.metrics.evaluate`). What the replay refuses (a
damaged bag, a folder in no layout) is the input's record, never the worker's end.

The worker tells the progress sink (:mod:`.progress`) where it is: an input begun (with its
pid, so a test can kill it), its frame count, each frame done. The first frame of each input
is acknowledged by the driver before the worker goes on, so the driver knows of every input
in progress, and so of what a worker that dies had begun.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..contract import sha256_file
from ..errors import OmniUnetError, one_line

#: OUT/.fleet/: the campaign's own files (records, work in progress, its lock).
FLEET_DIR = ".fleet"
PARTIAL_DIR = "partial"
#: Warning lines of one input kept in its record.
MAX_WARNINGS = 20
#: Phrases of a bag refusal that mean the recording itself is damaged (bag.py's wording).
DAMAGE_PHRASES = ("is damaged", "cannot read bag", "could not be read again", "do not decode")


def make_segmenter(model: str | Path, settings: dict):
    """The Segmenter ``omniunet-segment`` builds for a replay: ``settings`` device, backend,
    threads, depth_scale and calibration (a path; default the built-in rig of the model's
    size), flushing denormals (a worker is its own process)."""
    from ..calibration import Calibration
    from ..sample import rig_for_model
    from ..segmenter import Segmenter
    from ..session import OWN_PROCESS_FLUSH_DENORMALS

    cal = settings.get("calibration")
    calibration = Calibration.load(cal) if cal else rig_for_model(model)
    kwargs = {k: settings[k] for k in ("device", "backend", "threads", "depth_scale") if settings.get(k) is not None}
    return Segmenter(model, calibration=calibration, flush_denormals=OWN_PROCESS_FLUSH_DENORMALS, **kwargs)


class Worker:
    """A campaign worker (made a Ray actor by :mod:`.pool`): one Segmenter, many inputs."""

    def __init__(self, model: str, settings: dict) -> None:
        started = time.perf_counter()
        self.seg = make_segmenter(model, settings)
        self.load_s = time.perf_counter() - started
        self.model_sha256 = sha256_file(model)

    def identity(self) -> dict:
        """Where this worker runs and what it loaded."""
        return {"pid": os.getpid(), "host": socket.gethostname(), "providers": self.seg.providers,
                "load_s": round(self.load_s, 3), "model_sha256": self.model_sha256,
                "untrained": self.seg.info.untrained,
                "classes": [{"index": c.index, "name": c.name, "color": list(c.color)} for c in self.seg.info.classes]}

    def _tell(self, sink, event: dict, wait: bool = False) -> None:
        if sink is None:
            return
        ref = sink.report.remote({**event, "pid": os.getpid(), "host": socket.gethostname()}, wait)
        if wait:
            import ray

            ray.get(ref)

    def _progress(self, sink, name: str):
        """A ``progress`` for the replays: the frame count, then each frame done (the
        first acknowledged by the driver)."""

        def wrap(items: Iterable):
            items = list(items)
            self._tell(sink, {"event": "total", "name": name, "frames": len(items)})
            for k, item in enumerate(items):
                if k:
                    self._tell(sink, {"event": "frame", "name": name, "done": k}, wait=k == 1)
                yield item
            if items:
                self._tell(sink, {"event": "frame", "name": name, "done": len(items)}, wait=len(items) == 1)

        return wrap

    def relabel(self, job: dict, sink=None) -> dict:
        """Relabel one input into ``OUT/.fleet/partial/<token>/<name>``; its record."""
        from ..replay.bag import replay_bag
        from ..replay.folder import replay_folder
        from ..replay.video import VideoSink, figure_writer

        name, kind, path, opts = job["name"], job["kind"], Path(job["path"]), job["options"]
        self._tell(sink, {"event": "start", "name": name})
        work = Path(job["out"]) / FLEET_DIR / PARTIAL_DIR / uuid.uuid4().hex
        work.mkdir(parents=True)
        target = work / name
        warnings: list[str] = []
        n_classes = len(self.seg.info.classes)
        pixels = np.zeros(n_classes, np.int64)

        video = VideoSink(work / f"{name}.mp4", opts.get("fps", 10.0)) if opts.get("video") else None
        write_figure = figure_writer(self.seg, video) if video is not None else None

        def on_frame(result, frames, registered) -> None:
            pixels[:] += np.bincount(result.labels.reshape(-1), minlength=n_classes)[:n_classes]
            if write_figure is not None:
                write_figure(result, frames, registered)

        record = {"name": name, "kind": kind, "input": os.path.realpath(path), "given": str(path),
                  "model_sha256": self.model_sha256, "options": opts, "pid": os.getpid(),
                  "host": socket.gethostname()}
        started = time.perf_counter()
        try:
            if kind == "frames":
                s = replay_folder(self.seg, path, target, figures=opts.get("figures", False),
                                  modalities=opts["modalities"], on_frame=on_frame,
                                  progress=self._progress(sink, name), stamp=self.seg.info.untrained,
                                  warn=warnings.append)
                counts = {k: s[k] for k in ("frames", "segmented", "flagged", "skipped", "not_reached")}
                mean_ms = s["mean_total_ms"]
                status = "ok" if s["segmented"] else "empty"
                extra = {"layout": s["layout"], "missing": {m: len(v) for m, v in s["missing"].items()}}
            else:
                s = replay_bag(self.seg, path, target, topics=opts.get("topics"), modalities=opts["modalities"],
                               storage=opts.get("storage"), namespace=opts.get("namespace", "/"),
                               salvage=opts.get("salvage", False), max_damaged=opts.get("max_damaged"),
                               on_frame=on_frame, progress=self._progress(sink, name), warn=warnings.append,
                               **{k: opts[k] for k in ("slop_s", "thermal_timeout_s") if opts.get(k) is not None})
                d = s.to_dict()
                counts = {"read": sum(d["read"].values()), "synchronised": d["synchronised"],
                          **{k: d[k] for k in ("segmented", "flagged", "failed", "dropped", "damaged")}}
                mean_ms = d["mean_latency_ms"]
                status = "incomplete" if not s.complete else ("ok" if s.segmented else "empty")
                extra = {"summary": d}
        except OmniUnetError as exc:
            if video is not None:
                video.discard()
            shutil.rmtree(work, ignore_errors=True)
            why = str(exc)
            damaged = kind == "bag" and any(p in why for p in DAMAGE_PHRASES)
            return {**record, "status": "damaged" if damaged else "failed", "error": one_line(why, 2000),
                    "warnings": warnings[:MAX_WARNINGS], "wall_s": round(time.perf_counter() - started, 3)}
        wall = time.perf_counter() - started
        if video is not None:
            video.close()
            if video.frames:
                record["video_partial"] = str(video.path)
        classes = [c.name for c in self.seg.info.classes]
        total = int(pixels.sum())
        return {**record, "status": status, "counts": counts, **extra,
                "class_pixels": {c: int(n) for c, n in zip(classes, pixels)},
                "class_fractions": {c: round(int(n) / total, 4) if total else 0.0 for c, n in zip(classes, pixels)},
                "timings": {"wall_s": round(wall, 3), "mean_frame_ms": None if mean_ms is None else round(mean_ms, 3),
                            "frames_per_s": round(counts["segmented"] / wall, 3) if wall > 0 else None},
                "warnings": warnings[:MAX_WARNINGS], "partial": str(target)}

    def evaluate(self, job: dict, sink=None) -> dict:
        """Score one labelled set: {"name", "evaluation"} or {"name", "error"}."""
        from ..eval.metrics import evaluate

        name = job["name"]
        self._tell(sink, {"event": "start", "name": name})
        started = time.perf_counter()
        try:
            ev = evaluate(self.seg, Path(job["data"]), split=Path(job["split"]) if job.get("split") else None,
                          modalities=job["modalities"], limit=job.get("limit"), progress=self._progress(sink, name))
        except OmniUnetError as exc:
            return {"name": name, "status": "failed", "error": one_line(str(exc), 2000)}
        return {"name": name, "status": "ok", "evaluation": ev, "wall_s": round(time.perf_counter() - started, 3),
                "pid": os.getpid(), "host": socket.gethostname()}
