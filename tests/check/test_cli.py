"""``omniunet-check`` end to end on real ONNX Runtime sessions and real exports of the
reduced architecture (72x104): FP32 against itself on the CPU is not verified, an untrained
model is never fit to fly, FP16 against its FP32 export is; FP16 and INT8 against the FP32
export give the export gate's own agreement figures; a graph that outputs NaN, a latency
budget it cannot meet and a bad file are refused. The TensorRT and CUDA sessions are not run
here (no GPU): their provider options are the backend's (tests/runtime/test_engines.py)."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from omniunet_edge.check.run import SAMPLE_SEEDS, has_assignment_api, sample_inputs
from omniunet_edge.check.verdict import CheckReport
from omniunet_edge.cli.check import main
from omniunet_edge.providers import CPU
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE

GATE_LINE = re.compile(r"(int8|fp16) label agreement with FP32 on (\d+) held-out frames: mean ([0-9.]+),"
                       r" worst ([0-9.]+)")


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


@pytest.fixture(scope="module")
def lowered(tmp_path_factory, small_state_dict):
    """FP16 and INT8 exports of the reduced architecture, and the gate's logged agreement:
    {precision: (path, (frames, mean, worst))}. The reduced 16-channel network loses more to
    INT8 than the published one (94.9 % here): its export gate is lowered to 90 %."""
    from omniunet_export.exporter import export_onnx

    out = tmp_path_factory.mktemp("check_lowered")
    h, w = SMALL_SIZE
    log = logging.getLogger("omniunet_export.precision")
    handler, level = _Lines(), log.level
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        paths = {p: export_onnx(small_state_dict, out / f"small_{p}.onnx", height=h, width=w, precision=p,
                                verify=False, min_agreement=0.9 if p == "int8" else None) for p in ("fp16", "int8")}
    finally:
        log.removeHandler(handler)
        log.setLevel(level)
    gate = {}
    for line in handler.lines:
        if m := GATE_LINE.search(line):
            gate[m[1]] = (int(m[2]), float(m[3]), float(m[4]))
    return {p: (paths[p], gate[p]) for p in paths}


@pytest.fixture(scope="module")
def nan_onnx(tmp_path_factory, small_onnx):
    """The FP32 small export with confidence and logits multiplied by NaN (labels untouched)."""
    onnx = pytest.importorskip("onnx")
    from onnx import helper

    m = onnx.load(str(small_onnx))
    g = m.graph
    for out in ("confidence", "logits"):
        for node in g.node:
            node.output[:] = [f"{out}_raw" if o == out else o for o in node.output]
            node.input[:] = [f"{out}_raw" if i == out else i for i in node.input]
        g.initializer.append(helper.make_tensor(f"{out}_nan", onnx.TensorProto.FLOAT, [], [float("nan")]))
        g.node.append(helper.make_node("Mul", [f"{out}_raw", f"{out}_nan"], [out], name=f"{out}_times_nan"))
    path = tmp_path_factory.mktemp("nan") / "small_nan.onnx"
    onnx.save(m, str(path))
    return path


def check(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_fp32_against_itself_on_the_cpu_is_not_verified_and_the_report_round_trips(small_onnx, tmp_path, capsys):
    """The model as its own reference on the reference's provider agrees 100 % by
    construction: the agreement is 'not measured' and the verdict 'not verified' (exit 3)."""
    report = tmp_path / "check.json"
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--iterations", "5", "--json", report)
    assert rc == 3, out + err
    last = out.splitlines()[-1]
    assert last.startswith("verdict: not verified: agreement: not measured: the model is its own reference")
    assert out.splitlines()[-2] == f"  report: {report}"
    text = report.read_text()
    d = json.loads(text)
    assert d["verdict"] == "not verified" and not d["fit"] and d["exit_code"] == 3 and d["failed"] == []
    assert len(d["not_measured"]) == 1 and d["not_measured"][0].startswith("agreement: not measured")
    assert d["summary"]["agreement"]["mean"] == 1.0 and d["summary"]["max_dlogit"] == 0.0
    assert [f["id"] for f in d["frames"]] == [f"synthetic-{s}" for s in SAMPLE_SEEDS]
    assert d["providers"]["session"] == [CPU] and d["reference"]["same_file"]
    assert d["model"]["precision"] == "fp32" and d["model"]["size"] == list(SMALL_SIZE)
    if has_assignment_api():  # onnxruntime >= 1.24 reports which provider ran each node
        assert d["node_assignment"]["counts"][CPU] > 100 and d["node_assignment"]["fallback"]["nodes"] == 0
    else:  # an older one (1.23: Python 3.10's newest) does not; on the CPU nothing is profiled for it
        assert d["node_assignment"]["counts"] == {}
    assert d["timing"]["iterations"] == 5 and 0 < d["timing"]["warm_p50_ms"] <= d["timing"]["warm_p99_ms"]
    assert d["memory"]["peak_rss_mb"] > 0 and d["versions"]["onnxruntime"] and "cpu_model" in d["host"]
    assert isinstance(d["host"]["cpu"]["vnni"], bool) and d["host"]["cpu"]["int8_kernels"] in out
    assert {c["name"]: c["status"] for c in d["criteria"]} == {
        "trained": "passed", "agreement": "not measured", "finite": "passed", "contract": "passed",
        "fallback": "not checked", "latency": "not checked", "frames": "not checked"}
    back = CheckReport.from_json(text)
    assert back.to_dict() == d and back.verdict == "not verified"
    printed = out.splitlines()
    assert back.format().splitlines() == printed[:-2] + printed[-1:]  # the printed summary is the report's


def test_a_byte_identical_copy_as_reference_is_not_a_measurement(small_onnx, tmp_path, capsys):
    copy = tmp_path / "copy.onnx"
    copy.write_bytes(small_onnx.read_bytes())
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--reference", copy, "--iterations", "1", "-q")
    assert rc == 3 and out.startswith("verdict: not verified: agreement: not measured"), out + err


def test_an_untrained_model_is_never_fit_to_fly(tmp_path, small_config, capsys):
    from omniunet_export.exporter import export_onnx

    h, w = SMALL_SIZE
    untrained = export_onnx(None, tmp_path / "untrained.onnx", untrained=True, untrained_config=small_config,
                            height=h, width=w, verify=False)
    report = tmp_path / "r.json"
    rc, out, err = check(capsys, untrained, "--device", "cpu", "--iterations", "1", "--json", report)
    assert rc == 1, out + err
    last = out.splitlines()[-1]
    assert last.startswith("verdict: not fit: trained: UNTRAINED export") and "never fit to fly" in last
    d = json.loads(report.read_text())
    assert d["model"]["untrained"] and d["criteria"][0] == {
        "name": "trained", "status": "failed", "message": d["criteria"][0]["message"], "value": None,
        "threshold": None}
    assert "UNTRAINED" in out.splitlines()[0]


def test_the_console_script(lowered, small_onnx):
    """The installed entry point, as a user runs it: an FP16 export against its FP32 one."""
    exe = Path(sys.executable).parent / "omniunet-check"
    if not exe.exists():
        pytest.skip("omniunet-check is not installed in this environment (pip install -e .)")
    proc = subprocess.run([str(exe), str(lowered["fp16"][0]), "--device", "cpu", "--reference", str(small_onnx),
                           "--iterations", "2", "-q"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout == "verdict: fit to fly\n", proc.stdout + proc.stderr
    proc = subprocess.run([str(exe), str(small_onnx), "--device", "cpu", "--iterations", "1", "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 3 and proc.stdout.startswith("verdict: not verified:"), proc.stdout + proc.stderr


def test_runs_on_the_runtime_install(lowered, small_onnx):
    """No torch, onnx or benchmark package (a Jetson's install): the check still runs."""
    code = ("import sys\nfor n in ('torch', 'onnx', 'onnxscript', 'omniunet_bench', 'omniunet_export'):\n"
            "    sys.modules[n] = None\nfrom omniunet_edge.cli.check import main\nsys.exit(main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, str(lowered["fp16"][0]), "--device", "cpu", "--reference",
                           str(small_onnx), "--iterations", "1", "-q"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout == "verdict: fit to fly\n", proc.stdout + proc.stderr


@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_lower_precision_against_fp32_gives_the_gates_agreement(lowered, small_onnx, tmp_path, capsys, precision):
    path, (n, gate_mean, gate_worst) = lowered[precision]
    report = tmp_path / "r.json"
    rc, out, err = check(capsys, path, "--device", "cpu", "--reference", small_onnx, "--iterations", "2",
                         "--json", report)
    d = json.loads(report.read_text())
    gate = d["summary"]["gate_comparable"]
    assert gate["frames"] == n == 4
    assert abs(gate["mean"] - gate_mean) <= 0.001 and abs(gate["worst"] - gate_worst) <= 0.001
    assert d["model"]["precision"] == precision and d["reference"]["precision"] == "fp32"
    assert not d["reference"]["same_file"]
    assert d["summary"]["max_dlogit"] > 0 and d["summary"]["conf_drift_max"] > 0
    agreement = next(c for c in d["criteria"] if c["name"] == "agreement")
    assert agreement["threshold"] == {"fp16": 0.995, "int8": 0.99}[precision]
    if precision == "fp16":  # 99.95 %: fit
        assert rc == 0 and d["verdict"] == "fit to fly", out + err
    else:  # the reduced network's INT8 is at 94.9 %, below the 99 % gate of the published one
        assert rc == 1 and agreement["status"] == "failed"
        assert "agreement: label agreement with the CPU FP32 reference" in out.splitlines()[-1]
    print(f"{precision}: check {gate['mean']:.4f}/{gate['worst']:.4f}, gate {gate_mean:.4f}/{gate_worst:.4f}",
          file=sys.stderr)


def test_the_sample_is_the_gates_held_out_frames(small_onnx):
    precision = pytest.importorskip("omniunet_export.precision")
    seg = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)
    ours = sample_inputs(seg)
    theirs = precision.synthetic_frames(precision.frame_source(small_onnx, *SMALL_SIZE), range(100, 104))
    assert len(ours) == len(theirs) == 4
    for (_, _, image, mods), (image2, mods2) in zip(ours, theirs):
        assert np.array_equal(image, image2) and np.array_equal(mods, mods2)


def test_a_graph_that_outputs_nan_is_not_fit(nan_onnx, small_onnx, tmp_path, capsys):
    report = tmp_path / "nan.json"
    rc, out, err = check(capsys, nan_onnx, "--device", "cpu", "--reference", small_onnx, "--iterations", "2",
                         "--json", report)
    assert rc == 1, out + err
    last = out.splitlines()[-1]
    assert last.startswith("verdict: not fit:") and "finite: non-finite outputs (NaN/inf)" in last
    d = json.loads(report.read_text())  # strict JSON: NaN figures are null
    crit = {c["name"]: c for c in d["criteria"]}
    assert crit["finite"]["status"] == "failed" and crit["contract"]["status"] == "failed"
    assert d["summary"]["nonfinite"]["confidence"] == 4 * SMALL_SIZE[0] * SMALL_SIZE[1]
    assert d["summary"]["nonfinite"]["logits"] > 0 and d["summary"]["max_dlogit"] is None
    assert all("NaN" in f["contract_fault"] for f in d["frames"])
    assert CheckReport.from_json(report.read_text()).failed[0].name == "finite"


def test_a_latency_budget_it_cannot_meet(small_onnx, capsys):
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--iterations", "3", "--budget-ms", "0.001")
    assert rc == 1
    last = out.splitlines()[-1]
    assert last.startswith("verdict: not fit: latency: warm p99") and "above the budget 0.001 ms" in last
    assert "agreement" not in last


def baseprod(root: Path, n: int) -> Path:
    from ..replay.test_folder import baseprod_frame

    for k in range(n):
        baseprod_frame(root, str(k), seed=50 + k, fmt="%.2f")
    return root


def test_users_frames_baseprod_layout_and_the_gates_quarter(small_onnx, tmp_path, capsys):
    """--frames in the BASEPROD layout: the last quarter is what the export gate holds out of
    --int8-frames DIR, and the check's figure on it is the gate's."""
    pytest.importorskip("nncf", reason="the INT8 gate needs NNCF (the export extra)")
    precision = pytest.importorskip("omniunet_export.precision")
    root = baseprod(tmp_path / "set", 4)
    cv2.imwrite(str(root / "imgs" / "9.png"), np.zeros((10, 10, 3), np.uint8))  # wrong size: skipped
    q = tmp_path / "q.onnx"
    gate = precision.lower_precision(small_onnx, q, "int8", height=SMALL_SIZE[0], width=SMALL_SIZE[1],
                                     int8_frames=baseprod(tmp_path / "calib", 4), min_agreement=1e-9)
    report = tmp_path / "r.json"
    rc, out, err = check(capsys, q, "--device", "cpu", "--reference", small_onnx, "--frames", root,
                         "--iterations", "2", "--json", report)
    d = json.loads(report.read_text())
    assert [f["id"] for f in d["frames"] if f["source"] == "frames"] == ["0", "1", "2", "3"]
    assert d["frames_skipped"] == [{"id": "9", "reason": "RGB frame must be (72, 104, 3) uint8, got (10, 10, 3) uint8"}]
    assert "skipped frame 9" in out
    quarter = d["summary"]["gate_comparable_frames"]
    assert quarter["ids"] == ["3"] and abs(quarter["mean"] - gate.mean) <= 0.001
    assert set(d["summary"]["agreement_by_source"]) == {"sample", "frames"}
    crit = {c["name"]: c for c in d["criteria"]}
    assert crit["frames"]["status"] == "passed" and "4 frames of" in crit["frames"]["message"]
    assert "1 skipped" in crit["frames"]["message"]
    rc, out, err = check(capsys, q, "--device", "cpu", "--reference", small_onnx, "--frames", root,
                         "--frames-limit", "2", "--iterations", "1", "-q")
    assert "frames" not in out  # two usable frames: the frames criterion holds


def test_frames_where_no_frame_can_be_used_are_not_fit(lowered, small_onnx, tmp_path, capsys):
    """--frames with nothing usable is a failed criterion, not a note, even where every other
    criterion holds (an FP16 export against its FP32 one: fit without --frames)."""
    root = tmp_path / "bad"
    for d in ("imgs", "depths", "thermals"):
        (root / d).mkdir(parents=True)
    for k in range(2):
        cv2.imwrite(str(root / "imgs" / f"{k}.png"), np.zeros((10, 10, 3), np.uint8))
        np.savetxt(root / "depths" / f"{k}d.csv", np.ones((10, 10)), delimiter=",")
        np.savetxt(root / "thermals" / f"{k}t.csv", np.ones((10, 10)), delimiter=",")
    fp16 = lowered["fp16"][0]
    rc, out, err = check(capsys, fp16, "--device", "cpu", "--reference", small_onnx, "--iterations", "1", "-q")
    assert rc == 0 and out == "verdict: fit to fly\n", out + err
    rc, out, err = check(capsys, fp16, "--device", "cpu", "--reference", small_onnx, "--frames", root,
                         "--iterations", "1", "-q")
    assert rc == 1, out + err
    assert out.startswith(f"verdict: not fit: frames: none of the 2 frames in {root} could be used (first: RGB frame")


def test_users_frames_raw_layout(small_onnx, tmp_path, capsys):
    root = tmp_path / "raw"
    for sub in ("rgb", "depth", "thermal"):
        (root / sub).mkdir(parents=True)
    for i in range(2):
        s = synthetic_scene(SMALL_CALIBRATION, seed=i)
        cv2.imwrite(str(root / "rgb" / f"f{i}.png"), s.rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"f{i}.png"), np.round(s.depth * 1000).astype(np.uint16))
        np.save(root / "thermal" / f"f{i}.npy", s.thermal)
    report = tmp_path / "r.json"
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--frames", root, "--iterations", "1",
                         "--json", report)
    assert rc == 3, out + err  # its own reference: not verified, and nothing failed
    d = json.loads(report.read_text())
    assert [f["id"] for f in d["frames"] if f["source"] == "frames"] == ["f0", "f1"]
    assert "gate_comparable_frames" not in d["summary"]  # raw frames: the gate takes BASEPROD folders only


