"""The real CLIs stopped by signals, as a shell or systemd stops them: ``omniunet-segment
--frames`` stopped by SIGTERM, or by two SIGINTs 10-30 ms apart, at many moments (each a file
the run wrote, never a time), always leaves a folder and a summary.json that agree (every
map listed exists, every map there is listed, no temporary file), exits 143/130 with one
line and no traceback; ``omniunet-check`` likewise for two SIGINTs. Before: a map the
summary did not list (1 of 3 tries), a ``.tmp`` file (1 of 10), and on a second SIGINT a
KeyboardInterrupt traceback (7 of 9) and once no summary.json at all."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ..replay.test_folder import baseprod_frame

#: Generous bounds on waiting for a child's file or state: they fail only on a real hang.
HANG_S = 300
N_FRAMES = 40

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc/<pid>/status")


@pytest.fixture(scope="module")
def traverse(tmp_path_factory):
    root = tmp_path_factory.mktemp("traverse") / "set"
    for n in range(N_FRAMES):
        baseprod_frame(root, f"f{n:03d}", seed=n % 5)
    return root


def _segment(model, frames, out) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "omniunet_edge.cli.segment", "--model", str(model),
                             "--frames", str(frames), "-o", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for(proc: subprocess.Popen, ready, what: str) -> bool:
    """Poll until ``ready()``; False when the child ended first (it finished the run)."""
    end = time.monotonic() + HANG_S
    while not ready():
        if proc.poll() is not None:
            return False
        assert time.monotonic() < end, f"hung: {what} never happened"
        time.sleep(0.0005)
    return True


def _finish(proc: subprocess.Popen) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def _assert_agree(out: Path, rc: int) -> dict:
    """summary.json valid and in agreement with the folder."""
    summary = json.loads((out / "summary.json").read_text())
    listed = {f"{r['id']}.png" for r in summary["per_frame"] if "error" not in r}
    there = {p.name for p in out.iterdir()} - {"summary.json"}
    assert not [n for n in there if n.startswith(".") or n.endswith(".tmp")], there  # no temporary file
    assert there == listed, (sorted(there ^ listed), rc)
    assert summary["complete"] is (rc == 0) and summary["segmented"] == len(listed)
    assert summary["not_reached"] == summary["frames"] - len(summary["per_frame"])
    return summary


@pytest.mark.parametrize("after", [1, 2, 3, 5, 8, 13, 21])
def test_sigterm_after_the_nth_map_leaves_folder_and_summary_in_agreement(small_onnx, traverse, tmp_path, after):
    for attempt in range(3):  # three tries at each moment: the race was 1 in 3
        out = tmp_path / f"out{attempt}"
        proc = _segment(small_onnx, traverse, out)
        target = out / f"f{after - 1:03d}.png"
        if _wait_for(proc, target.exists, f"map {target.name}"):
            proc.send_signal(signal.SIGTERM)
        rc, err = _finish(proc)
        assert rc in (0, 143), err[-3000:]
        assert "Traceback" not in err, err[-3000:]
        if rc == 143:
            assert err.strip().splitlines()[-1].startswith("omniunet-segment: terminated (SIGTERM)")
        summary = _assert_agree(out, rc)
        assert summary["segmented"] >= after or rc == 0


@pytest.mark.parametrize("after,gap_ms", [(1, 10), (2, 20), (4, 30), (7, 20), (12, 15)])
def test_two_sigints_close_together_exit_130_with_a_summary_and_no_traceback(small_onnx, traverse, tmp_path,
                                                                                after, gap_ms):
    for attempt in range(2):
        out = tmp_path / f"out{attempt}"
        proc = _segment(small_onnx, traverse, out)
        target = out / f"f{after - 1:03d}.png"
        if _wait_for(proc, target.exists, f"map {target.name}"):
            proc.send_signal(signal.SIGINT)
            time.sleep(gap_ms / 1000)  # the stimulus: a second Ctrl-C that soon after the first
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        rc, err = _finish(proc)
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
        assert rc in (0, 130), err[-3000:]
        if rc == 130:
            assert err.strip().splitlines()[-1].startswith("omniunet-segment: interrupted;")
        _assert_agree(out, rc)


def _catches_sigterm(pid: int) -> bool:
    """Whether process ``pid`` catches SIGTERM: the CLI's entry() handler is installed."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt:")), 16)
    return bool(mask >> (signal.SIGTERM - 1) & 1)


def _cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("inf")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.parametrize("cpu_after_s,gap_ms", [(0.0, 20), (0.5, 10), (1.5, 30), (3.0, 20)])
def test_two_sigints_to_omniunet_check(small_onnx, tmp_path, cpu_after_s, gap_ms):
    """Moments: the handler just installed (the model loading), then after the child has
    used more CPU (comparing, timing): read from /proc, not from a clock."""
    proc = subprocess.Popen([sys.executable, "-m", "omniunet_edge.cli.check", str(small_onnx), "--device", "cpu",
                             "--iterations", "100000", "--json", str(tmp_path / "report.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_for(proc, lambda: _catches_sigterm(proc.pid), "the entry handler"), proc.communicate()
        start = _cpu_s(proc.pid)
        assert _wait_for(proc, lambda: _cpu_s(proc.pid) >= start + cpu_after_s, "CPU use"), proc.communicate()
        proc.send_signal(signal.SIGINT)
        time.sleep(gap_ms / 1000)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    finally:
        rc, err = _finish(proc)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert rc == 130, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("omniunet-check: interrupted;")
    assert not (tmp_path / "report.json").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
