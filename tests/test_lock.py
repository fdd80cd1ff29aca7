"""Installs that are the same tomorrow: requirements/lock.txt pins every package a
development install holds, inside pyproject.toml's ranges, and scripts/setup (so .ci/run)
installs from it; no test leans on a library's default that moves with its releases."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the dev extra installs tomli
    import tomli as tomllib
packaging = pytest.importorskip("packaging.requirements", reason="packaging is not installed")
from packaging.requirements import Requirement  # noqa: E402
from packaging.utils import canonicalize_name  # noqa: E402
from packaging.version import Version  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _lock(name: str) -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "requirements" / name).read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            pkg, _, version = line.partition("==")
            assert version, f"lock line {line!r} is not a pin"
            pins[canonicalize_name(pkg)] = Version(version)
    return pins


def _setup_extras() -> list[str]:
    text = (ROOT / "scripts" / "extras").read_text()
    return re.search(r"^EXTRAS=(\S+)$", text, re.M).group(1).split(",")


def _py310_extras() -> list[str]:
    text = (ROOT / "scripts" / "test-py310").read_text()
    return re.search(r"-e '\.\[([a-z,]+)\]'", text).group(1).split(",")


@pytest.mark.parametrize("lock, python, extras", [
    ("lock.txt", "3.11", _setup_extras()),       # scripts/setup, .ci/run
    ("lock-py310.txt", "3.10", _py310_extras()),  # scripts/test-py310: JetPack 6's Python, no torch
])
def test_the_lock_pins_every_requirement_inside_its_range(lock, python, extras):
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in extras:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    pins = _lock(lock)
    for req in reqs:
        name = canonicalize_name(req.name)
        if name == "omniunet-edge" or (req.marker and not req.marker.evaluate({"python_version": python})):
            continue
        assert name in pins, f"{req.name} is not in requirements/{lock}"
        assert req.specifier.contains(pins[name], prereleases=True), f"{lock}: {name}=={pins[name]} is outside {req}"
        assert any(s.operator in ("<", "<=", "==") for s in req.specifier), f"{req} has no tested upper bound"


def test_setup_installs_from_the_lock():
    setup = (ROOT / "scripts" / "setup").read_text()
    installs = [line for line in setup.splitlines() if re.match(r"\s*pip install", line)]
    assert installs and all("-c requirements/lock.txt" in line for line in installs), installs
    assert "-c requirements/lock-py310.txt" in (ROOT / "scripts" / "test-py310").read_text()
    assert "scripts/setup" in (ROOT / ".ci" / "run").read_text()


def test_no_test_uses_the_onnx_default_opset():
    """``onnx.helper.make_model`` stamps the onnx release's newest opset (29 in onnx 1.24), which
    an onnxruntime of the same day may refuse: every test model names its opset."""
    calls = []
    for path in (ROOT / "tests").rglob("*.py"):
        text = path.read_text()
        for m in re.finditer(r"make_model\(", text):
            call = text[m.start(): text.find("\n\n", m.start())]
            depth, end = 0, 0
            for i, ch in enumerate(call):
                depth += ch == "("
                depth -= ch == ")"
                if depth == 0 and ch == ")":
                    end = i
                    break
            if "opset_imports" not in call[:end]:
                calls.append(f"{path.relative_to(ROOT)}: {call[:end + 1]}")
    assert not calls, calls