@pytest.mark.parametrize("make,what", [
    (lambda p: p.write_bytes(b"this is not an onnx file"), "cannot load model"),
    (lambda p: None, "does not exist"),
])
def test_a_bad_model_file_is_one_line(tmp_path, capsys, make, what):
    bad = tmp_path / "bad.onnx"
    make(bad)
    rc, out, err = check(capsys, bad, "--device", "cpu")
    assert rc == 1 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("omniunet-check: ") and what in lines[0]


def test_other_refusals(small_onnx, tmp_path, capsys):
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--reference", tmp_path / "none.onnx")
    assert rc == 1 and "reference model" in err and len(err.strip().splitlines()) == 1
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--json", tmp_path / "no" / "r.json")
    assert rc == 1 and "--json" in err and "does not exist" in err
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--frames", tmp_path / "nothing")
    assert rc == 1 and "frame folder" in err
    rc, out, err = check(capsys, small_onnx, "--device", "tensorrt")
    assert rc == 1 and "TensorrtExecutionProvider" in err  # not available here: one line, no fallback


def test_the_report_is_never_written_into_the_frames(small_onnx, tmp_path, capsys):
    root = baseprod(tmp_path / "set", 1)
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--frames", root, "--json", root / "imgs" / "r.json")
    assert rc == 1 and out == "" and "--json" in err and "is inside the input --frames" in err
    assert sorted(p.name for p in (root / "imgs").iterdir()) == ["0.png"]


