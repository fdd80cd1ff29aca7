"""The Jetson kit's flight check: prebuild_engine.sh runs omniunet-check after the engine
build (and polygraphy where installed) and exits 1 on "not fit"; install.sh --model enables
omniunet.service only when it exits 0. Run here with stub commands in place of
omniunet-serve, omniunet-check, polygraphy, systemctl, apt-get and the rest: NOT RUN ON A
JETSON (no TensorRT here). One case runs the real omniunet-check, which refuses TensorRT
here: that exit status must stop the script."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
JETSON = ROOT / "deploy" / "jetson"
BASH = shutil.which("bash")
pytestmark = pytest.mark.skipif(BASH is None, reason="no bash")

STUB = """#!/usr/bin/env bash
printf '%s\\n' "$(basename "$0") $*" >> "$STUB_LOG"
{body}
"""
CHECK_STUB = """
json=
while [[ $# -gt 0 ]]; do
    if [[ $1 == --json ]]; then json=$2; fi
    shift
done
if [[ ${STUB_CHECK_RC:-0} -eq 0 ]]; then v="fit to fly"; else v="not fit: agreement: 90 % below 99 %"; fi
printf '{"verdict": "%s"}\\n' "$v" > "$json"
echo "verdict: $v"
exit "${STUB_CHECK_RC:-0}"
"""


def stub(folder: Path, name: str, body: str = "exit 0") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_text(STUB.format(body=body))
    p.chmod(0o755)
    return p


def prebuild(tmp_path, *, check_rc=0, serve_rc=0, polygraphy=True, check_args="", real_check=False, cal=None):
    prefix, bin_ = tmp_path / "prefix", tmp_path / "bin"
    stub(prefix / "venv" / "bin", "omniunet-serve", f"exit {serve_rc}")
    if real_check:
        exe = Path(sys.executable).parent / "omniunet-check"
        if not exe.exists():
            pytest.skip("omniunet-check is not installed in this environment")
        (prefix / "venv" / "bin" / "omniunet-check").symlink_to(exe)
    else:
        stub(prefix / "venv" / "bin", "omniunet-check", CHECK_STUB)
    bin_.mkdir(exist_ok=True)
    if polygraphy:
        stub(bin_, "polygraphy", 'echo "Graph is fully supported by TensorRT"')
    cache = tmp_path / "cache"
    (cache / "tensorrt").mkdir(parents=True)
    model = tmp_path / "models" / "omniunet_720x900.onnx"
    model.parent.mkdir(exist_ok=True)
    model.write_bytes(b"model")
    log = tmp_path / "stub.log"
    env = {"PATH": f"{bin_}:/usr/bin:/bin", "HOME": str(tmp_path), "STUB_LOG": str(log), "OMNIUNET_PREFIX": str(prefix),
           "OMNIUNET_CACHE": str(cache), "STUB_CHECK_RC": str(check_rc), "OMNIUNET_CHECK_ARGS": check_args}
    argv = [BASH, str(JETSON / "prebuild_engine.sh"), str(model), *([str(cal)] if cal else [])]
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)
    calls = log.read_text().splitlines() if log.exists() else []
    return proc, calls, model, cache / "reports"


def test_fit_to_fly(tmp_path):
    proc, calls, model, reports = prebuild(tmp_path, check_args="--budget-ms 700", cal=tmp_path / "rig.json")
    assert proc.returncode == 0, proc.stderr
    report = reports / "omniunet_720x900.check.json"
    assert calls[0] == f"omniunet-serve --model {model} --device tensorrt --prebuild --calibration {tmp_path / 'rig.json'}"
    assert calls[1] == (f"omniunet-check {model} --device tensorrt --calibration {tmp_path / 'rig.json'} --budget-ms 700"
                        f" --json {report}")
    assert calls[2] == f"polygraphy inspect capability {model} -o {reports / 'omniunet_720x900.capability'}"
    assert json.loads(report.read_text())["verdict"] == "fit to fly"
    assert "fully supported" in (reports / "omniunet_720x900.capability.txt").read_text()
    assert proc.stdout.strip().splitlines()[-1].startswith("fit to fly:")


def test_not_fit_exits_1_and_still_saves_both_reports(tmp_path):
    proc, calls, model, reports = prebuild(tmp_path, check_rc=1)
    assert proc.returncode == 1
    assert "NOT FIT to fly" in proc.stderr and "do not enable omniunet.service" in proc.stderr
    assert [c.split()[0] for c in calls] == ["omniunet-serve", "omniunet-check", "polygraphy"]
    assert (reports / "omniunet_720x900.capability.txt").exists()
    assert json.loads((reports / "omniunet_720x900.check.json").read_text())["verdict"].startswith("not fit")


def test_without_polygraphy_and_a_failed_build(tmp_path):
    proc, calls, _, reports = prebuild(tmp_path, polygraphy=False)
    assert proc.returncode == 0 and [c.split()[0] for c in calls] == ["omniunet-serve", "omniunet-check"]
    assert not (reports / "omniunet_720x900.capability.txt").exists()
    proc, calls, _, _ = prebuild(tmp_path / "b", serve_rc=1)
    assert proc.returncode == 1 and "not fit" in proc.stderr and [c.split()[0] for c in calls] == ["omniunet-serve"]


def test_the_real_check_refusing_tensorrt_stops_the_script(tmp_path):
    """This machine has no TensorRT: the real omniunet-check says so in one line, exit 1."""
    proc, calls, _, _ = prebuild(tmp_path, real_check=True, polygraphy=False)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "omniunet-check: " in proc.stderr and "TensorrtExecutionProvider" in proc.stderr
    assert "NOT FIT to fly" in proc.stderr


def install(tmp_path, runuser_rc):
    """install.sh --model with every system command stubbed (apt-get, ldconfig, useradd,
    install, python3, systemctl, runuser, id): only its control flow runs."""
    bin_ = tmp_path / "bin"
    for name in ("apt-get", "useradd", "install", "systemctl"):
        stub(bin_, name)
    stub(bin_, "ldconfig", 'echo "libnvinfer.so.10 (libc6,AArch64) => /usr/lib/aarch64-linux-gnu/libnvinfer.so.10"')
    stub(bin_, "id", '[[ ${1:-} == -u ]] && echo 0 && exit 0; exit 1')
    stub(bin_, "runuser", f"exit {runuser_rc}")
    venv_stub = stub(tmp_path / "venv-stub", "tool")
    stub(bin_, "python3", f"""mkdir -p "$3/bin"
for t in pip python; do cp {venv_stub} "$3/bin/$t"; done""")
    model = tmp_path / "m.onnx"
    model.write_bytes(b"model")
    log = tmp_path / "stub.log"
    env = {"PATH": f"{bin_}:/usr/bin:/bin", "HOME": str(tmp_path), "STUB_LOG": str(log)}
    proc = subprocess.run([BASH, str(JETSON / "install.sh"), "--prefix", str(tmp_path / "opt"), "--model", str(model)],
                          capture_output=True, text=True, env=env, timeout=600)
    return proc, log.read_text().splitlines(), model


@pytest.mark.skipif(os.uname().sysname != "Linux", reason="Linux paths")
def test_install_enables_the_unit_only_when_fit(tmp_path):
    proc, calls, model = install(tmp_path / "fit", 0)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    run = [c for c in calls if c.startswith("runuser")]
    assert run and run[0].endswith("/prebuild_engine.sh /var/lib/omniunet/models/omniunet_720x900.onnx")
    systemctl = [c for c in calls if c.startswith("systemctl")]
    assert systemctl == ["systemctl daemon-reload", "systemctl enable omniunet", "systemctl restart omniunet"]
    assert f"install -o omniunet -g omniunet -m 0644 {model} /var/lib/omniunet/models/omniunet_720x900.onnx" in calls
    assert "pip install --no-deps " + str(ROOT) in calls  # the venv's pip, stubbed

    proc, calls, model = install(tmp_path / "unfit", 1)
    assert proc.returncode == 1 and "NOT FIT to fly" in proc.stderr and "NOT enabled" in proc.stderr
    systemctl = [c for c in calls if c.startswith("systemctl")]
    assert systemctl == ["systemctl daemon-reload", "systemctl disable --now omniunet"]


def test_install_refuses_a_missing_model(tmp_path):
    proc = subprocess.run([BASH, str(JETSON / "install.sh"), "--model", str(tmp_path / "none.onnx")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "is not a file" in proc.stderr


def test_install_names_the_units_model():
    """install.sh --model puts the model where omniunet.service's ExecStart looks for it."""
    unit = (JETSON / "omniunet.service").read_text()
    exec_start = next(line for line in unit.splitlines() if line.startswith("ExecStart="))
    served = exec_start.split("--model ", 1)[1].split()[0]
    assert f"SERVICE_MODEL={served}\n" in (JETSON / "install.sh").read_text()
