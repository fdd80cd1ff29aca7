"""Replay a folder of recorded frames: a terrain map per frame and one summary.

Two layouts, told apart by their folders:

* the labelled BASEPROD layout, frames already registered and cropped:
  ``imgs/<id>.png``, ``depths/<id>d.csv``, ``thermals/<id>t.csv`` (and ``masks/``);
* raw frames, as the cameras give them: ``rgb/<id>.<ext>``, ``depth/<id>.<ext>``,
  ``thermal/<id>.<ext>`` (PNG/JPG, CSV or NPY; 16-bit PNG depth is scaled by the
  Segmenter's ``depth_scale``), paired by ``<id>``; registered with the Segmenter's rig.

Frames are taken in sorted id order. A sensor asked for (``modalities``, default all three)
that no frame has is an error before anything runs; a depth or thermal file missing for some
frames runs those without it (flagged, listed, warned once). A frame that cannot be read or
is refused is reported in the summary and skipped; it never ends the run. An entry that is
no regular file (a FIFO, a dangling link, a symbolic link loop) is read, and so refused with
that reason, never taken for a missing file; files that pair with no frame are named. The
output must lie outside the input, and is written atomically (no partial ``summary.json``).

The folder and its ``summary.json`` agree whenever SIGINT or SIGTERM stops a run: a frame's
maps and its summary record are one step (:func:`~omniunet_edge.files.signals_deferred`),
so every map the summary lists exists, every map there is listed, and no temporary file is
left; maps an earlier run left under ids this run did not reach are removed and named.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, OmniUnetError
from ..eval.figure import side_by_side, stamp_untrained
from ..files import FileRefused, check_output_place, entry_problem, signals_deferred, within, write_atomic
from ..frames import LabelledSet, read_frame, read_mask

RAW_FOLDERS = {"rgb": "rgb", "depth": "depth", "thermal": "thermal"}
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".npy", ".csv")
SENSORS = ("rgb", "depth", "thermal")


@dataclass(frozen=True)
class FrameFolder:
    """A folder of frames in one of the two layouts."""

    root: Path
    registered: bool  # the BASEPROD layout (registered and cropped); else raw frames

    @classmethod
    def open(cls, root: str | Path) -> FrameFolder:
        """Raises InputError: not a folder, or neither layout."""
        root = Path(root)
        if not root.is_dir():
            problem = entry_problem(root)
            raise InputError(f"frame folder {root} {problem}" if problem and "regular" not in problem
                             else f"{root} is not a folder")
        if (root / "imgs").is_dir():
            return cls(root, registered=True)
        if (root / RAW_FOLDERS["rgb"]).is_dir():
            return cls(root, registered=False)
        raise InputError(f"{root} holds neither the BASEPROD layout (imgs/, depths/, thermals/) nor raw frames"
                         " (rgb/, depth/, thermal/)")

    def _entries(self, sensor: str) -> dict[str, list[str]]:
        """id -> names of the entries of a raw sensor folder with a frame suffix, whatever
        they are (a FIFO, a dangling link: read, and so refused with its reason, per frame)."""
        folder = self.root / RAW_FOLDERS[sensor]
        if not folder.is_dir():
            return {}
        out: dict[str, list[str]] = {}
        for name in sorted(os.listdir(folder)):
            stem, suffix = os.path.splitext(name)
            if suffix.lower() in FRAME_SUFFIXES and not name.startswith("."):
                out.setdefault(stem, []).append(name)
        return out

    def ids(self) -> list[str]:
        """Every frame id, sorted: each entry of ``imgs/`` or ``rgb/`` with a frame suffix,
        including those that are no regular file (their frame is refused with the reason)."""
        if self.registered:
            return LabelledSet(self.root).ids()
        ids = sorted(self._listing["rgb"])
        if not ids:
            raise InputError(f"no frames in {self.root / RAW_FOLDERS['rgb']}")
        return ids

    def scan(self, modalities: Iterable[str] = SENSORS) -> list[str]:
        """What the folder holds that no frame uses, each a line naming the entry: raw depth
        and thermal files whose name pairs with no ``rgb/`` frame (``0000d.png`` beside
        ``rgb/0000.png``), and ids with two files of one sensor (the first in
        ``FRAME_SUFFIXES`` order is used)."""
        if self.registered:
            return self._scan_baseprod(modalities)
        notes = []
        entries = {s: self._listing[s] for s in SENSORS if s == "rgb" or s in set(modalities)}
        rgb = set(entries["rgb"])
        for s, by_id in entries.items():
            folder = RAW_FOLDERS[s]
            for i, names in by_id.items():
                if len(names) > 1:
                    used = self._pick(s, i)
                    notes.append(f"{folder}/ holds {len(names)} files for frame {i} ({', '.join(names)});"
                                 f" {used.name if used else names[0]} is used")
                if s != "rgb" and i not in rgb:
                    notes.append(f"{folder}/{names[0]} pairs with no rgb/ frame (raw files pair by the same name:"
                                 f" rgb/{i}<ext> with {folder}/{i}<ext>)")
        return notes

    def _scan_baseprod(self, modalities: Iterable[str]) -> list[str]:
        ids = set(LabelledSet(self.root).ids())
        notes = []
        for m, folder, tag in (("depth", "depths", "d"), ("thermal", "thermals", "t")):
            if m not in set(modalities) or not (self.root / folder).is_dir():
                continue
            for name in sorted(os.listdir(self.root / folder)):
                stem, suffix = os.path.splitext(name)
                if suffix.lower() in FRAME_SUFFIXES and not (stem.endswith(tag) and stem[:-1] in ids):
                    notes.append(f"{folder}/{name} pairs with no imgs/ frame (the BASEPROD layout pairs"
                                 f" imgs/<id>.png with {folder}/<id>{tag}.csv)")
        return notes

    def missing_folders(self, modalities: Iterable[str]) -> list[str]:
        """The sensor folders of ``modalities`` the folder does not have (``thermal/``)."""
        if self.registered:
            return LabelledSet(self.root).missing_folders(modalities)
        return [f"{RAW_FOLDERS[s]}/" for s in ("depth", "thermal")
                if s in set(modalities) and not (self.root / RAW_FOLDERS[s]).is_dir()]

    @cached_property
    def _listing(self) -> dict[str, dict[str, list[str]]]:
        return {s: self._entries(s) for s in SENSORS}

    def _pick(self, sensor: str, i: str) -> Path | None:
        """The file of frame ``i`` for a raw sensor: of several, the first suffix in
        ``FRAME_SUFFIXES`` order."""
        names = self._listing[sensor].get(i)
        if not names:
            return None
        best = min(names, key=lambda n: FRAME_SUFFIXES.index(os.path.splitext(n)[1].lower()))
        return self.root / RAW_FOLDERS[sensor] / best

    def present(self, i: str, modalities: Iterable[str] = SENSORS) -> dict[str, bool]:
        """Whether frame ``i`` has a file (of any kind) for each sensor of ``modalities``."""
        if self.registered:
            ls = LabelledSet(self.root)
            paths = {"depth": ls.depth(i), "thermal": ls.thermal(i)}
            return {s: os.path.lexists(paths[s]) for s in ("depth", "thermal") if s in set(modalities)}
        return {s: self._pick(s, i) is not None for s in ("depth", "thermal") if s in set(modalities)}

    def frames(self, i: str, modalities: Iterable[str] = SENSORS) -> tuple:
        """(rgb, depth, thermal) of frame ``i``; None for a sensor left out of ``modalities``
        or without a file. An entry that exists but is no regular file is read, and so
        refused with its reason, never taken for a missing one."""
        use = set(modalities)
        if self.registered:
            return LabelledSet(self.root).frames(i, use)
        rgb = self._pick("rgb", i)
        if rgb is None:
            raise InputError(f"frame {i}: no RGB file")
        d = self._pick("depth", i) if "depth" in use else None
        t = self._pick("thermal", i) if "thermal" in use else None
        return (read_frame(rgb, "rgb"), read_frame(d, "depth") if d else None,
                read_frame(t, "thermal") if t else None)

    def mask(self, i: str) -> Path | None:
        p = LabelledSet(self.root).mask(i) if self.registered else None
        return p if p is not None and p.is_file() else None


def class_fractions(result) -> dict[str, float]:
    """Share of the map's pixels in each class, by class name (4 decimals)."""
    counts = np.bincount(result.labels.reshape(-1), minlength=len(result.classes))
    total = max(1, result.labels.size)
    return {c.name: round(float(counts[c.index]) / total, 4) for c in result.classes}


