"""A campaign relabelled: every input through the workers, each output renamed into place
when complete, a record per input, ``OUT/campaign.json`` and ``OUT/campaign.png``.

Layout of OUT::

    OUT/<name>/              what the one-machine replay writes (maps + summary.json; a bag)
    OUT/campaign.json        per input: status, counts, class areas, timings; totals
    OUT/campaign.png         class areas and status per input (:mod:`.plot`)
    OUT/.fleet/inputs/<name>.json   the record of each input whose output is complete
    OUT/.fleet/partial/      work in progress (removed at the end, and at the start)
    OUT/.fleet/lock          held while a campaign runs on OUT (a second is refused)

Nothing lost, nothing twice: a worker writes under ``.fleet/partial/<token>/<name>``; the
driver alone moves it to ``OUT/<name>`` (an earlier output of that name moved aside first,
then removed) and only then writes the record. A re-run skips an input whose record names
the same resolved input, kind, options and model sha256 and whose output is there; every
other input is run again (an output without its record is a partial one: a run stopped
between the two renames). A worker that dies mid-input costs a retry (:mod:`.pool`); its
partial folder is never moved. An input the replay refuses (a damaged bag) is recorded in
the campaign as ``damaged``/``failed`` with its reason, an earlier output of its name is
removed, and the campaign goes on. On Ctrl-C (or SIGTERM) the workers are killed and waited
for, the partial folders removed, ``campaign.json`` written with ``"complete": false``
(the inputs committed so far are whole), and the interruption raised on.

Statuses: ``ok``; ``empty`` (nothing could be segmented); ``incomplete`` (a damaged bag
salvaged); ``damaged`` (a bag the replay refused as damaged: nothing written); ``failed``
(any other refusal, or a worker that died on every attempt). Anything but ``ok`` makes the
exit status 1 (:data:`GOOD`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import shutil
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

from ..contract import sha256_file
from ..errors import InputError
from ..files import FileRefused, read_regular, write_atomic
from .inputs import Input
from .pool import Pool
from .progress import Bar
from .worker import FLEET_DIR, PARTIAL_DIR

CAMPAIGN_JSON = "campaign.json"
CAMPAIGN_PNG = "campaign.png"
RECORDS_DIR = "inputs"
LOCK_FILE = "lock"
#: Statuses that leave the exit status 0.
GOOD = ("ok",)
#: The largest record read back on a re-run.
RECORD_CAP = 16 << 20
#: Counts summed into the campaign's totals (whichever an input's kind has).
COUNT_KEYS = ("frames", "read", "synchronised", "segmented", "flagged", "skipped", "not_reached", "failed",
              "dropped", "damaged")


class Campaign:
    """The state of one run on OUT: the lock, the records, the commit of each output."""

    def __init__(self, out: Path, model: Path, options: dict) -> None:
        self.out, self.model, self.options = Path(out), Path(model), options
        self.fleet = self.out / FLEET_DIR
        self.records = self.fleet / RECORDS_DIR
        self.partial = self.fleet / PARTIAL_DIR
        self.model_sha256 = sha256_file(model)
        self._lock_fd: int | None = None

    def __enter__(self) -> Campaign:
        self.records.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.fleet / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"another omniunet-fleet campaign is writing {self.out} (it holds"
                             f" {self.fleet / LOCK_FILE}): wait for it, or choose another -o") from None
        self._lock_fd = fd
        shutil.rmtree(self.partial, ignore_errors=True)  # what a killed earlier run left
        return self

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def record_path(self, name: str) -> Path:
        return self.records / f"{name}.json"

    def reusable(self, item: Input) -> dict | None:
        """The record of an earlier run that completed ``item`` as this run would, if its
        output is there; else None (and it is run)."""
        try:
            rec = json.loads(read_regular(self.record_path(item.name), RECORD_CAP))
        except (FileRefused, ValueError):
            return None
        same = (isinstance(rec, dict) and rec.get("input") == item.source and rec.get("kind") == item.kind
                and rec.get("model_sha256") == self.model_sha256 and rec.get("options") == self.options)
        video = not self.options.get("video") or (self.out / f"{item.name}.mp4").is_file()
        return rec if same and video and (self.out / item.name).is_dir() else None

    def commit(self, result: dict) -> dict:
        """Move a finished input's output into place, then write its record; a refused
        input's earlier output (not this run's) is removed with its record."""
        name = result["name"]
        target = self.out / name
        self.record_path(name).unlink(missing_ok=True)
        partial = result.pop("partial", None)
        video = result.pop("video_partial", None)
        _remove(self.out / f"{name}.mp4", self.fleet)
        if partial is None:
            _remove(target, self.fleet)
            return result
        _remove(target, self.fleet)
        if video is not None:  # before the output folder: the record, written last, marks both complete
            os.rename(video, self.out / f"{name}.mp4")
            result = {**result, "video": str(self.out / f"{name}.mp4")}
        os.rename(partial, target)
        shutil.rmtree(Path(partial).parent, ignore_errors=True)
        result = {**result, "committed": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")}
        write_atomic(self.record_path(name), json.dumps(result, indent=2) + "\n")
        return result


def _remove(target: Path, fleet: Path) -> None:
    """Remove an output folder or file (an input's video): renamed aside first (one step),
    then deleted."""
    if not os.path.lexists(target):
        return
    aside = fleet / f"{PARTIAL_DIR}" / f"old-{uuid.uuid4().hex}"
    aside.parent.mkdir(parents=True, exist_ok=True)
    os.rename(target, aside)
    if aside.is_dir() and not aside.is_symlink():
        shutil.rmtree(aside, ignore_errors=True)
    else:
        aside.unlink(missing_ok=True)


def relabel(inputs: Sequence[Input], out: str | Path, model: str | Path, pool: Pool, *, options: dict,
            notes: Sequence[str] = (), progress: bool = False, on_event: Callable[[dict], None] | None = None,
            cluster: dict | None = None) -> dict:
    """Relabel ``inputs`` into ``out`` with ``pool``'s workers; the campaign summary (also
    written to ``out/campaign.json``, with ``out/campaign.png``).

    ``options``: the replay's settings (modalities, figures, salvage, max_damaged, topics,
    namespace, storage, slop_s, thermal_timeout_s), the same for every input, part of what a
    re-run matches. ``on_event``: called in the driver with each worker event (:mod:`.progress`).

    Raises:
        InputError: another campaign holds OUT.
        FleetError: the workers could not be kept alive.
        KeyboardInterrupt: interrupted (after the clean-up above).
    """
    out, model = Path(out), Path(model)
    started, t0 = dt.datetime.now(dt.timezone.utc), time.perf_counter()
    with Campaign(out, model, options) as camp:
        records: dict[str, dict] = {}
        attempts: dict[str, list[str]] = {}
        jobs = []
        for item in inputs:
            rec = camp.reusable(item)
            if rec is not None:
                records[item.name] = {**rec, "reused": True}
            else:
                jobs.append({"name": item.name, "kind": item.kind, "path": str(item.path), "out": str(out),
                             "options": options})
        bar = Bar(len(inputs), progress)
        for _ in records:
            bar.input_done()

        def event(ev: dict) -> None:
            if ev["event"] == "start":
                attempts.setdefault(ev["name"], []).append(f"{ev['host']}:{ev['pid']}")
            bar.event(ev)
            if on_event is not None:
                on_event(ev)

        def done(job: dict, result: dict) -> None:
            merged = {"name": job["name"], "kind": job["kind"], "options": job["options"], **result,
                      "attempts": max(1, len(attempts.get(job["name"], []))),
                      "workers": attempts.get(job["name"], []), "reused": False}
            records[job["name"]] = camp.commit(merged)
            bar.input_done()

        complete = False
        try:
            pool.run(jobs, "relabel", on_result=done, on_event=event)
            complete = True
        except BaseException:
            pool.close(wait=True)
            raise
        finally:
            bar.close()
            summary = campaign_summary(inputs, records, camp, started, time.perf_counter() - t0, complete,
                                       notes, cluster, pool)
            with contextlib.suppress(FileRefused, OSError):
                write_atomic(out / CAMPAIGN_JSON, json.dumps(summary, indent=2) + "\n")
            if complete:
                from .plot import write_plot

                summary["plot"] = write_plot(summary, out / CAMPAIGN_PNG, pool.identities[0]["classes"])
                write_atomic(out / CAMPAIGN_JSON, json.dumps(summary, indent=2) + "\n")
    return summary


def campaign_summary(inputs: Sequence[Input], records: dict[str, dict], camp: Campaign, started, wall_s: float,
                     complete: bool, notes: Sequence[str], cluster: dict | None, pool: Pool) -> dict:
    """``campaign.json``: the run, each input's record (in input order), the totals."""
    rows = []
    for item in inputs:
        rec = records.get(item.name)
        if rec is None:
            rows.append({"name": item.name, "kind": item.kind, "input": item.source, "status": "not_reached"})
            continue
        rec = {k: v for k, v in rec.items() if k not in ("options", "given")}
        rows.append({"name": item.name, "kind": item.kind, "input": item.source, **rec})
    status: dict[str, int] = {}
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
    counts = {k: sum(r.get("counts", {}).get(k, 0) for r in rows) for k in COUNT_KEYS}
    pixels: dict[str, int] = {}
    for r in rows:
        for c, n in r.get("class_pixels", {}).items():
            pixels[c] = pixels.get(c, 0) + n
    total_px = sum(pixels.values())
    run = [r for r in rows if not r.get("reused") and r.get("timings")]
    worker_s = sum(r["timings"]["wall_s"] for r in run)
    frames_run = sum(r["counts"]["segmented"] for r in run)
    return {
        "complete": complete,
        "started": started.isoformat(timespec="seconds"),
        "wall_s": round(wall_s, 3),
        "model": str(camp.model),
        "model_sha256": camp.model_sha256,
        "options": camp.options,
        "ray": {**(cluster or {}), "workers": [{k: v for k, v in i.items() if k != "classes"} for i in pool.identities],
                "workers_replaced": pool.replaced},
        "status": status,
        "exit_status": 0 if complete and all(r["status"] in GOOD for r in rows) else 1,
        "totals": {
            "inputs": len(rows), "reused": sum(bool(r.get("reused")) for r in rows), **counts,
            "class_pixels": pixels,
            "class_fractions": {c: round(n / total_px, 4) if total_px else 0.0 for c, n in pixels.items()},
            "worker_s": round(worker_s, 3),
            "s_per_frame": round(worker_s / frames_run, 5) if frames_run else None,
            "frames_per_s": round(frames_run / wall_s, 3) if wall_s > 0 and frames_run else None,
        },
        "notes": list(notes),
        "inputs": rows,
    }


def check_out(out: Path, inputs: Sequence[Input]) -> None:
    """Refuse OUT before anything runs: not a folder, inside an input (a frame folder, a
    bag's folder), or not writable (:func:`~omniunet_edge.replay.folder.check_output_dir`)."""
    from ..replay.bagfile import input_root
    from ..replay.folder import check_output_dir

    check_output_dir(out, inputs=[i.path if i.kind == "frames" else input_root(i.path) for i in inputs])


