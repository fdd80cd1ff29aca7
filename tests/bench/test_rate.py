"""omniunet-bench --rate: the accounting of frames offered at a fixed rate."""

from __future__ import annotations

import json
import time

import pytest

from omniunet_bench import cli, table
from omniunet_bench.profiles import BenchError
from omniunet_bench.rate import RateRecord, offer_at_rate, summarize_rate


def test_a_rate_that_is_held():
    """20 ms of work at 4 Hz (250 ms period): every frame processed, none missed or late."""
    run = offer_at_rate(lambda k: time.sleep(0.02), rate_hz=4, duration_s=1.0)
    s = summarize_rate(run)
    assert (s["offered"], s["processed"], s["missed"], s["late"], s["failed"]) == (4, 4, 0, 0, 0)
    assert s["latency_max_ms"] >= 20 and s["jitter_std_ms"] is not None


def test_a_rate_that_is_not_held():
    """100 ms of work at 50 Hz: most frames are replaced before they start (missed); each
    offered frame is processed or missed, and the processed ones are late."""
    run = offer_at_rate(lambda k: time.sleep(0.1), rate_hz=50, duration_s=1.0)
    s = summarize_rate(run)
    assert s["offered"] == 50 and s["processed"] + s["missed"] == 50
    assert s["missed"] >= 30 and s["late"] >= s["processed"] - 1 and s["achieved_hz"] < 15


def test_failures_are_counted_not_fatal():
    def flaky(k):
        if k % 2:
            raise RuntimeError("boom")

    s = summarize_rate(offer_at_rate(flaky, rate_hz=10, duration_s=0.6))
    assert s["offered"] == 6 and s["failed"] == 3 and s["processed"] == 3


def test_refuses_nonsense():
    with pytest.raises(BenchError, match="must be positive"):
        offer_at_rate(lambda k: None, rate_hz=0, duration_s=1)
    with pytest.raises(BenchError, match="must be positive"):
        offer_at_rate(lambda k: None, rate_hz=1, duration_s=float("nan"))


def test_cli_in_process_record_and_table(small_onnx, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = cli.main(["--device", "cpu", "--model", str(small_onnx), "--rate", "5", "--duration", "1", "--json", str(out)])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    rec = RateRecord.from_dict(json.loads(out.read_text()))
    assert rc == 0 and line == rec.line() and rec.offered == 5 and rec.size == (72, 104)
    assert rec.processed + rec.missed == rec.offered and rec.path == "in-process"
    assert RateRecord.from_dict(rec.to_dict()) == rec
    (tmp_path / "rate").mkdir()
    (tmp_path / "rate" / "a.json").write_text(rec.to_json())
    rendered = table.render_rate(table.load_rate_records(tmp_path))
    assert rendered.splitlines()[2].startswith("| a.json |") and "| 72x104 fp32 | in-process (CPU) | 5 |" in rendered
    assert cli.main(["--device", "cpu", "--model", str(small_onnx), "--rate", "-1"]) == 1
    assert "must be positive" in capsys.readouterr().err
