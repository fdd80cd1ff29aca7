"""The typed benchmark records (``omniunet_bench.records``) against the JSON they replace.

Golden files under ``data/golden/`` were written by the code before the records were typed
(the dict-building ``run_benchmark`` and ``format_table``):

- ``<record>.txt``: ``format_table`` of each record under ``benchmarks/results/`` and of the
  made-up variants under ``data/records/`` (paper ratios, a mismatched GPU host, no baseline,
  no projection, ...);
- ``render_results.md`` / ``render_variants.md``: ``table.render`` of each directory;
- ``run_<case>.json`` / ``run_<case>.txt``: the record and table of ``run_benchmark`` on the
  fake workers of :mod:`fake_workers` (``created`` fixed).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from omniunet_bench import bench, cli, table
from omniunet_bench.host import Host
from omniunet_bench.records import (
    SCHEMA, Baseline, BenchRecord, Memory, Pipeline, ProjectionUnavailable, Ratio, Ratios, Roofline, Summary,
)

from .fake_workers import CASES, CREATED, DATA, fake_run, install

HERE = Path(__file__).parent
GOLDEN = HERE / "data" / "golden"
RESULTS = bench.RESULTS
VARIANTS = HERE / "data" / "records"
RECORDED = sorted(RESULTS.glob("*.json"))
ALL = RECORDED + sorted(VARIANTS.glob("*.json"))
#: The records whose text output was captured from the code before the typed records (the
#: byte-identity proof); records made later have no golden text and are not compared.
GOLDEN_RECORDS = [p for p in ALL if (GOLDEN / f"{p.stem}.txt").exists()]


def test_results_are_there():
    assert len(RECORDED) >= 3 and len(ALL) >= 6


@pytest.mark.parametrize("path", ALL, ids=lambda p: p.name)
def test_round_trip_is_exact(path):
    text = path.read_text()
    rec = BenchRecord.from_json(text)
    assert rec.to_dict() == json.loads(text)
    assert rec.to_json() == text  # same keys, nesting, key order and value types (1 vs 1.0)
    assert BenchRecord.from_dict(rec.to_dict()) == rec


@pytest.mark.parametrize("path", GOLDEN_RECORDS, ids=lambda p: p.name)
def test_format_table_is_byte_identical(path):
    assert bench.format_table(BenchRecord.from_json(path.read_text())) == (GOLDEN / f"{path.stem}.txt").read_text()


@pytest.mark.parametrize(("directory", "golden"), [(RESULTS, "render_results.md"), (VARIANTS, "render_variants.md")])
def test_readme_table_is_byte_identical(directory, golden):
    records = [(n, r) for n, r in table.load_records(directory) if (GOLDEN / f"{Path(n).stem}.txt").exists()]
    assert table.render(records) + "\n" == (GOLDEN / golden).read_text()


def test_readme_table_is_current():
    readme = (RESULTS.parent / "README.md").read_text()
    between = readme[readme.index(table.BEGIN) + len(table.BEGIN) + 1: readme.index(table.END)]
    assert between == table.render(table.load_records(RESULTS)) + "\n"


@pytest.mark.parametrize("case", CASES)
def test_run_benchmark_record_and_table_unchanged(case, monkeypatch, tmp_path):
    rec = fake_run(bench, case, monkeypatch.setattr)
    assert isinstance(rec, BenchRecord)
    d = rec.to_dict()
    assert d["created"] != CREATED
    d["created"] = CREATED
    assert json.dumps(d, indent=2) + "\n" == (GOLDEN / f"run_{case}.json").read_text()
    assert bench.format_table(rec) == (GOLDEN / f"run_{case}.txt").read_text()
    assert BenchRecord.from_json(rec.to_json()) == rec
    assert bench.write_record(rec, tmp_path / "r.json").read_text() == rec.to_json()


def test_run_benchmark_typed_parts(monkeypatch):
    rec = fake_run(bench, "cpu_all_sides", monkeypatch.setattr)
    assert isinstance(rec.ours, Summary) and isinstance(rec.control, Summary)
    assert isinstance(rec.baseline, Baseline)
    assert rec.baseline.kind == "torch eager fp32" and rec.baseline.device == "cpu"
    assert isinstance(rec.pipeline, Pipeline) and list(rec.pipeline.stages) == ["register", "normalise", "infer",
                                                                                  "postprocess", "total"]
    assert isinstance(rec.projection, Roofline) and isinstance(rec.memory, Memory)
    assert list(rec.ratios) == [Ratio.OURS_OVER_BASELINE, Ratio.CONTROL_OVER_BASELINE, Ratio.PIPELINE_OVER_BARE]
    assert rec.memory.baseline.peak_rss_mb == 700.25 and rec.memory.baseline.gpu_peak_mb is None
    assert rec.protocol.interleaved == ("ours", "baseline", "control", "onnxruntime-cpu", "pipeline")
    rec = fake_run(bench, "cpu_int8_ours_only", monkeypatch.setattr)
    assert rec.baseline is None and rec.control is None and rec.pipeline is None and rec.memory.baseline is None
    assert isinstance(rec.projection, ProjectionUnavailable) and "int8" in rec.projection.reason
    assert len(rec.ratios) == 0 and rec.ratios.to_dict() == {}


def test_baseline_worker_is_stopped_and_named(monkeypatch):
    """Every worker is stopped; the baseline's report comes from the baseline, not the control."""
    started = []
    rec = fake_run(bench, "cpu_all_sides", monkeypatch.setattr)
    orig = bench.start_torch

    def spy(*a, **k):
        w = orig(*a, **k)
        started.append(w)
        if k.get("name") == "control":
            w.info = {"peak_rss_mb": 1.0, "gpu_peak_mb": 2.0, "device": "cpu"}
        return w

    monkeypatch.setattr(bench, "start_torch", spy)
    again = bench.measure(bench.load_profile("cpu"), bench.Options(model=Path("x.onnx"), baseline="torch", control=True,
                                                                   iterations=2, warmup=0, settle_s=0.0))
    assert [w.name for w in started] == ["torch", "control"] and all(w.stopped for w in started)
    assert again.baseline_info["peak_rss_mb"] == 700.25 == rec.memory.baseline.peak_rss_mb