@pytest.mark.parametrize("argv", [[], ["m.onnx", "--iterations", "0"], ["m.onnx", "--budget-ms", "-1"],
                                  ["m.onnx", "--device", "gpu"], ["m.onnx", "--frames-limit", "x"]])
def test_argument_errors_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2


def test_on_a_fake_jetson_host_the_papers_figure_is_named(small_onnx, tmp_path):
    """The host reader on a fake device tree: the report names the paper's Orin figure, and
    says it is not comparable at 72x104."""
    from omniunet_edge.check.run import CheckOptions, run_check

    (tmp_path / "proc" / "device-tree").mkdir(parents=True)
    (tmp_path / "proc" / "device-tree" / "model").write_bytes(b"NVIDIA Jetson Orin Nano Developer Kit\x00")
    r = run_check(CheckOptions(model=small_onnx, device="cpu", iterations=1), host_root=tmp_path)
    assert r.verdict == "not verified" and not r.failed
    assert r.host["jetson_model"] == "NVIDIA Jetson Orin Nano Developer Kit"
    paper = r.timing["paper"]
    assert paper["paper_ms"] == 673.0 and not paper["comparable"] and "speedup_p50" not in paper
    assert "paper on NVIDIA Jetson Orin Nano 8 GB: 673.0 ms" in r.format()


