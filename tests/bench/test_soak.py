"""omniunet-soak's verdict against its bounds."""

from __future__ import annotations

import json

from omniunet_bench import soak_cli
from omniunet_bench.soak import SoakReport

from ..conftest import SMALL_CALIBRATION


def report(rss_end: float, last_ms: float) -> SoakReport:
    r = SoakReport(frames=100, warmup=0, segmented=100)
    r.rss_mb = [(0, 100.0), (10, 100.0), (99, rss_end)]
    r.latency_ms = [10.0] * 50 + [last_ms] * 50
    return r


def test_verdict_names_each_bound():
    assert report(101.0, 10.0).verdict() == (True, "PASS: RSS +1.00 % (frame 10 to the end) <= 5 %,"
                                                   " p99 drift 1.00x <= 1.5x")
    ok, line = report(110.0, 20.0).verdict()
    assert not ok and line == "FAIL: RSS +10.00 % (frame 10 to the end) > 5 %, p99 drift 2.00x > 1.5x"
    assert report(110.0, 10.0).verdict(max_rss_growth_pct=20)[0]


def test_cli_prints_the_verdict_and_strict_fails(small_onnx, tmp_path, capsys):
    SMALL_CALIBRATION.save(tmp_path / "rig.json")
    args = ["--model", str(small_onnx), "--calibration", str(tmp_path / "rig.json"), "--frames", "40",
            "--warmup", "5", "--no-progress"]
    assert soak_cli.main(args) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["verdict"].startswith(("PASS: RSS", "FAIL: RSS"))
    assert err.strip().splitlines()[-1] == f"omniunet-soak: {summary['verdict']}"
    # Bounds nothing can hold: --strict turns the verdict into the exit status.
    assert soak_cli.main([*args, "--max-p99-drift", "0", "--strict"]) == 1
    assert "FAIL" in capsys.readouterr().err


def test_short_runs_take_a_shorter_warmup(small_onnx, tmp_path, capsys):
    """--frames 50 used to end in an IndexError (the default 100-frame warm-up left no window)."""
    SMALL_CALIBRATION.save(tmp_path / "rig.json")
    base = ["--model", str(small_onnx), "--calibration", str(tmp_path / "rig.json"), "--no-progress"]
    assert soak_cli.main([*base, "--frames", "50"]) == 0
    assert json.loads(capsys.readouterr().out)["segmented"] == 49
    assert soak_cli.main([*base, "--frames", "50", "--warmup", "45"]) == 2
    assert "--warmup must be 0..40 for 50 frames" in capsys.readouterr().err
