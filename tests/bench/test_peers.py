"""omniunet-bench --peer: OpenVINO beside ours on the same file, or one line where absent."""

from __future__ import annotations

import importlib.util
import json

import pytest

from omniunet_bench import bench, cli, peers
from omniunet_bench.host import Host
from omniunet_bench.profiles import load_profile
from omniunet_bench.records import BenchRecord


def test_skip_path_is_one_line(small_onnx, monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(peers.importlib.util, "find_spec", lambda name: None if name == "openvino" else object())
    out = tmp_path / "r.json"
    rc = cli.main(["--device", "cpu", "--model", str(small_onnx), "--peer", "openvino", "--iterations", "1",
                   "--warmup", "0", "--settle", "0", "--json", str(out)])
    err = capsys.readouterr()
    assert rc == 0
    assert ("omniunet-bench: peer openvino skipped: OpenVINO is not installed (pip install '.[openvino]' in the omniunet-edge checkout)"
            in err.err.splitlines())
    rec = BenchRecord.from_json(out.read_text())
    assert rec.peers[0].skipped.startswith("OpenVINO is not installed") and rec.peers[0].stats is None
    assert rec.protocol.interleaved == ("ours",)
    assert BenchRecord.from_json(rec.to_json()) == rec


def test_records_without_peers_are_unchanged():
    """The key is only written when there are peers: old records round-trip byte for byte."""
    from pathlib import Path

    paths = sorted((Path(bench.__file__).parent.parent / "results").glob("*.json"))
    assert paths
    for path in paths:
        text = path.read_text()
        rec = BenchRecord.from_json(text)
        assert rec.to_json() == text and ("peers" in json.loads(text)) == bool(rec.peers)
    assert any(not BenchRecord.from_json(p.read_text()).peers for p in paths)  # the records made before peers


def test_unknown_peer():
    assert not peers.peer_status("tvm").available and "unknown peer" in peers.peer_status("tvm").reason


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="OpenVINO is not installed here")
def test_openvino_beside_ours(small_onnx):
    opts = bench.Options(model=small_onnx, iterations=2, warmup=1, settle_s=0.0, peers=("openvino-f32", "openvino"))
    rec = bench.run_benchmark(load_profile("cpu"), Host("test CPU", 2), opts, ["--device", "cpu"])
    assert rec.protocol.interleaved == ("ours", "openvino-f32", "openvino")
    f32, default = rec.peers
    # untrained weights leave near-ties, so a few labels flip between two FP32 engines
    assert f32.precision == "f32" and f32.label_agreement > 0.9 and f32.stats.n == 2
    assert 0.0 < default.label_agreement <= 1.0 and default.ours_over_peer_median_pair > 0
    text = bench.format_table(rec)
    assert "peer: openvino-f32 (here)" in text and "label agreement with ours" in text


def test_runtime_openvino_peer_skips_without_the_provider(small_onnx, monkeypatch, capsys, tmp_path):
    """``--peer ort-openvino`` is the runtime's device="openvino"; with the plain onnxruntime
    wheel it is skipped with one line naming the wheel to install."""
    from omniunet_edge import providers

    if providers.OPENVINO in providers.available_providers():
        pytest.skip("this onnxruntime has the OpenVINO provider")
    out = tmp_path / "r.json"
    rc = cli.main(["--device", "cpu", "--model", str(small_onnx), "--peer", "ort-openvino", "--iterations", "1",
                   "--warmup", "0", "--settle", "0", "--json", str(out)])
    assert rc == 0
    assert ("omniunet-bench: peer ort-openvino skipped: this onnxruntime has no OpenVINOExecutionProvider (install"
            " onnxruntime-openvino in place of onnxruntime (x86 Linux or Windows))") in capsys.readouterr().err.splitlines()
    peers_ = {p.name: p for p in BenchRecord.from_json(out.read_text()).peers}
    assert peers_["ort-openvino"].stats is None and peers_["onnxruntime-cpu"].stats is not None  # the CLI adds the ORT CPU row


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="OpenVINO is not installed here")
def test_the_runtimes_openvino_backend_runs_or_is_refused_and_the_run_goes_on(small_onnx, tmp_path, capsys):
    """``--peer runtime-openvino`` is the runtime's own backend, parity gate included: on the
    rule-weight model OpenVINO's f32 differs from ONNX Runtime's on some hosts (refused: the
    peer is skipped with the gate's line) and not on others (it runs, labels ours)."""
    out = tmp_path / "r.json"
    rc = cli.main(["--device", "cpu", "--model", str(small_onnx), "--peer", "runtime-openvino", "--iterations", "1",
                   "--warmup", "0", "--settle", "0", "--json", str(out)])
    assert rc == 0
    ref, peer = BenchRecord.from_json(out.read_text()).peers  # the CLI's ONNX Runtime CPU row first
    assert ref.name == "onnxruntime-cpu" and peer.name == "runtime-openvino"
    if peer.skipped is not None:
        assert peer.skipped.startswith(f"refused: backend 'openvino' (f32) refused: OpenVINO's results on"
                                       f" {small_onnx.name} differ from ONNX Runtime CPU's")
        assert f"omniunet-bench: peer runtime-openvino skipped: {peer.skipped}" in capsys.readouterr().err.splitlines()
    else:
        assert peer.precision == "f32" and peer.label_agreement >= 0.999 and peer.stats.n == 1


def test_ours_is_what_auto_runs_beside_an_onnxruntime_cpu_row(small_onnx, tmp_path, monkeypatch):
    """The harness's ours is ``device="auto"``'s choice, named with its engine and precision;
    the ONNX Runtime CPU provider is a row of its own, whose labels every agreement is
    measured against (itself: 100 %); the record round-trips with what ours ran."""
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    opts = bench.Options(model=small_onnx, iterations=2, warmup=1, settle_s=0.0, reference_row=True)
    rec = bench.run_benchmark(load_profile("cpu"), Host("test CPU", 2), opts, ["--device", "cpu"])
    assert rec.protocol.interleaved == ("ours", "onnxruntime-cpu")
    (ref,) = rec.peers
    assert ref.name == "onnxruntime-cpu" and ref.label_agreement == 1.0 and ref.precision == "fp32"
    oe = rec.ours_engine
    assert oe.engine in ("onnxruntime", "openvino") and oe.reference == "onnxruntime-cpu"
    assert oe.label_agreement is not None and 0.0 < oe.label_agreement <= 1.0
    if oe.engine == "onnxruntime":
        assert oe.label_agreement == 1.0 and oe.precision == "fp32"
    text = bench.format_table(rec)
    assert f"ours ran {oe.engine} {oe.precision} (device='auto': " in text
    assert "label agreement with ONNX Runtime CPU 100.00 %" in text
    assert BenchRecord.from_json(rec.to_json()) == rec and json.loads(rec.to_json())["ours_engine"]["engine"] == oe.engine