def test_ratio_names_defined_once():
    keys = [r.key for r in Ratio]
    assert len(set(keys)) == len(keys) == 5 and len({r.text for r in Ratio}) == 5
    assert Ratio.from_key("ours_mean_over_paper") is Ratio.OURS_MEAN_OVER_PAPER
    with pytest.raises(ValueError, match="unknown ratio"):
        Ratio.from_key("nope")
    r = Ratios({Ratio.PIPELINE_OVER_BARE: 1.5, Ratio.OURS_OVER_BASELINE: 0.5})
    assert list(r.to_dict()) == ["pipeline_over_bare_median_pair", "ours_over_baseline_median_pair"]  # as measured
    assert Ratio.OURS_OVER_BASELINE in r and r.get(Ratio.CONTROL_OVER_BASELINE) is None
    # The README's schema table names every ratio.
    readme = (RESULTS.parent / "README.md").read_text()
    assert all(f"`{k}`" in readme for k in keys)


def test_from_dict_refuses_what_it_does_not_know():
    d = json.loads(RECORDED[0].read_text())
    with pytest.raises(ValueError, match="schema"):
        BenchRecord.from_dict({**d, "schema": "omniunet-bench/2"})
    with pytest.raises(ValueError, match="keys"):
        BenchRecord.from_dict({**d, "extra": 1})
    with pytest.raises(ValueError, match="unknown ratio"):
        BenchRecord.from_dict({**d, "ratios": {"made_up": 1.0}})
    with pytest.raises(TypeError):
        BenchRecord.from_dict({**d, "ours": {**d["ours"], "median_ms": 1.0}})
    assert BenchRecord.schema == SCHEMA == bench.SCHEMA == "omniunet-bench/1"


def _cli(monkeypatch, *extra):
    install(bench, "cpu_all_sides", monkeypatch.setattr)
    monkeypatch.setattr(cli, "detect_host", lambda: Host("Test CPU", 4))
    monkeypatch.chdir(DATA)
    return cli.main(["--device", "cpu", "--model", "tiny.onnx", "--baseline", "torch", "--control", "--pipeline",
                     "--iterations", "5", "--warmup", "2", "--settle", "0", *extra])


def test_cli_prints_the_table(monkeypatch, capsys):
    assert _cli(monkeypatch) == 0
    out = capsys.readouterr().out
    golden = (GOLDEN / "run_cpu_all_sides.txt").read_text()
    assert out == golden + "\n"


def test_cli_writes_the_json(monkeypatch, tmp_path, capsys):
    assert _cli(monkeypatch, "--json", str(tmp_path / "r.json")) == 0
    rec = BenchRecord.from_json((tmp_path / "r.json").read_text())
    assert rec.to_json() == (tmp_path / "r.json").read_text()
    assert rec.command[:3] == ("omniunet-bench", "--device", "cpu")
