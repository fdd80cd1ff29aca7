"""The backends behind the Segmenter's seam: OpenVINO's own runtime beside ONNX Runtime, its
parity and precision gates, and ``device="auto"``'s measured choice.

The OpenVINO tests run on the real ``openvino`` package (``scripts/setup`` installs the
extra) and skip with a reason where it is absent. The timing of the choice is replaced by a
seam (``choice.measure``): the contract is what is chosen from which figures, where it is
recorded, and that a second load re-uses it; no test depends on this host's speeds.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from omniunet_edge import contract
from omniunet_edge.backends import BACKENDS, choice, installed_backends, onnxrt, open_backend
from omniunet_edge.backends.base import seeded_feeds
from omniunet_edge.backends.onnxrt import OnnxRuntimeBackend
from omniunet_edge.backends.openvino import OpenVINOBackend, openvino_plan
from omniunet_edge.backends.parity import REDUCED_MIN_AGREEMENT, Parity
from omniunet_edge.contract import sha256_file
from omniunet_edge.errors import ModelError, ProviderError
from omniunet_edge.providers import CPU, CUDA, OpenVINOConfig, openvino_options
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_SIZE

needs_openvino = pytest.mark.skipif(importlib.util.find_spec("openvino") is None,
                                    reason="OpenVINO is not installed (pip install '.[openvino]')")


@pytest.fixture(scope="module")
def untrained_onnx(tmp_path_factory, small_config):
    """The reduced architecture with seeded timm-init weights at SMALL_SIZE: a graph
    OpenVINO computes as ONNX Runtime does (the rule-weight ``small_onnx`` it does not)."""
    from omniunet_export.exporter import export_onnx

    h, w = SMALL_SIZE
    return export_onnx(None, tmp_path_factory.mktemp("untrained") / "untrained.onnx", height=h, width=w,
                       untrained=True, untrained_config=small_config, verify=False)


@pytest.fixture(scope="module")
def untrained_recorded(tmp_path_factory, small_config):
    """``untrained_onnx``'s network exported with three recorded frames (``--evidence-frames``)."""
    from omniunet_export.exporter import export_onnx

    from tests.conftest import write_frames

    root = tmp_path_factory.mktemp("recorded")
    h, w = SMALL_SIZE
    return export_onnx(None, root / "recorded.onnx", height=h, width=w, untrained=True, untrained_config=small_config,
                       verify=False, evidence_frames=write_frames(root / "frames", (70, 71, 72)))


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OMNIUNET_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _openvino_or_skip(path, **kw) -> OpenVINOBackend:
    """An OpenVINO backend of ``path``, or a skip where OpenVINO refuses it on this host
    (its f32 kernels differ by host; the gate's refusal is tested on its own below)."""
    try:
        return OpenVINOBackend(path, **kw)
    except ProviderError as exc:
        pytest.skip(f"OpenVINO refuses this model on this host: {exc}")


# -- pure: the plan, the table, the gates ------------------------------------------------------

