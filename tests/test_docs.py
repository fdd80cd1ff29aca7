"""The README and the docs site, checked as a newcomer meets them.

* The site builds with ``mkdocs build --strict`` (``mkdocs.yml``: no broken link or anchor, no
  page outside the nav, no docstring the API page renders that mkdocstrings cannot read), and
  its API page carries the ``Segmenter`` docstring.
* Every fenced ``python`` block of README.md and docs/*.md runs, in a folder of its own that
  holds the files the examples name: ``model.onnx`` (the reduced architecture's export,
  72x104), ``rig.json`` (its rig, ``sample.SMALL_RIG``) and the frames ``rgb.png`` (8-bit,
  B, G, R), ``depth.png`` (16-bit, millimetres) and ``thermal.npy`` (Celsius) of the
  project's own synthetic scene. A block that cannot run standalone carries
  ``<!-- not run: reason -->`` right before it.
* The README stays a five-minute read: under 12 KB.
"""

from __future__ import annotations

import html
import importlib.util
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = ROOT / "docs"
#: The README's size limit in bytes.
README_LIMIT = 12 * 1024
#: The files a block's folder holds (see the module docstring).
EXAMPLE_FILES = ("model.onnx", "rig.json", "rgb.png", "depth.png", "thermal.npy")

FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.M | re.S)
NOT_RUN = re.compile(r"<!--\s*not run:(.*?)-->\s*\Z", re.S)
NOT_RUN_ANYWHERE = re.compile(r"<!--\s*not run:", re.S)


@dataclass(frozen=True)
class Block:
    file: Path
    line: int
    code: str
    not_run: str | None  # the reason given in <!-- not run: ... -->, else None

    @property
    def name(self) -> str:
        return f"{self.file.relative_to(ROOT)}:{self.line}"


def markdown_files() -> list[Path]:
    return [README, *sorted(DOCS.glob("*.md"))]


def python_blocks(path: Path) -> list[Block]:
    """The fenced ``python`` blocks of one Markdown file, with the reason of the
    ``<!-- not run: ... -->`` comment that ends the text before each, if any."""
    text = path.read_text(encoding="utf-8")
    blocks, prev_end = [], 0
    for m in FENCE.finditer(text):
        before, prev_end = text[prev_end:m.start()], m.end()
        if m[1].strip().split(" ")[0].lower() not in ("python", "py"):
            continue
        reason = NOT_RUN.search(before.rstrip())
        blocks.append(Block(path, text.count("\n", 0, m.start()) + 1, m[2],
                            reason[1].strip() if reason else None))
    return blocks


BLOCKS = [b for f in markdown_files() for b in python_blocks(f)]
RUN = [b for b in BLOCKS if b.not_run is None]


# -- (a) the site ------------------------------------------------------------------------


def test_the_site_builds_strictly_with_the_api_reference(tmp_path):
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip("mkdocs is not installed (the docs extra: pip install -e '.[docs]')")
    from omniunet_edge import Segmenter

    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
                           "-d", str(site)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "WARNING -" not in out, out
    first_line = Segmenter.__doc__.strip().splitlines()[0]
    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    assert html.escape(first_line, quote=False) in api
    for name in ("Segmentation", "calibration", "errors", "contract"):
        assert f'id="omniunet_edge.{name}"' in api, name


# -- (b) the examples --------------------------------------------------------------------


def test_every_python_block_runs_or_says_why():
    assert any(b.file == README for b in RUN), "the README's API example must run"
    for b in BLOCKS:
        assert b.not_run is None or b.not_run, f"{b.name}: '<!-- not run: -->' gives no reason"
    for path in markdown_files():  # no stray marker: each one stands right before a python block
        text = path.read_text(encoding="utf-8")
        markers = len(NOT_RUN_ANYWHERE.findall(text))
        marked = sum(1 for b in BLOCKS if b.file == path and b.not_run is not None)
        assert markers == marked, f"{path.relative_to(ROOT)}: a '<!-- not run: ... -->' is not right before a python block"


def test_the_readme_loads_a_model_a_documented_command_writes():
    text = README.read_text(encoding="utf-8")
    names = {n for b in BLOCKS if b.file == README for n in re.findall(r"Segmenter\(\s*\"([^\"]+\.onnx)\"", b.code)}
    assert names, "the README's example makes no Segmenter from a file"
    for name in names:
        assert re.search(rf"omniunet-export \S+ -o {re.escape(name)}\b", text), name


@pytest.fixture(scope="module")
def example_files(tmp_path_factory, small_onnx) -> Path:
    """The files the examples name: the small export as ``model.onnx``, its rig, and one
    synthetic scene as the cameras would write it."""
    import cv2

    from omniunet_edge.sample import SMALL_RIG, synthetic_scene

    d = tmp_path_factory.mktemp("doc_examples")
    (d / "model.onnx").symlink_to(small_onnx)
    SMALL_RIG.save(d / "rig.json")
    scene = synthetic_scene(SMALL_RIG)
    assert cv2.imwrite(str(d / "rgb.png"), np.ascontiguousarray(scene.rgb[..., ::-1]))  # B, G, R
    depth_mm = np.round(np.nan_to_num(scene.depth, nan=0.0) * 1000.0).astype(np.uint16)
    assert cv2.imwrite(str(d / "depth.png"), depth_mm)
    np.save(d / "thermal.npy", scene.thermal.astype(np.float32))
    return d


@pytest.mark.parametrize("block", RUN, ids=[b.name for b in RUN])
def test_python_block_runs(block, example_files, tmp_path):
    if re.search(r"^\s*(import torch|from omniunet_export)", block.code, re.M):
        pytest.importorskip("torch", reason=f"{block.name} needs torch (the export extra)")
    for name in EXAMPLE_FILES:
        (tmp_path / name).symlink_to(example_files / name)
    proc = subprocess.run([sys.executable, "-c", block.code], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, f"{block.name} failed:\n{proc.stdout}{proc.stderr}"


# -- (c) the README's size ---------------------------------------------------------------


def test_the_readme_is_under_12_kb():
    size = README.stat().st_size
    assert size < README_LIMIT, f"README.md is {size} bytes; the limit is {README_LIMIT}"


def test_the_readme_keeps_the_ci_command():
    """The fresh-machine test command is the one .ci/run runs, byte for byte (a line of its
    own; the Python 3.10 job, scripts/test-py310, follows it)."""
    ci = "scripts/setup && .venv/bin/python -m pytest -q"
    assert ci in (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert ci + "                # tests (what .ci/run runs, then the 3.10 and aarch64 jobs)" in README.read_text(encoding="utf-8")
