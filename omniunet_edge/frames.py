"""Reading frames from files: one frame (PNG/JPG, BASEPROD CSV, NPY), a ground-truth mask,
and a folder in the labelled BASEPROD layout (:class:`LabelledSet`).

Core, not evaluation: the exporter calibrates INT8 on a labelled folder, the evaluation
scores one, and the CLIs read single frames; all of them read files the same way here.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from .contract import TerrainClass
from .errors import InputError


def read_frame(path: Path, kind: str) -> NDArray:
    """Read one frame: PNG/JPG (colour as RGB; 16-bit PNG depth stays uint16), CSV
    (comma-separated, the BASEPROD ``<id>d.csv``/``<id>t.csv``) or NPY.

    Raises:
        InputError: missing, unreadable or unsupported file.
    """
    if not path.is_file():
        raise InputError(f"{kind} file {path} does not exist")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            return np.load(path, allow_pickle=False)
        if suffix == ".csv":
            return np.loadtxt(path, delimiter=",", dtype=np.float64, ndmin=2)
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read {kind} file {path}: {exc}") from None
    if suffix in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot decode {kind} image {path}")
        if img.ndim == 3:
            if kind != "rgb":
                raise InputError(f"{kind} image {path} has {img.shape[2]} channels; expected one")
            return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
        if kind == "rgb":
            raise InputError(f"RGB image {path} has one channel; expected 3")
        return img
    raise InputError(f"{kind} file {path}: unsupported format {suffix or '(none)'}; use PNG, JPG, CSV or NPY")


def read_mask(path: Path, classes: tuple[TerrainClass, ...]) -> NDArray[np.uint8]:
    """A ground-truth mask: a one-channel PNG of class indices (BASEPROD ``<id>_mask.png``),
    or a colour PNG in the class table's colours (RUGD-style), turned into indices.

    Raises:
        InputError: unreadable, an index beyond the table, or a colour not in the table.
    """
    if not path.is_file():
        raise InputError(f"mask file {path} does not exist")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode mask image {path}")
    if img.ndim == 2:
        if int(img.max(initial=0)) >= len(classes):
            raise InputError(f"mask {path} holds class {int(img.max())}; the model has {len(classes)} classes")
        return img.astype(np.uint8)
    rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    code = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
    table = np.array([(r << 16) | (g << 8) | b for r, g, b in (c.color for c in classes)], np.int32)
    order = np.argsort(table, kind="stable")
    pos = np.clip(np.searchsorted(table[order], code), 0, len(table) - 1)
    found = table[order][pos] == code
    if not found.all():
        bad = rgb[~found][0]
        raise InputError(f"mask {path} has colour {tuple(int(v) for v in bad)} at {int((~found).sum())} pixels,"
                         " which is not in the model's class table")
    return order[pos].astype(np.uint8)


@dataclass(frozen=True)
class LabelledSet:
    """``imgs/<id>.png``, ``depths/<id>d.csv``, ``thermals/<id>t.csv``, ``masks/<id>_mask.png``,
    already registered and cropped to the model size."""

    root: Path

    def rgb(self, i: str) -> Path:
        return self.root / "imgs" / f"{i}.png"

    def depth(self, i: str) -> Path:
        return self.root / "depths" / f"{i}d.csv"

    def thermal(self, i: str) -> Path:
        return self.root / "thermals" / f"{i}t.csv"

    def mask(self, i: str) -> Path:
        return self.root / "masks" / f"{i}_mask.png"

    def frames(self, i: str, modalities: Iterable[str] = ("rgb", "depth", "thermal")):
        """(rgb, depth, thermal) of image ``i`` as read from its files; a sensor left out of
        ``modalities``, or whose file is missing, is None.

        Raises:
            InputError: a file is unreadable.
        """
        use = set(modalities)
        rgb = read_frame(self.rgb(i), "rgb")
        depth = read_frame(self.depth(i), "depth") if "depth" in use and self.depth(i).is_file() else None
        thermal = read_frame(self.thermal(i), "thermal") if "thermal" in use and self.thermal(i).is_file() else None
        return rgb, depth, thermal

    def ids(self, split: Path | None = None) -> list[str]:
        """Every image id (sorted), or those listed in ``split`` (one a line; ``#`` comments)."""
        if not (self.root / "imgs").is_dir():
            raise InputError(f"{self.root} is not in the labelled BASEPROD layout: no imgs/ folder")
        if split is None:
            ids = sorted(p.stem for p in (self.root / "imgs").glob("*.png"))
        else:
            if not split.is_file():
                raise InputError(f"split file {split} does not exist")
            ids = [line.split("#")[0].strip() for line in split.read_text().splitlines()]
            ids = [i for i in ids if i]
            missing = [i for i in ids if not self.rgb(i).is_file()]
            if missing:
                raise InputError(f"split {split} lists {len(missing)} ids without an image, e.g. {missing[:3]}")
        if not ids:
            raise InputError(f"no images in {self.root / 'imgs'}" + (f" for split {split}" if split else ""))
        return ids
