"""Replay a folder of recorded frames: a terrain map per frame and one summary.

Two layouts, told apart by their folders:

* the labelled BASEPROD layout, frames already registered and cropped:
  ``imgs/<id>.png``, ``depths/<id>d.csv``, ``thermals/<id>t.csv`` (and ``masks/``);
* raw frames, as the cameras give them: ``rgb/<id>.<ext>``, ``depth/<id>.<ext>``,
  ``thermal/<id>.<ext>`` (PNG/JPG, CSV or NPY; 16-bit PNG depth is scaled by the
  Segmenter's ``depth_scale``), paired by ``<id>``; registered with the Segmenter's rig.

Frames are taken in sorted id order. A missing depth or thermal file runs the frame without
that sensor (flagged). A frame that cannot be read or is refused is reported in the summary
and skipped; it never ends the run.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError, OmniUnetError
from ..eval.figure import side_by_side, stamp_untrained
from ..frames import LabelledSet, read_frame, read_mask

RAW_FOLDERS = {"rgb": "rgb", "depth": "depth", "thermal": "thermal"}
FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".npy", ".csv")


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
            raise InputError(f"frame folder {root} does not exist" if not root.exists() else f"{root} is not a folder")
        if (root / "imgs").is_dir():
            return cls(root, registered=True)
        if (root / RAW_FOLDERS["rgb"]).is_dir():
            return cls(root, registered=False)
        raise InputError(f"{root} holds neither the BASEPROD layout (imgs/, depths/, thermals/) nor raw frames"
                         " (rgb/, depth/, thermal/)")

    def ids(self) -> list[str]:
        if self.registered:
            return LabelledSet(self.root).ids()
        ids = sorted(p.stem for p in (self.root / RAW_FOLDERS["rgb"]).iterdir()
                     if p.suffix.lower() in FRAME_SUFFIXES and p.is_file())
        if not ids:
            raise InputError(f"no frames in {self.root / RAW_FOLDERS['rgb']}")
        return ids

    def _raw(self, sensor: str, i: str) -> Path | None:
        folder = self.root / RAW_FOLDERS[sensor]
        hits = [folder / f"{i}{s}" for s in FRAME_SUFFIXES if (folder / f"{i}{s}").is_file()]
        return hits[0] if hits else None

    def frames(self, i: str) -> tuple:
        """(rgb, depth, thermal) of frame ``i``; None for a missing depth or thermal file."""
        if self.registered:
            return LabelledSet(self.root).frames(i)
        rgb = self._raw("rgb", i)
        if rgb is None:
            raise InputError(f"frame {i}: no RGB file")
        d, t = self._raw("depth", i), self._raw("thermal", i)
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


def check_output_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output {out_dir} exists and is not a folder")
    if not out_dir.exists() and not out_dir.parent.is_dir():
        raise InputError(f"output folder {out_dir}: its parent {out_dir.parent} does not exist")


def replay_folder(seg, root: str | Path, out_dir: str | Path, *, figures: bool = False,
                  on_frame: Callable[[object, tuple, bool], None] | None = None,
                  progress: Callable[[Iterable], Iterable] | None = None, stamp: bool = False) -> dict:
    """Segment every frame of ``root`` with ``seg``; write ``<id>.png`` (the coloured map),
    ``<id>_figure.png`` with ``figures``, and ``summary.json`` into ``out_dir``.

    ``on_frame(result, frames, registered)`` is called for each segmented frame (the video);
    ``stamp`` marks every image as an untrained model's.
    Returns the summary: per frame its timings, flags, modalities and class fractions, or
    the reason it was skipped; and the counts.

    Raises:
        InputError: the folder is not in either layout, or the output cannot be made.
    """
    folder = FrameFolder.open(root)
    out = Path(out_dir)
    check_output_dir(out)
    ids = folder.ids()
    out.mkdir(exist_ok=True)
    records: list[dict] = []
    for i in (progress(ids) if progress else ids):
        try:
            frames = folder.frames(i)
            run = seg.segment_registered if folder.registered else seg.segment
            result = run(*frames)
            mark = stamp_untrained if stamp else (lambda image: image)
            _write_png(out / f"{i}.png", mark(result.colorize()))
            if figures:
                mask = folder.mask(i)
                gt = read_mask(mask, seg.info.classes) if mask is not None else None
                _write_png(out / f"{i}_figure.png",
                           mark(side_by_side(seg.prepare(*frames, registered=folder.registered), result, gt)))
        except OmniUnetError as exc:
            records.append({"id": i, "error": str(exc)})
            continue
        records.append({"id": i, "modalities": list(result.modalities), "flags": result.flags,
                        "timings_ms": {k: round(v, 3) for k, v in result.timings.items()},
                        "class_fractions": class_fractions(result)})
        if on_frame is not None:
            on_frame(result, frames, folder.registered)
    done = [r for r in records if "error" not in r]
    summary = {
        "source": str(folder.root), "layout": "baseprod" if folder.registered else "raw",
        "model": str(seg.model_path), "untrained": seg.info.untrained, "providers": seg.providers,
        "frames": len(ids), "segmented": len(done), "flagged": sum(bool(r["flags"]) for r in done),
        "skipped": len(records) - len(done),
        "mean_total_ms": float(np.mean([r["timings_ms"]["total"] for r in done])) if done else None,
        "per_frame": records,
    }
    tmp = out / f".summary.json.{os.getpid()}"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, out / "summary.json")
    return summary


def _write_png(path: Path, rgb) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise InputError(f"cannot write {path}")
