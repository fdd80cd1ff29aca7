"""``omniunet-check``'s JSON says which backend ran and, under ``device=auto``, how it was
chosen; the logits come from the backend under test itself (no second session)."""

from __future__ import annotations

import importlib.util
import json

import pytest

from omniunet_edge.backends import choice
from omniunet_edge.cli.check import main
from omniunet_edge.providers import CPU


def _check(capsys, *argv, rc: int) -> dict:
    got = main([str(a) for a in argv])
    out = capsys.readouterr()
    assert got == rc, out.out + out.err
    return json.loads(open(argv[argv.index("--json") + 1]).read())


def test_an_explicit_device_reports_onnxruntime_and_its_options(small_onnx, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    d = _check(capsys, small_onnx, "--device", "cpu", "--iterations", "1", "--json", tmp_path / "c.json",
               rc=3)  # its own reference on the CPU provider: not verified
    assert d["providers"]["backend"] == "onnxruntime" and d["providers"]["auto_choice"] is None
    assert d["providers"]["options"] == {CPU: {}} and "logits_session" not in d["providers"]
    assert d["summary"]["max_dlogit"] == 0.0  # the logits are the session's own


@pytest.mark.skipif(importlib.util.find_spec("openvino") is None, reason="OpenVINO is not installed")
def test_auto_writes_its_choice_and_figures(tmp_path, capsys, monkeypatch, small_config):
    """Where OpenVINO passes its gate on the model, the check's JSON carries the measured
    choice (the timing seam makes OpenVINO the faster) and the figures OpenVINO's run gave
    against the CPU reference."""
    from omniunet_edge.backends.openvino import OpenVINOBackend
    from omniunet_edge.errors import ProviderError
    from omniunet_export.exporter import export_onnx

    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    model = export_onnx(None, tmp_path / "untrained.onnx", height=72, width=104, untrained=True,
                        untrained_config=small_config, verify=False)
    try:
        OpenVINOBackend(model)
    except ProviderError as exc:
        pytest.skip(f"OpenVINO refuses this model on this host: {exc}")
    monkeypatch.setattr(choice, "measure", lambda backends, runs=3: {
        n: [5.0] * runs if n == "openvino" else [9.0] * runs for n in backends})
    d = _check(capsys, model, "--device", "auto", "--iterations", "1", "--json", tmp_path / "c.json",
               rc=1)  # UNTRAINED: never fit to fly, whatever the figures
    p = d["providers"]
    assert p["backend"] == "openvino" and p["session"] == ["OpenVINO:CPU"]
    assert p["auto_choice"]["chosen"] == "openvino" and p["auto_choice"]["source"] == "measured"
    assert p["auto_choice"]["figures"]["onnxruntime"]["median_ms"] == 9.0
    assert p["options"]["OpenVINO:CPU"]["INFERENCE_PRECISION_HINT"] == "f32"
    crit = {c["name"]: c["status"] for c in d["criteria"]}
    assert d["summary"]["agreement"]["mean"] >= 0.999 and crit["agreement"] == "passed"  # measured: OpenVINO vs CPU
    assert d["verdict"] == "not fit" and [c.split(":")[0] for c in d["failed"]] == ["trained"]


def test_backend_flag_without_openvino_is_one_line(small_onnx, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "openvino", None)
    assert main([str(small_onnx), "--backend", "openvino", "--iterations", "1"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("backend 'openvino' needs OpenVINO, which is not installed (pip install '.[openvino]' in the"
                        " omniunet-edge checkout (the openvino package))") and "\n" not in err
    with pytest.raises(SystemExit) as exc:
        main([str(small_onnx), "--backend", "tvm"])
    assert exc.value.code == 2