def check_output_dir(out_dir: Path, inputs: Iterable[str | Path] = ()) -> None:
    """Refuse an output folder before anything is read: one that exists as something else,
    a dangling link, one that cannot be made or written (:func:`~omniunet_edge.files.check_output_place`;
    missing parents are made), and one that resolves into an input (the traverse itself,
    ``rgb/`` inside it: the maps would overwrite the recorded frames) or onto an input file.

    Raises:
        InputError: one line, naming the output and why.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output {out_dir} exists and is not a folder")
    for src in inputs:
        if within(out_dir, src):
            raise InputError(f"output {out_dir} is inside the input {src}: the run would write over what it reads;"
                             " choose a folder outside it")
    try:
        check_output_place(out_dir)
    except FileRefused as exc:
        raise InputError(f"output folder {out_dir} {exc.reason}") from None


def check_modalities(modalities: Iterable[str]) -> tuple[str, ...]:
    """The sensors asked for, in SENSORS order; RGB is always among them.

    Raises:
        InputError: an unknown sensor, or no RGB.
    """
    mods = tuple(modalities)
    unknown = [m for m in mods if m not in SENSORS]
    if unknown or "rgb" not in mods:
        raise InputError(f"modalities must name rgb and any of depth, thermal; got {','.join(mods) or '(none)'}")
    return tuple(m for m in SENSORS if m in mods)


def _plan(root: str | Path, mods: tuple[str, ...]) -> tuple[FrameFolder, list[str], list[str], dict[str, list[str]]]:
    """(folder, frame ids, entries no frame uses, sensor -> ids without it).

    Raises:
        InputError: not a frame folder, or a sensor of ``mods`` missing for every frame.
    """
    folder = FrameFolder.open(root)
    ids = folder.ids()
    notes = folder.scan(mods)
    absent = set(folder.missing_folders(mods))
    paired = {m: [i for i in ids if folder.present(i, mods).get(m)] for m in mods if m != "rgb"}
    lost = [m for m, have in paired.items() if not have]
    if lost:
        names = {"depth": ("depth/", "depths/"), "thermal": ("thermal/", "thermals/")}
        why = [f"{m} ({next(n for n in names[m] if n in absent)} is missing)" if absent & set(names[m])
               else f"{m} (no file pairs with a frame)" for m in lost]
        hint = next((n for n in notes if "pairs with no" in n), None)
        raise InputError(f"{root}: no frame has {' or '.join(why)}" + (f"; e.g. {hint}" if hint else "")
                         + f". To run without it, say so: --modalities {','.join(m for m in mods if m not in lost)}")
    have = {m: set(v) for m, v in paired.items()}
    return folder, ids, notes, {m: [i for i in ids if i not in have[m]] for m in have}


def check_folder(root: str | Path, modalities: Iterable[str] = SENSORS) -> None:
    """What :func:`replay_folder` checks of its input before the first frame (the layout,
    the sensors asked for), for a tool to call before it loads a model.

    Raises:
        InputError: as :func:`replay_folder` for those.
    """
    _plan(root, check_modalities(modalities))


def replay_folder(seg, root: str | Path, out_dir: str | Path, *, figures: bool = False,
                  modalities: Iterable[str] = SENSORS,
                  on_frame: Callable[[object, tuple, bool], None] | None = None,
                  progress: Callable[[Iterable], Iterable] | None = None, stamp: bool = False,
                  warn: Callable[[str], None] | None = None) -> dict:
    """Segment every frame of ``root`` with ``seg``; write ``<id>.png`` (the coloured map),
    ``<id>_figure.png`` with ``figures``, and ``summary.json`` into ``out_dir`` (made, with
    its parents, where missing).

    ``modalities``: the sensors to use (default all three). One of them without a folder,
    or without a single file paired to a frame, is an error: a sensor missing for the whole
    run is asked for explicitly (``("rgb", "depth")``). A sensor missing for some frames
    only runs those frames without it (flagged); they are listed under ``"missing"`` and
    ``warn`` is called once per sensor. Entries no frame uses (a depth file whose name
    pairs with no colour frame) are listed under ``"unused"`` and passed to ``warn``.
    ``on_frame(result, frames, registered)`` is called for each segmented frame (the video);
    ``stamp`` marks every image as an untrained model's. The frames, in order, are a fresh
    stream (:meth:`~omniunet_edge.segmenter.Segmenter.reset_stream`): a stuck camera is flagged.
    Returns the summary: per frame its timings, flags, modalities and class fractions, or
    the reason it was skipped; and the counts (``flags``: flag -> frames that carry it).

    Raises:
        InputError: the folder is not in either layout, a sensor asked for is missing for
            the whole run, or the output cannot be made or lies inside the input.
    """
    mods = check_modalities(modalities)
    out = Path(out_dir)
    check_output_dir(out, inputs=[root])
    folder, ids, notes, missing = _plan(root, mods)
    say = warn or (lambda line: None)
    for n in notes:
        say(n)
    for m, gone in missing.items():
        if gone:
            say(f"{m} missing for {len(gone)} of {len(ids)} frames ({', '.join(gone[:10])}"
                f"{', ...' if len(gone) > 10 else ''}): they ran without it (flagged)")
    out.mkdir(parents=True, exist_ok=True)
    records: list[dict] = []

    def summarise(complete: bool, stale: list[str] = ()) -> dict:
        done = [r for r in records if "error" not in r]
        summary = {
            "source": str(folder.root), "layout": "baseprod" if folder.registered else "raw",
            "model": str(seg.model_path), "untrained": seg.info.untrained, "providers": seg.providers,
            "modalities": list(mods), "complete": complete,
            "frames": len(ids), "segmented": len(done), "flagged": sum(bool(r["flags"]) for r in done),
            "flags": dict(Counter(k for r in done for k in r["flags"])),
            "skipped": sum("error" in r for r in records), "not_reached": len(ids) - len(records),
            "mean_total_ms": float(np.mean([r["timings_ms"]["total"] for r in done])) if done else None,
            "missing": {m: gone for m, gone in missing.items() if gone},
            "unused": notes,
            **({"stale_removed": list(stale)} if stale else {}),
            "per_frame": records,
        }
        try:
            write_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
        except FileRefused as exc:
            raise InputError(f"summary {out / 'summary.json'} {exc.reason}") from None
        return summary

    finished = False
    seg.reset_stream()  # the folder is a stream of its own (health: a stuck camera, drift)
    try:
        for i in (progress(ids) if progress else ids):
            try:
                frames = folder.frames(i, mods)
                run = seg.segment_registered if folder.registered else seg.segment
                result = run(*frames)
                mark = stamp_untrained if stamp else (lambda image: image)
                images = {f"{i}.png": _encode_png(out / f"{i}.png", mark(result.colorize()))}
                if figures:
                    mask = folder.mask(i)
                    gt = read_mask(mask, seg.info.classes) if mask is not None else None
                    images[f"{i}_figure.png"] = _encode_png(out / f"{i}_figure.png", mark(
                        side_by_side(seg.prepare(*frames, registered=folder.registered), result, gt)))
                record = {"id": i, "modalities": list(result.modalities), "flags": result.flags,
                          "timings_ms": {k: round(v, 3) for k, v in result.timings.items()},
                          "class_fractions": class_fractions(result)}
                with signals_deferred():  # the maps and the record that lists them: both or neither
                    try:
                        for name, data in images.items():
                            _write_file(out / name, data)
                    except OmniUnetError:
                        _remove_maps(out, i)  # a map without its figure: neither
                        raise
                    records.append(record)
            except OmniUnetError as exc:
                # A map an earlier run left under this id is not this run's (nor one of a
                # figure that could not be written): removed, so the folder never shows a
                # map for a frame this run skipped.
                with signals_deferred():
                    stale = _remove_maps(out, i)
                    records.append({"id": i, "error": str(exc), **({"stale_removed": stale} if stale else {})})
                continue
            if on_frame is not None:
                on_frame(result, frames, folder.registered)
        with signals_deferred():
            summary = summarise(complete=True)
            finished = True
    except BaseException:
        # Interrupted (Ctrl-C, SIGTERM) or a bug: the maps written so far are real, and the
        # summary says which they are and that the run did not finish; an earlier run's
        # maps under the ids not reached are removed, so the folder holds what it lists.
        if not finished:
            with signals_deferred(), contextlib.suppress(InputError):
                stale = [name for i in ids[len(records):] for name in _remove_maps(out, i)]
                summarise(complete=False, stale=stale)
        raise
    return summary


def _remove_maps(out: Path, i: str) -> list[str]:
    """Remove frame ``i``'s maps from ``out``; the names removed."""
    stale = [p.name for p in (out / f"{i}.png", out / f"{i}_figure.png") if p.is_file()]
    for name in stale:
        (out / name).unlink(missing_ok=True)
    return stale


def _encode_png(path: Path, rgb) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise InputError(f"cannot encode {path}")
    return data.tobytes()


def _write_file(path: Path, data: bytes) -> None:
    try:
        write_atomic(path, data)
    except FileRefused as exc:
        raise InputError(f"{path} {exc.reason}") from None