def test_frames_that_carry_no_evidence_are_not_fit(small_onnx, tmp_path, capsys):
    """--frames of one scene copied eight times, or with thermal NaN throughout: the check's
    agreement on them says nothing, so the frames criterion fails with the per-sensor counts."""
    from ..replay.test_folder import baseprod_frame

    same = tmp_path / "same"
    for k in range(8):
        baseprod_frame(same, str(k), seed=11, fmt="%.2f")
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--reference", small_onnx, "--iterations", "1",
                         "--frames", same, "--json", tmp_path / "same.json")
    assert rc == 1, out + err
    crit = {c["name"]: c for c in json.loads((tmp_path / "same.json").read_text())["criteria"]}
    assert crit["frames"]["status"] == "failed"
    assert crit["frames"]["message"] == (f"{same}: the frames carry no evidence: 1 distinct frame (at least 2 needed)"
                                         " (8 frames, 1 distinct; rgb varied in 8, depth in 8, thermal in 8)")
    nan = tmp_path / "nan"
    for k in range(4):
        baseprod_frame(nan, str(k), seed=20 + k, fmt="%.2f")
        np.savetxt(nan / "thermals" / f"{k}t.csv", np.full(SMALL_SIZE, np.nan), delimiter=",", fmt="%.2f")
    rc, out, err = check(capsys, small_onnx, "--device", "cpu", "--reference", small_onnx, "--iterations", "1",
                         "--frames", nan, "--json", tmp_path / "nan.json")
    assert rc == 1, out + err
    crit = {c["name"]: c for c in json.loads((tmp_path / "nan.json").read_text())["criteria"]}
    assert crit["frames"]["message"].startswith(f"{nan}: the frames carry no evidence: thermal never varied")
    assert "thermal in 0 (invalid: NaN or no depth in 4)" in crit["frames"]["message"]