def test_openvino_plan_is_f32_latency_cached_without_openvino(small_onnx, cache, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # the plan is file work only
    plan = openvino_plan(small_onnx, OpenVINOConfig(), threads=3, flush_denormals=True)
    assert plan.properties == {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": "3",
                               "INFERENCE_PRECISION_HINT": "f32",
                                 "CACHE_DIR": str(cache / "openvino" / "compiled-f32" / sha256_file(small_onnx)[:16])}
    # one folder per precision and model: the verified compile's blobs are this model's only
    assert plan.device == "CPU" and plan.cache_dir == cache / "openvino" / "compiled-f32" / sha256_file(small_onnx)[:16]
    assert plan.metadata["omniunet.precision"] == "fp32"
    # OpenVINO's blob cache does not key on the precision hint: each precision has its own folder
    assert openvino_plan(small_onnx, OpenVINOConfig(precision="bf16")).cache_dir.parent == cache / "openvino" / "compiled-bf16"
    off = openvino_plan(small_onnx, OpenVINOConfig(model_cache=False, precision="bf16"), threads=1)
    assert "CACHE_DIR" not in off.properties and "CPU_DENORMALS_OPTIMIZATION" not in off.properties
    assert off.properties["INFERENCE_PRECISION_HINT"] == "bf16"
    with pytest.raises(ProviderError, match="OpenVINO precision must be one of f32, bf16, f16, got 'int4'"):
        openvino_plan(small_onnx, OpenVINOConfig(precision="int4"))
    foreign = cache.parent / "foreign.onnx"
    foreign.write_bytes(b"not an onnx file")
    with pytest.raises(ModelError, match="cannot read the metadata of"):
        openvino_plan(foreign, OpenVINOConfig())


def test_reduced_precision_never_goes_through_onnxruntimes_provider():
    with pytest.raises(ProviderError, match="OpenVINO precision 'bf16' needs backend='openvino'"):
        openvino_options(OpenVINOConfig(precision="bf16"), 2)


def test_the_gates():
    """f32: the contract's parity rule (logits and 99.9 % labels); bf16/f16: labels alone,
    at the FP16 export's 99.5 %."""
    assert Parity(1e-4, 1.0, True, "parity").passed
    assert not Parity(0.4, 1.0, False, "parity").passed
    assert not Parity(0.0, 0.998, True, "parity").passed
    assert Parity(0.4, REDUCED_MIN_AGREEMENT, False, "agreement").passed
    assert not Parity(0.0, 0.994, True, "agreement").passed
    assert Parity(float("nan"), 0.2, False, "agreement").to_dict()["passed"] is False


def test_one_table_of_backends():
    assert list(BACKENDS) == ["onnxruntime", "openvino"]
    assert BACKENDS["openvino"].load() is OpenVINOBackend and BACKENDS["onnxruntime"].load() is OnnxRuntimeBackend
    from omniunet_edge.session import ModelSession

    assert ModelSession is OnnxRuntimeBackend


# -- ONNX Runtime only: nothing changes ---------------------------------------------------------

def test_without_openvino_auto_is_onnxruntime_unchanged(small_onnx, cache, monkeypatch):
    monkeypatch.setitem(sys.modules, "openvino", None)  # import openvino raises ImportError
    monkeypatch.setattr(choice, "measure", _must_not_measure)
    assert installed_backends() == ["onnxruntime"]
    seg = Segmenter(small_onnx, device="auto")
    assert type(seg.session) is OnnxRuntimeBackend and seg.providers == [CPU] and seg.session.selection is None
    assert not (cache / "openvino").exists()
    with pytest.raises(ProviderError) as err:
        Segmenter(small_onnx, backend="openvino")
    assert str(err.value) == ("backend 'openvino' needs OpenVINO, which is not installed (pip install '.[openvino]'"
                              " in the omniunet-edge checkout (the openvino package))")


def test_a_gpu_host_keeps_onnxruntime_without_measuring(small_onnx, cache, monkeypatch):
    """Where ONNX Runtime would run CUDA (or TensorRT) first, auto is its own order: here
    the CPU build is told CUDA exists; the session drops it and runs on the CPU, and no
    other backend is compiled or timed."""
    monkeypatch.setattr(onnxrt, "available_providers", lambda: [CUDA, CPU])
    monkeypatch.setattr(choice, "measure", _must_not_measure)
    monkeypatch.setattr(choice, "choose", _must_not_measure)
    b = open_backend(small_onnx, "auto")
    assert type(b) is OnnxRuntimeBackend and b.providers_requested == [CUDA, CPU] and b.selection is None


def test_explicit_device_or_backend_is_never_measured(small_onnx, cache, monkeypatch):
    monkeypatch.setattr(choice, "measure", _must_not_measure)
    assert type(open_backend(small_onnx, "cpu")) is OnnxRuntimeBackend
    assert type(open_backend(small_onnx, "auto", "onnxruntime")) is OnnxRuntimeBackend
    with pytest.raises(ProviderError, match="device must be 'auto' or 'cpu', got 'cuda'"):
        open_backend(small_onnx, "cuda", "openvino")


def _must_not_measure(*args, **kwargs):
    raise AssertionError("measured where it must not")


# -- real OpenVINO --------------------------------------------------------------------------------

@needs_openvino
def test_openvino_backend_gives_onnxruntimes_outputs(untrained_onnx, cache):
    ov = _openvino_or_skip(untrained_onnx)
    cpu = OnnxRuntimeBackend(untrained_onnx, "cpu")
    assert ov.providers == ["OpenVINO:CPU"] and ov.precision == "f32" and ov.size == SMALL_SIZE
    assert ov.parity.gate == "parity" and ov.parity.passed
    image, mods = seeded_feeds(SMALL_SIZE, seed=5)
    labels, conf = ov.run(image, mods)
    assert labels.dtype == np.uint8 and labels.shape == (1, *SMALL_SIZE) and conf.dtype == np.float32
    assert ov.output_fault(labels, conf) is None
    assert np.mean(labels == cpu.run(image, mods)[0]) >= contract.PARITY_MIN_AGREEMENT
    out = ov.run(image, mods, outputs=[contract.OUTPUT_LOGITS])
    assert list(out) == [contract.OUTPUT_LOGITS]
    assert out[contract.OUTPUT_LOGITS].shape == contract.logits_shape(*SMALL_SIZE, ov.info.n_classes)
    assert ov.warmup() > 0
    assert any((cache / "openvino").iterdir())  # the compiled model, cached


@needs_openvino
def test_openvino_leaves_the_callers_floats_alone(untrained_onnx, cache):
    """Denormal flushing asked for: the caller's own thread still computes with denormals
    (OpenVINO's CPU_DENORMALS_OPTIMIZATION would set FTZ/DAZ on it: a 1e-320 focal length then
    read as 0 in the calibration's checks)."""
    from omniunet_edge.backends.openvino import OpenVINOBackend

    tiny = float("1e-320")
    assert tiny * 1.0 != 0.0
    try:
        ov = OpenVINOBackend(untrained_onnx, flush_denormals=True)
    except ProviderError as exc:
        pytest.skip(f"OpenVINO refuses this model on this host: {exc}")
    ov.run(*seeded_feeds(SMALL_SIZE, seed=5))
    assert tiny * 1.0 != 0.0 and "CPU_DENORMALS_OPTIMIZATION" not in ov.plan.properties


_SIGNAL_AFTER_TWO_BACKENDS = """
import gc, os, signal, sys, time
from omniunet_edge.backends.openvino import OpenVINOBackend, core
from omniunet_edge.providers import OpenVINOConfig
cfg = OpenVINOConfig(model_cache=False)
a = OpenVINOBackend(sys.argv[1], openvino=cfg)
b = OpenVINOBackend(sys.argv[1], openvino=cfg)
del a; gc.collect()  # dropped in the order they were made, as device="auto" or a reload does
del b; gc.collect()
caught = []
signal.signal(signal.SIGINT, lambda *_: caught.append(1))
os.kill(os.getpid(), signal.SIGINT)
time.sleep(0.2)
print("signal handled" if caught else "signal lost", core() is core())
"""


@needs_openvino
def test_a_signal_after_two_backends_is_handled(untrained_onnx, cache):
    """Two OpenVINO backends made and dropped in that order, then a signal: the process runs
    its handler and goes on (with a ``Core`` per compile, OpenVINO 2026.5 left the thread on
    an unmapped alternate signal stack and the signal killed it with SIGSEGV)."""
    import subprocess

    r = subprocess.run([sys.executable, "-c", _SIGNAL_AFTER_TWO_BACKENDS, str(untrained_onnx)],
                       capture_output=True, text=True, timeout=300)
    if r.returncode == 0 and "refused" in r.stderr:
        pytest.skip("OpenVINO refuses this model on this host")
    assert (r.returncode, r.stdout.strip()) == (0, "signal handled True"), r.stderr[-2000:]


@needs_openvino
def test_openvino_is_refused_where_it_disagrees(untrained_onnx, small_onnx, cache):
    """The parity check refuses a compiled model whose results differ from the CPU
    provider's: here the reference is another network of the same size (the rule-weight
    export), so they differ on every host."""
    reference = OnnxRuntimeBackend(small_onnx, "cpu")
    with pytest.raises(ProviderError) as err:
        OpenVINOBackend(untrained_onnx, reference=reference)
    msg = str(err.value)
    assert msg.startswith(f"backend 'openvino' (f32) refused: OpenVINO's results on {untrained_onnx.name} differ"
                          " from ONNX Runtime CPU's on a seeded frame (max |dlogit| ")
    assert msg.endswith("it needs |dlogit| <= 0.001 + 0.001*|logit| and >= 99.9 %); use backend='onnxruntime'")
    assert "\n" not in msg


@needs_openvino
@pytest.mark.parametrize("precision", ["bf16", "f16"])
def test_a_reduced_precision_is_explicit_and_gated(untrained_onnx, untrained_recorded, cache, precision):
    """bf16/f16 only where asked, on a device that offers it, and judged only on frames the
    export recorded (never one seeded frame): labels against the FP32 graph's there at the
    FP16 export's 99.5 %; the default is f32 whatever OpenVINO's own default on this CPU."""
    import openvino as ov

    with pytest.raises(ProviderError) as err:
        OpenVINOBackend(untrained_onnx, openvino=OpenVINOConfig(precision=precision))
    assert str(err.value) == (f"backend 'openvino' ({precision}) refused: a reduced precision is judged on frames that"
                              " carry information, never on one seeded frame, and the export of untrained.onnx"
                              " recorded no frames (export it with --evidence-frames DIR); use precision='f32'")
    caps = ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    _openvino_or_skip(untrained_recorded)  # the f32 blob in the cache first: it must not be loaded at bf16
    try:
        b = OpenVINOBackend(untrained_recorded, openvino=OpenVINOConfig(precision=precision))
    except ProviderError as exc:
        msg = str(exc)
        if {"bf16": "BF16", "f16": "FP16"}[precision] not in caps:
            assert msg.startswith(f"OpenVINO precision {precision} refused: the CPU device here does not offer it")
        else:
            assert msg.startswith(f"backend 'openvino' ({precision}) refused: OpenVINO's results on"
                                  f" {untrained_recorded.name} differ from the FP32 graph's on the frames its export"
                                  " recorded (")
            assert msg.endswith("it needs >= 99.5 % of labels equal to the FP32 graph's on the frames the export"
                                " recorded); use backend='onnxruntime'")
        return
    assert b.parity.gate == "recorded" and b.parity.frames == 3 and b.parity.need == REDUCED_MIN_AGREEMENT
    assert b.parity.passed and b.precision == precision


@needs_openvino
@pytest.mark.parametrize("faster", ["openvino", "onnxruntime"])
def test_auto_takes_the_faster_and_records_it(untrained_onnx, cache, monkeypatch, faster):
    _openvino_or_skip(untrained_onnx)  # this host's OpenVINO passes the gate on the model
    calls = []

    def measure(backends, runs=choice.CHOICE_RUNS):
        calls.append(sorted(backends))
        return {name: [12.0, 10.0, 11.0, 30.0, 11.0] if name == faster else [20.0, 21.0, 22.0, 20.5, 25.0]
                for name in backends}

    monkeypatch.setattr(choice, "measure", measure)
    seg = Segmenter(untrained_onnx, device="auto")
    assert seg.session.name == faster and calls == [["onnxruntime", "openvino"]]
    sel = seg.session.selection
    assert sel["source"] == "measured" and sel["chosen"] == faster and sel["figures"][faster]["min_ms"] == 10.0
    assert sel["figures"][faster]["median_ms"] == 11.0
    assert sel["reason"] == f"{faster} was faster: fastest run 10.0 ms against 20.0 ms of 5"
    rec = json.loads(open(sel["record"]).read())
    assert rec["sha256"] == sha256_file(untrained_onnx) and rec["chosen"] == faster
    assert rec["host"] == choice.host_identity(rec["host"]["threads"], "f32")
    assert sel["record"].startswith(str(cache / "openvino" / "choices"))

    monkeypatch.setattr(choice, "measure", _must_not_measure)
    again = Segmenter(untrained_onnx, device="auto").session
    assert again.name == faster and again.selection["source"] == "record"

    open(sel["record"], "w").write("{not json")  # a damaged record is measured again, not trusted
    monkeypatch.setattr(choice, "measure", measure)
    assert Segmenter(untrained_onnx, device="auto").session.selection["source"] == "measured" and len(calls) == 2


@needs_openvino
def test_a_near_tie_keeps_onnxruntime(untrained_onnx, cache, monkeypatch):
    """OpenVINO's fastest run 3 % below ONNX Runtime's: within the margin, the reference
    engine stays (a tie measured on a busy host flipped from one load to the next)."""
    _openvino_or_skip(untrained_onnx)
    monkeypatch.setattr(choice, "measure", lambda backends, runs=choice.CHOICE_RUNS: {
        "onnxruntime": [10.0, 10.5, 11.0, 10.2, 10.1], "openvino": [9.7, 9.8, 12.0, 9.9, 10.0]})
    sel = Segmenter(untrained_onnx, device="auto").session.selection
    assert sel["chosen"] == "onnxruntime"
    assert sel["reason"] == "onnxruntime kept: openvino's fastest run 9.7 ms is within 5 % of 10.0 ms"


def test_the_record_is_keyed_by_what_the_figures_depend_on(tmp_path):
    (tmp_path / "proc").mkdir()
    (tmp_path / "proc/cpuinfo").write_text("model name\t: Some Xeon\nflags\t\t: sse avx2 avx512f amx_tile\n")
    host = choice.host_identity(2, "f32", root=tmp_path)
    assert host["cpu"] == "Some Xeon" and host["flags"] == ["avx2", "avx512f", "amx_tile"] and host["threads"] == 2
    keys = {choice.host_key(host), choice.host_key({**host, "threads": 4}), choice.host_key({**host, "flags": []}),
            choice.host_key({**host, "openvino_precision": "bf16"}), choice.host_key({**host, "openvino": "other"})}
    assert len(keys) == 5


@needs_openvino
def test_auto_keeps_onnxruntime_where_openvino_is_refused(untrained_onnx, small_onnx, cache, monkeypatch):
    """A refused OpenVINO (a reference of another network stands in for disagreement) is
    never timed: ONNX Runtime runs, and the record says why."""
    real = OpenVINOBackend.__init__

    def against_another_network(self, path, device="auto", **kw):
        real(self, path, device, **{**kw, "reference": OnnxRuntimeBackend(small_onnx, "cpu")})

    monkeypatch.setattr(OpenVINOBackend, "__init__", against_another_network)
    monkeypatch.setattr(choice, "measure", _must_not_measure)
    b = open_backend(untrained_onnx, "auto")
    assert type(b) is OnnxRuntimeBackend and b.selection["chosen"] == "onnxruntime"
    assert b.selection["reason"].startswith("OpenVINO refused: backend 'openvino' (f32) refused:")


# -- hostile caches and installs ------------------------------------------------------------------

def _faster_openvino(backends, runs=choice.CHOICE_RUNS):
    return {name: [5.0] * runs if name == "openvino" else [9.0] * runs for name in backends}


def _host() -> dict:
    """What ``device="auto"`` keys its record by on this host (default settings)."""
    from omniunet_edge.providers import physical_cores

    return choice.host_identity(physical_cores(), "f32")


def _record_of(model) -> Path:
    """Where ``device="auto"`` records its choice for ``model`` on this host (default settings)."""
    return choice.record_path(sha256_file(model), _host(), OpenVINOConfig())


def _warnings(caplog, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and text in r.getMessage()]


def _load_bounded(fn):
    """``fn()`` in a daemon thread, waited on with a bound only a hang reaches (a FIFO read
    blocked every load before the record was read as an untrusted file)."""
    import threading

    out: dict = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["error"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(600)
    assert not t.is_alive(), "the load hung"
    if "error" in out:
        raise out["error"]
    return out["value"]


@needs_openvino
@pytest.mark.parametrize("kind,why", [
    ("fifo", "it is not a regular file (a FIFO)"),
    ("dev_zero", "it is not a regular file (a device)"),
    ("no_reason", "it lacks its reason"),
    ("not_json", "it is not JSON (JSONDecodeError"),
    ("huge", f"it is {2 * choice.RECORD_MAX_BYTES} bytes; at most {choice.RECORD_MAX_BYTES} are read"),
    ("bad_figures", "it has figures for openvino"),
])
def test_a_bad_choice_record_is_ignored_and_measured_again(untrained_onnx, cache, monkeypatch, caplog, kind, why):
    """A record that is a FIFO (it hung every load), a link to /dev/zero (read until
    MemoryError), JSON without its reason (KeyError on every load), not JSON, too big, or with
    figures that are no times: one warning naming it, a fresh measurement, and a good record
    in its place (written beside, renamed over: never through the link)."""
    _openvino_or_skip(untrained_onnx)
    monkeypatch.setattr(choice, "measure", _faster_openvino)
    path = _record_of(untrained_onnx)
    path.parent.mkdir(parents=True, exist_ok=True)
    good = {"sha256": sha256_file(untrained_onnx), "host": _host(),
            "chosen": "openvino", "figures": {n: {"min_ms": 1.0, "median_ms": 1.0, "runs_ms": [1.0]}
                                              for n in ("onnxruntime", "openvino")},
            "reason": "r", "created": "now"}
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dev_zero":
        path.symlink_to("/dev/zero")
    elif kind == "no_reason":
        path.write_text(json.dumps({k: v for k, v in good.items() if k != "reason"}))
    elif kind == "not_json":
        path.write_text("{not json")
    elif kind == "huge":
        path.write_text(" " * (2 * choice.RECORD_MAX_BYTES))
    else:
        path.write_text(json.dumps({**good, "figures": {**good["figures"], "openvino": {"min_ms": "fast"}}}))
    caplog.set_level("WARNING")
    b = _load_bounded(lambda: open_backend(untrained_onnx, "auto"))
    assert b.name == "openvino" and b.selection["source"] == "measured" and b.selection["record"] == str(path)
    ignored = _warnings(caplog, "ignoring the choice record")
    assert len(ignored) == 1 and ignored[0].startswith(f"device auto: ignoring the choice record {path}: {why}")
    assert path.is_file() and not path.is_symlink() and json.loads(path.read_text())["chosen"] == "openvino"
    caplog.clear()
    monkeypatch.setattr(choice, "measure", _must_not_measure)
    assert open_backend(untrained_onnx, "auto").selection["source"] == "record" and not _warnings(caplog, "record")


@needs_openvino
def test_the_first_measurement_is_announced_once(untrained_onnx, cache, monkeypatch, caplog):
    """The slow first load of ``device="auto"`` says, at WARNING (shown on stderr even where
    the caller configured no logging), before it starts, what it does and about how long; a
    load that finds the record says nothing of it."""
    _openvino_or_skip(untrained_onnx)
    monkeypatch.setattr(choice, "measure", _faster_openvino)
    caplog.set_level("WARNING")
    Segmenter(untrained_onnx, device="auto")
    said = _warnings(caplog, "measuring ONNX Runtime and OpenVINO")
    assert said == [f"device auto: measuring ONNX Runtime and OpenVINO on {untrained_onnx.name} once for this host"
                    " (compiles it for OpenVINO, checks OpenVINO's outputs, then times"
                    f" {1 + choice.CHOICE_RUNS} runs on each: seconds for a small graph,"
                    f" {choice.MEASURE_TIME_EXAMPLE}); the choice is recorded under {cache / 'openvino' / 'choices'}"
                    " for later loads"]
    caplog.clear()
    monkeypatch.setattr(choice, "measure", _must_not_measure)
    Segmenter(untrained_onnx, device="auto").warmup()
    assert not _warnings(caplog, "measuring")


_ANNOUNCED = """
import sys
from omniunet_edge.backends import choice, open_backend
choice.measure = lambda backends, runs=5: {n: [5.0] * runs if n == "openvino" else [9.0] * runs for n in backends}
for _ in range(2):
    print(open_backend(sys.argv[1], "auto").selection["source"])
"""


@needs_openvino
def test_the_announcement_reaches_stderr_without_logging_configured(untrained_onnx, cache):
    import subprocess

    _openvino_or_skip(untrained_onnx)
    r = subprocess.run([sys.executable, "-c", _ANNOUNCED, str(untrained_onnx)], capture_output=True, text=True,
                       timeout=600, env={**os.environ, "OMNIUNET_CACHE": str(cache)})
    assert r.returncode == 0 and r.stdout.split() == ["measured", "record"], r.stderr[-2000:]
    assert r.stderr.count("device auto: measuring ONNX Runtime and OpenVINO on untrained.onnx once") == 1, r.stderr


def _garble_cached_blob(model, cache) -> tuple[Path, bytes]:
    """Flip 100 000 bytes at 90 % of the one cached OpenVINO blob of ``model`` (weights, on
    OpenVINO 2026.5: the blob still loads and gives other logits); its path and the garbled
    bytes. Skips where this host's OpenVINO does not load the garbled blob at all (it
    recompiles a blob it finds corrupt by itself: no case to test)."""
    from omniunet_edge.backends.openvino import compile_model

    (blob,) = (cache / "openvino" / "compiled-f32").glob("*/*.blob")
    data = bytearray(blob.read_bytes())
    start = int(len(data) * 0.9)
    data[start:start + 100_000] = bytes(b ^ 0xFF for b in data[start:start + 100_000])
    blob.chmod(0o644)  # OpenVINO writes its blobs read-only
    blob.write_bytes(bytes(data))
    compiled, _ = compile_model(openvino_plan(model, OpenVINOConfig()))
    if not compiled.get_property("LOADED_FROM_CACHE"):
        pytest.skip("this host's OpenVINO does not load the garbled blob (it recompiled it by itself)")
    del compiled
    return blob, bytes(data)


@needs_openvino
def test_a_garbled_cached_blob_is_dropped_and_compiled_again(untrained_onnx, cache, monkeypatch, caplog):
    """A cached compile whose weights are garbled on disk loads and gives other logits: the
    blob is not the one the gate verified (its CRC differs), so it is dropped before the
    compile, the model compiled once from the ONNX file and checked; the measured choice goes
    on, and the next load takes the new blob from the cache without running the gate."""
    _openvino_or_skip(untrained_onnx)
    blob, garbled = _garble_cached_blob(untrained_onnx, cache)
    monkeypatch.setattr(choice, "measure", _faster_openvino)
    caplog.set_level("WARNING")
    b = open_backend(untrained_onnx, "auto")
    dropped = _warnings(caplog, "is not what the gate verified")
    assert dropped == [f"OpenVINO's compiled-model cache {blob.parent} is not what the gate verified ({blob.name}"
                       " differs): dropping its blobs and compiling untrained.onnx again from the ONNX file"]
    assert b.name == "openvino" and b.parity.passed and b.selection["chosen"] == "openvino" and not b._from_cache
    (fresh,) = blob.parent.glob("*.blob")
    assert fresh.read_bytes() != garbled and sorted(p.name for p in blob.parent.iterdir()) == sorted(
        [fresh.name, "verified.json"])
    caplog.clear()
    caplog.set_level("INFO", logger="omniunet_edge")  # a CLI test earlier in the run may have set that logger's level
    again = OpenVINOBackend(untrained_onnx)
    assert again._from_cache and again.parity.passed
    assert any("the compile its gate verified" in r.getMessage() for r in caplog.records)


@needs_openvino
def test_a_refusal_after_the_fresh_compile_is_real(untrained_onnx, small_onnx, cache, caplog):
    """With a garbled blob in the cache and a model that fails parity anyway (a reference of
    another network stands in), the fresh compile fails too: that refusal is raised."""
    _openvino_or_skip(untrained_onnx)
    _garble_cached_blob(untrained_onnx, cache)
    caplog.set_level("WARNING")
    with pytest.raises(ProviderError) as err:
        OpenVINOBackend(untrained_onnx, reference=OnnxRuntimeBackend(small_onnx, "cpu"))
    assert str(err.value).startswith("backend 'openvino' (f32) refused: OpenVINO's results on untrained.onnx differ")
    assert len(_warnings(caplog, "is not what the gate verified")) == 1


@needs_openvino
def test_a_blob_in_the_cache_without_a_verified_record_is_checked(untrained_onnx, cache, caplog):
    """A blob whose verification record is gone (or damaged) is not trusted: the gate runs on
    the cached compile, and the record is written again."""
    _openvino_or_skip(untrained_onnx)
    (record,) = (cache / "openvino" / "compiled-f32").glob("*/verified.json")
    for damage in (None, b"{not json", b'{"blobs": {}}'):
        if damage is None:
            record.unlink()
        else:
            record.write_bytes(damage)
        b = OpenVINOBackend(untrained_onnx)
        assert b._from_cache and b.parity.gate == "parity" and b.parity.passed
        assert json.loads(record.read_text())["gate"]["passed"] is True


_BROKEN_OPENVINO = """
import sys
from omniunet_edge.backends import open_backend
from omniunet_edge.errors import ProviderError
for _ in range(2):
    print(open_backend(sys.argv[1], "auto").name)
try:
    open_backend(sys.argv[1], "auto", "openvino")
except ProviderError as exc:
    print("ProviderError:", exc)
"""


def test_a_broken_openvino_install_keeps_onnxruntime(small_onnx, cache, tmp_path):
    """``import openvino`` raising RuntimeError (a broken install: a fake package first on the
    path): ``auto`` keeps ONNX Runtime and says why once; ``backend="openvino"`` is refused
    in one line naming the import error."""
    import subprocess

    fake = tmp_path / "fake" / "openvino"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text('raise RuntimeError("libopenvino.so: undefined symbol: ov_core_create")\n')
    env = {**os.environ, "OMNIUNET_CACHE": str(cache),
           "PYTHONPATH": os.pathsep.join([str(fake.parent), *filter(None, [os.environ.get("PYTHONPATH")])])}
    r = subprocess.run([sys.executable, "-c", _BROKEN_OPENVINO, str(small_onnx)], capture_output=True, text=True,
                       timeout=600, env=env)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stdout.splitlines() == [
        "onnxruntime", "onnxruntime",
        "ProviderError: backend 'openvino' needs OpenVINO, which is installed but cannot be imported here:"
        " RuntimeError: libopenvino.so: undefined symbol: ov_core_create (reinstall it: pip install"
        " '.[openvino]' in the omniunet-edge checkout (the openvino package))"]
    assert r.stderr.count("OpenVINO is installed but cannot be imported here (RuntimeError: libopenvino.so:"
                          " undefined symbol: ov_core_create); device auto runs ONNX Runtime") == 1, r.stderr
    assert not (cache / "openvino").exists()
