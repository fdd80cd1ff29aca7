"""What a runtime-only install (`pip install .`: numpy, OpenCV, onnxruntime, tqdm) gives:
every entry point's --help works, and a command that needs an extra says which one in one
line. The extras' packages are made unimportable in a fresh interpreter (sys.modules[name] =
None), which is what their absence looks like to the code; a real throwaway venv is the
newcomer check in the session notes."""

from __future__ import annotations

import subprocess
import sys

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (JetPack 6): the dev extra installs tomli
    import tomli as tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
EXTRAS_PACKAGES = ("torch", "onnx", "onnxscript", "rosbags")

RUN = """
import importlib, sys
for name in {blocked!r}:
    sys.modules[name] = None
module, func = {target!r}.split(":")
sys.exit(getattr(importlib.import_module(module), func)(sys.argv[1:]))
"""


def run(script: str, *args: str, env_cache: Path | None = None) -> subprocess.CompletedProcess:
    code = RUN.format(blocked=EXTRAS_PACKAGES, target=SCRIPTS[script])
    env = {"PATH": "/usr/bin:/bin", "HOME": str(env_cache or ROOT)}
    if env_cache is not None:
        env["OMNIUNET_CACHE"] = str(env_cache)
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=600, env=env)


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_help_without_extras(script):
    proc = run(script, "--help")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: " + script)


@pytest.mark.parametrize("script,args,extra", [
    ("omniunet-export", ["--untrained", "-o", "{tmp}/m.onnx"], "export"),
    ("omniunet-export", ["{tmp}/m.onnx", "--check-tensorrt"], "export"),
    ("omniunet-bench", ["--device", "cpu", "--model", "{tmp}/m.onnx"], "bench"),
    ("omniunet-soak", ["--frames", "20"], "export"),
    ("omniunet-segment", ["-o", "{tmp}/t.png"], "export"),
])
def test_a_command_that_needs_an_extra_names_it(tmp_path, script, args, extra):
    proc = run(script, *[a.format(tmp=tmp_path) for a in args], env_cache=tmp_path)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1 and f"pip install '.[{extra}]' in the omniunet-edge checkout" in lines[0] and lines[0].startswith(script + ":"), proc.stderr
