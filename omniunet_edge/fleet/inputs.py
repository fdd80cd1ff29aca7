"""What a campaign's ``INPUT`` arguments name, each turned into the traverses to relabel.

An ``INPUT`` is one of:

* a ROS 2 bag: its folder (with ``metadata.yaml``, or a folder holding one ``.mcap``/``.db3``
  file) or its storage file (:func:`~omniunet_edge.replay.bagfile.check_bag_path`'s rule);
* a frame folder, in either layout of :mod:`omniunet_edge.replay.folder` (``imgs/`` or ``rgb/``);
* a folder of those: each entry that is a bag or a frame folder, in name order (other entries
  are named in a note and left out);
* a list file: one path a line (relative to the list file's folder; blank lines and ``#``
  comments skipped), each a bag, a frame folder or a folder of them.

Nothing is read beyond names and ``stat``: a damaged bag is found by the replay that reads
it, and reported in the campaign, never refused here. Each traverse is written under
``OUT/<name>/``: its bag folder's or frame folder's name (a storage file given alone: its
stem). Names that collide (``day1/bag`` and ``day2/bag``) each get the first 8 hex digits of
the sha1 of their resolved path (``bag-1f2e3d4c``), so a name depends only on the input and
on whether another input of the campaign has its name.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..files import FileRefused, entry_problem, read_regular, within
from ..replay.bagfile import STORAGE_SUFFIXES, input_root

KINDS = ("bag", "frames")
#: The largest list file read (a campaign of 10,000 paths is well under it).
LIST_FILE_CAP = 4 << 20
#: Names in OUT that belong to the campaign itself, never to a traverse.
RESERVED = ("campaign.json", "campaign.png", ".fleet")


@dataclass(frozen=True)
class Input:
    """One traverse: ``path`` as the replay is given it, its ``kind`` ("bag", "frames") and
    the ``name`` of its output under OUT."""

    path: Path
    kind: str
    name: str

    @property
    def source(self) -> str:
        """The resolved path that identifies the input in its record (a re-run matches it)."""
        return os.path.realpath(self.path)


def classify(path: Path) -> str | None:
    """"bag", "frames", or None where ``path`` is neither (by names and ``stat`` only)."""
    path = Path(path)
    if path.is_file():
        return "bag" if path.suffix.lower() in STORAGE_SUFFIXES else None
    if not path.is_dir():
        return None
    if (path / "metadata.yaml").exists():
        return "bag"
    if (path / "imgs").is_dir() or (path / "rgb").is_dir():
        return "frames"
    try:
        names = os.listdir(path)
    except OSError:
        return None
    stores = [n for n in names if os.path.splitext(n)[1].lower() in STORAGE_SUFFIXES]
    return "bag" if len(stores) == 1 and (path / stores[0]).is_file() else None


def expand(args: Sequence[str | Path], *, exclude: Iterable[str | Path] = ()) -> tuple[list[Input], list[str]]:
    """The traverses ``args`` name, in order, each once (by resolved path), named; and notes
    (one line each) on what was left out. ``exclude``: folders never taken as inputs (the
    output folder, where it lies in a folder of inputs).

    Raises:
        InputError: an argument that does not exist, a list file that cannot be read or
            names such a path, or a folder holding no traverse at all.
    """
    skip = [Path(e) for e in exclude]
    found: list[tuple[Path, str]] = []
    notes: list[str] = []
    for arg in args:
        found += _one(Path(arg), skip, notes, list_ok=True)
    seen: set[str] = set()
    unique = []
    for path, kind in found:
        key = os.path.realpath(path if kind == "frames" else input_root(path))
        if key in seen:
            notes.append(f"{path} is given twice (or through a link): relabelled once")
            continue
        seen.add(key)
        unique.append((path, kind))
    if not unique:
        raise InputError("no bag or frame folder among the inputs: " + ", ".join(str(a) for a in args))
    return name_inputs(unique), notes


def _one(path: Path, skip: list[Path], notes: list[str], *, list_ok: bool) -> list[tuple[Path, str]]:
    problem = entry_problem(path)
    if problem == "does not exist" or (problem and not path.exists()):
        raise InputError(f"input {path} {problem}")
    kind = classify(path)
    if kind is not None:
        return [(path, kind)]
    if path.is_file():
        if not list_ok:
            raise InputError(f"{path} is a file but not a bag (.mcap, .db3): a list file names no other list file")
        return _list_file(path, skip, notes)
    if not path.is_dir():
        raise InputError(f"input {path} {problem or 'is neither a bag, a frame folder, a folder of them nor a list file'}")
    out = []
    for name in sorted(os.listdir(path)):
        child = path / name
        if name.startswith(".") or any(within(child, s) or within(s, child) for s in skip):
            continue
        kind = classify(child)
        if kind is None:
            if child.is_dir():
                notes.append(f"{child} is neither a bag nor a frame folder: left out")
            continue
        out.append((child, kind))
    if not out:
        raise InputError(f"input {path} is neither a bag nor a frame folder, and holds none (a bag folder has"
                         " metadata.yaml; a frame folder imgs/ or rgb/)")
    return out


def _list_file(path: Path, skip: list[Path], notes: list[str]) -> list[tuple[Path, str]]:
    try:
        text = read_regular(path, LIST_FILE_CAP).decode("utf-8")
    except FileRefused as exc:
        raise InputError(f"list file {path} {exc.reason}") from None
    except UnicodeDecodeError:
        raise InputError(f"list file {path} is not UTF-8 text (one path a line)") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        target = Path(line) if os.path.isabs(line) else path.parent / line
        try:
            out += _one(target, skip, notes, list_ok=False)
        except InputError as exc:
            raise InputError(f"list file {path} line {n}: {exc}") from None
    return out


def _base(path: Path, kind: str) -> str:
    if kind == "bag":
        root = input_root(path)
        name = root.stem if root.is_file() else root.name
    else:
        name = Path(os.path.abspath(path)).name
    return name.lstrip(".") or "input"


def name_inputs(found: Sequence[tuple[Path, str]]) -> list[Input]:
    """Each (path, kind) named for OUT: its base name, or, where two share one (or it is
    one of :data:`RESERVED`), the base name and 8 hex digits of its resolved path's sha1."""
    bases = [_base(p, k) for p, k in found]
    count: dict[str, int] = {}
    for b in bases:
        count[b] = count.get(b, 0) + 1
    out = []
    for (path, kind), base in zip(found, bases):
        name = base
        if count[base] > 1 or base in RESERVED:
            tag = hashlib.sha1(os.path.realpath(path).encode("utf-8", "surrogateescape")).hexdigest()[:8]
            name = f"{base}-{tag}"
        out.append(Input(Path(path), kind, name))
    return out