def test_a_checkpoint_that_learned_nothing_is_not_fit(torch, small_config, tmp_path, capsys):
    """The architecture as initialised (trained 0 steps), exported as a checkpoint, so not
    marked UNTRAINED: its softmax is near uniform on every frame, and the trained criterion
    fails on what the maps carry, whatever the metadata says."""
    from omniunet_export.exporter import export_onnx
    from omniunet_export.model import OmniUnet

    torch.manual_seed(0)
    ckpt = tmp_path / "zero_steps.pt"
    torch.save(OmniUnet(small_config).state_dict(), ckpt)
    model = export_onnx(ckpt, tmp_path / "zero_steps.onnx", height=SMALL_SIZE[0], width=SMALL_SIZE[1])
    rc, out, err = check(capsys, model, "--device", "cpu", "--reference", model, "--iterations", "1",
                         "--json", tmp_path / "z.json")
    assert rc == 1, out + err
    d = json.loads((tmp_path / "z.json").read_text())
    assert not d["model"]["untrained"]
    crit = {c["name"]: c for c in d["criteria"]}
    assert crit["trained"]["status"] == "failed"
    assert crit["trained"]["message"].startswith("its maps carry no information on the check's frames: the softmax is"
                                                 " near uniform (mean confidence 0.1")
    assert d["summary"]["maps"]["confidence_mean"] < 1.5 / 8
