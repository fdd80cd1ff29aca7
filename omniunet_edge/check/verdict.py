"""The criteria, the verdict and the report of ``omniunet-check``.

Three verdicts (:data:`FIT`, :data:`NOT_FIT`, :data:`NOT_VERIFIED`), with the CLI's exit
codes 0, 1 and 3. A model is **fit to fly** when no criterion failed *and* its agreement
was measured; **not fit** when any criterion failed; **not verified** when none failed but
the agreement could not be measured: the model under test is the reference file itself on
the reference's own provider (the CPU), where agreement is 100 % by construction.

============ ==========================================================================
criterion    fails when
============ ==========================================================================
trained      the export's metadata marks it UNTRAINED (seeded random weights), or its maps
             on the check's frames carry no information (a near-uniform softmax, confidence
             that never varies, one label everywhere: :func:`omniunet_edge.evidence.
             map_information`, what weights that learned nothing give): never fit to fly.
             Whether trained maps are *right* is not judged (``omniunet-eval`` scores that)
agreement    mean label agreement with the CPU FP32 reference (mean of the per-frame
             agreements, as the export gate computes it) below the precision's threshold:
             99.9 % FP32, 99.5 % FP16, 99 % INT8 (the export gate's). Under TensorRT with
             FP16 on (the default TensorRTConfig), an FP32 graph is held to the FP16
             threshold: TensorRT runs it in FP16. *Not measured* (never passed) where the
             model is its own reference on the CPU provider.
frames       ``--frames`` was given and none of its frames could be used, or the ones used
             carry no information (fewer than two distinct frames, a sensor the model reads
             that never varied: :mod:`omniunet_edge.evidence`)
finite       any NaN/inf in the model under test's logits or confidence, or in the
             reference's (then the comparison means nothing)
contract     labels >= the class count or confidence outside [0, 1] on any frame
             (``ModelSession.output_fault``, the runtime's own check)
fallback     under TensorRT, any node that did not run on TensorRT (op types listed);
             not checked on CUDA/CPU, or where ONNX Runtime cannot tell
latency      warm p99 above ``--budget-ms``; not checked without a budget
============ ==========================================================================

The report (:class:`CheckReport`) is one JSON document a user can attach to a bug report;
:meth:`CheckReport.from_dict` reads it back (tests/check/test_verdict.py). Pure code, all run
here.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

from .. import contract
from .compare import FrameFigures

#: Minimum mean label agreement with the FP32 graph, by precision (the contract's, shared with
#: the export's gates).
MIN_AGREEMENT = contract.MIN_AGREEMENT
FIT, NOT_FIT, NOT_VERIFIED = "fit to fly", "not fit", "not verified"
#: The CLI's exit code per verdict (2 is argparse's, for bad arguments).
EXIT_CODES = {FIT: 0, NOT_FIT: 1, NOT_VERIFIED: 3}
#: ``NOT_MEASURED``: a criterion the verdict needs that this run could not measure; unlike
#: ``NOT_CHECKED`` (an optional criterion: no budget, not TensorRT) it withholds ``FIT``.
PASSED, FAILED, NOT_CHECKED, NOT_MEASURED = "passed", "failed", "not checked", "not measured"
REPORT_VERSION = 2
#: Versions :meth:`CheckReport.from_dict` reads (1: before the trained/frames criteria).
READABLE_VERSIONS = (1, 2)
TENSORRT = "TensorrtExecutionProvider"
CPU = "CPUExecutionProvider"


def effective_precision(model_precision: str, primary_provider: str, trt_fp16: bool = True,
                        engine_precision: str | None = None) -> str:
    """The precision the model under test is held to: its own, except an FP32 graph under
    TensorRT with FP16 enabled, which TensorRT runs in FP16, and an FP32 graph an engine runs
    at a reduced precision (OpenVINO at bf16 or f16: ``engine_precision``, ``device="auto"``'s
    choice), held to the FP16 export's figure, the one that choice was judged by."""
    if model_precision == "fp32" and primary_provider == TENSORRT and trt_fp16:
        return "fp16"
    if model_precision == "fp32" and engine_precision in ("bf16", "f16"):
        return "fp16"
    return model_precision


@dataclass
class Criterion:
    name: str
    status: str  # PASSED, FAILED or NOT_CHECKED
    message: str
    value: float | None = None
    threshold: float | None = None

    @property
    def failed(self) -> bool:
        return self.status == FAILED


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def judge(summary: dict, *, precision: str, primary: str, fallback: dict | None, fallback_known: bool,
          latency_p99_ms: float | None, budget_ms: float | None, trt_fp16: bool = True,
          untrained: bool = False, self_reference: bool = False, frames: dict | None = None,
          no_information: str | None = None, engine_precision: str | None = None) -> list[Criterion]:
    """The criteria from the figures (:func:`compare.summarise`), the fallback
    (:meth:`assignment.Fallback.to_dict`) and the warm latency.

    ``untrained``: the model's metadata marks it UNTRAINED. ``self_reference``: the
    reference is the model's own file (same SHA-256) and the model runs on the reference's
    CPU provider, so agreement is not measured. ``frames``: ``{"folder", "used", "skipped",
    "first_reason", "no_evidence"}`` where ``--frames`` was given, else None (``no_evidence``:
    why the used frames carry no information, :meth:`evidence.FrameEvidence.refusal`).
    ``no_information``: why the model's maps carry no information on the check's frames
    (:func:`evidence.map_information`: what a checkpoint that learned nothing gives)."""
    if untrained:
        trained = Criterion("trained", FAILED, "UNTRAINED export (seeded random weights): its maps are meaningless,"
                            " never fit to fly; export a trained checkpoint")
    elif no_information:
        trained = Criterion("trained", FAILED, f"its maps carry no information on the check's frames: {no_information}"
                            " (weights that learned nothing, whatever the metadata says); export a trained checkpoint")
    else:
        trained = Criterion("trained", PASSED, "not marked UNTRAINED in its metadata, and its maps vary on the check's"
                            " frames (whether they are right is not judged: score it with omniunet-eval)")
    out = [trained]
    held = effective_precision(precision, primary, trt_fp16, engine_precision)
    need = MIN_AGREEMENT[held]
    mean = summary["agreement"]["mean"]
    why = f"{held} threshold" + ("" if held == precision else
                                 f" (FP32 graph run at {engine_precision} by {primary})" if engine_precision in ("bf16", "f16")
                                 else " (FP32 graph under TensorRT FP16)")
    if self_reference:
        hint = ("an FP32 export has no other reference: on this CPU it is the reference itself, so check it on the"
                " device's provider (--device tensorrt on the Jetson)" if precision == "fp32" else
                "give --reference FP32.onnx (the export this model came from) or check on the device's provider")
        out.append(Criterion("agreement", NOT_MEASURED, "not measured: the model is its own reference on the CPU"
                             f" provider, so agreement is 100 % by construction; {hint}", mean, need))
    elif mean is None:
        out.append(Criterion("agreement", FAILED, "no frame was compared", None, need))
    else:
        ok = mean >= need
        out.append(Criterion("agreement", PASSED if ok else FAILED,
                             f"label agreement with the CPU FP32 reference {_pct(mean)}"
                             f" {'>=' if ok else 'below'} {_pct(need)} ({why}; worst frame"
                             f" {_pct(summary['agreement']['worst'])})", mean, need))

    nf = {k: v for k, v in summary["nonfinite"].items() if v}
    rnf = {k: v for k, v in summary["reference_nonfinite"].items() if v}
    if nf or rnf:
        parts = []
        if nf:
            parts.append("model under test: " + ", ".join(f"{v} in {k}" for k, v in sorted(nf.items()))
                         + f" on {summary['nonfinite_frames']} frames")
        if rnf:
            parts.append("reference: " + ", ".join(f"{v} in {k}" for k, v in sorted(rnf.items())))
        out.append(Criterion("finite", FAILED, "non-finite outputs (NaN/inf): " + "; ".join(parts),
                             float(sum(nf.values()) + sum(rnf.values())), 0.0))
    else:
        out.append(Criterion("finite", PASSED, "every logit and confidence is finite", 0.0, 0.0))

    bad = summary["contract_fault_frames"]
    out.append(Criterion("contract", FAILED if bad else PASSED,
                         f"output breaks the contract on {bad} frames" if bad else
                         "labels below the class count, confidence in [0, 1]", float(bad), 0.0))

    if primary != TENSORRT:
        out.append(Criterion("fallback", NOT_CHECKED, f"not TensorRT ({primary}): not checked"))
    elif not fallback_known or fallback is None:
        out.append(Criterion("fallback", NOT_CHECKED, "ONNX Runtime did not say which nodes ran where"))
    elif fallback["nodes"]:
        ops = ", ".join(f"{op} x{n}" for op, n in sorted(fallback["op_types"].items(), key=lambda kv: (-kv[1], kv[0])))
        out.append(Criterion("fallback", FAILED, f"{fallback['nodes']} nodes fell back from TensorRT"
                             f" ({', '.join(f'{n} on {ep}' for ep, n in sorted(fallback['by_provider'].items()))}):"
                             f" {ops}", float(fallback["nodes"]), 0.0))
    else:
        out.append(Criterion("fallback", PASSED, f"all {fallback['on_primary']} nodes on TensorRT", 0.0, 0.0))

    if budget_ms is None:
        out.append(Criterion("latency", NOT_CHECKED, "no --budget-ms given", latency_p99_ms))
    elif latency_p99_ms is None:
        out.append(Criterion("latency", FAILED, "no warm latency was measured", None, budget_ms))
    else:
        ok = latency_p99_ms <= budget_ms
        out.append(Criterion("latency", PASSED if ok else FAILED,
                             f"warm p99 {latency_p99_ms:.1f} ms {'<=' if ok else 'above'} the budget {budget_ms:g} ms",
                             latency_p99_ms, budget_ms))

    if frames is None:
        out.append(Criterion("frames", NOT_CHECKED, "no --frames given"))
    elif not frames["used"]:
        why = f" (first: {frames['first_reason']})" if frames.get("first_reason") else ""
        out.append(Criterion("frames", FAILED, f"none of the {frames['skipped']} frames in {frames['folder']} could be"
                             f" used{why}", 0.0, 1.0))
    elif frames.get("no_evidence"):
        out.append(Criterion("frames", FAILED, f"{frames['folder']}: {frames['no_evidence']}",
                             float(frames["used"]), 1.0))
    else:
        skipped = f"; {frames['skipped']} skipped (listed in the report)" if frames["skipped"] else ""
        summary = f" ({frames['evidence_summary']})" if frames.get("evidence_summary") else ""
        out.append(Criterion("frames", PASSED, f"{frames['used']} frames of {frames['folder']} compared{skipped}"
                             f"{summary}", float(frames["used"]), 1.0))
    return out


@dataclass
class CheckReport:
    """Everything one check found; :meth:`to_dict` is the JSON report."""

    model: dict
    reference: dict
    device: str
    providers: dict
    node_assignment: dict
    frames: list[FrameFigures]
    summary: dict
    timing: dict
    memory: dict
    host: dict
    versions: dict
    criteria: list[Criterion]
    frames_skipped: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    created: str = ""

    @property
    def fit(self) -> bool:
        return self.verdict == FIT

    @property
    def verdict(self) -> str:
        if any(c.failed for c in self.criteria):
            return NOT_FIT
        return NOT_VERIFIED if self.unmeasured else FIT

    @property
    def unmeasured(self) -> list[Criterion]:
        """The criteria the verdict needs that this run could not measure."""
        return [c for c in self.criteria if c.status == NOT_MEASURED]

    @property
    def exit_code(self) -> int:
        return EXIT_CODES[self.verdict]

    @property
    def failed(self) -> list[Criterion]:
        return [c for c in self.criteria if c.failed]

    def to_dict(self) -> dict:
        return {
            "tool": "omniunet-check", "report_version": REPORT_VERSION, "created": self.created,
            "verdict": self.verdict, "fit": self.fit, "exit_code": self.exit_code,
            "failed": [f"{c.name}: {c.message}" for c in self.failed],
            "not_measured": [f"{c.name}: {c.message}" for c in self.unmeasured],
            "criteria": [asdict(c) for c in self.criteria],
            "model": self.model, "reference": self.reference, "device": self.device, "providers": self.providers,
            "node_assignment": self.node_assignment, "summary": self.summary, "timing": self.timing,
            "memory": self.memory, "host": self.host, "versions": self.versions,
            "frames": [f.to_dict() for f in self.frames], "frames_skipped": self.frames_skipped, "notes": self.notes,
        }

    def to_json(self) -> str:
        """Strict JSON (no NaN: figures of non-finite outputs are null, their counts given)."""
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: dict) -> CheckReport:
        if d.get("tool") != "omniunet-check" or d.get("report_version") not in READABLE_VERSIONS:
            raise ValueError(f"not an omniunet-check report of version {' or '.join(map(str, READABLE_VERSIONS))}")
        return cls(model=d["model"], reference=d["reference"], device=d["device"], providers=d["providers"],
                   node_assignment=d["node_assignment"], frames=[FrameFigures.from_dict(f) for f in d["frames"]],
                   summary=d["summary"], timing=d["timing"], memory=d["memory"], host=d["host"],
                   versions=d["versions"], criteria=[Criterion(**c) for c in d["criteria"]],
                   frames_skipped=d["frames_skipped"], notes=d["notes"], created=d["created"])

    @classmethod
    def from_json(cls, text: str) -> CheckReport:
        return cls.from_dict(json.loads(text))

    def format(self) -> str:
        """The human-readable summary; its last line is the verdict."""
        s, t, m = self.summary, self.timing, self.model
        lines = [f"omniunet-check {m['path']} ({m['precision']}, {m['size'][0]}x{m['size'][1]}"
                 + (", UNTRAINED" if m.get("untrained") else "") + ")",
                 f"  under test: {self.providers['session'][0]} (device {self.device}); reference:"
                 f" {self.reference['path']} on CPU" + (" (the model itself)" if self.reference.get("same_file") else "")]
        auto = self.providers.get("auto_choice")
        if auto and auto.get("reason"):
            prec = auto.get("precision") or (m["precision"] if auto.get("chosen") == "onnxruntime" else "f32")
            lines.append(f"  device auto chose {auto.get('chosen')} at {prec}: {auto['reason']}"
                         + (" (from the record)" if auto.get("source") == "record" else ""))
            lines.append("  precision judged on: " + (auto.get("recorded_frames") or "no recorded frames"
                                                         + (f"; {auto['reduced']}" if auto.get("reduced") else "")))
        for src, a in s["agreement_by_source"].items():
            lines.append(f"  {src}: {a['frames']} frames, label agreement mean {_pct(a['mean'])}, worst {_pct(a['worst'])}")
        gate = s.get("gate_comparable")
        if gate and gate.get("mean") is not None:
            lines.append(f"  export-gate frames ({gate['what']}): mean {_pct(gate['mean'])} on {gate['frames']} frames")
        pc = ", ".join(f"{k} {_pct(v['agreement'])}" for k, v in s["per_class"].items() if v["agreement"] is not None)
        lines.append(f"  per class (reference labels): {pc or 'none'}")
        dl = "n/a" if s["max_dlogit"] is None else f"{s['max_dlogit']:.3g}"
        cm = "n/a" if s["conf_drift_mean"] is None else f"{s['conf_drift_mean']:.3g}"
        cx = "n/a" if s["conf_drift_max"] is None else f"{s['conf_drift_max']:.3g}"
        lines.append(f"  max |dlogit| {dl}; confidence drift mean {cm}, max {cx}")
        na = self.node_assignment
        counts = na.get("counts") or na.get("detail_counts")
        if counts:
            lines.append("  nodes: " + ", ".join(f"{ep} {n}" for ep, n in counts.items()))
        if na.get("fallback") and na["fallback"]["nodes"] and self.providers["session"][0] != CPU:
            fb = na["fallback"]
            lines.append(f"  not on {fb['primary']}: {fb['nodes']} nodes: "
                         + ", ".join(f"{op} x{n}" for op, n in sorted(fb["op_types"].items(), key=lambda kv: -kv[1])))
        p50, p99 = t.get("warm_p50_ms"), t.get("warm_p99_ms")
        lat = "n/a" if p50 is None else f"p50 {p50:.1f} ms, p99 {p99:.1f} ms over {t['iterations']} runs"
        lines.append(f"  session build {t['session_build_ms']:.0f} ms, first run {t['first_run_ms']:.0f} ms;"
                     f" warm {lat}")
        paper = t.get("paper")
        if paper:
            vs = f"; p50 is {paper['speedup_p50']:.1f}x faster" if paper.get("speedup_p50") else ""
            lines.append(f"  paper on {paper['title']}: {paper['paper_ms']} ms ({paper['note']}){vs}")
        cpu = self.host.get("cpu")
        if cpu:
            lines.append(f"  measured on {self.providers['session'][0]}, CPU kernels: {cpu['int8_kernels']}"
                         " (INT8 and BF16 figures are this host's; check on the device that flies the model)")
        gpu = self.memory.get("gpu_mb")
        lines.append(f"  peak RSS {self.memory['peak_rss_mb']:.0f} MB; GPU memory "
                     + (f"{gpu:.0f} MB" if gpu is not None else self.memory.get("gpu_note", "n/a")))
        for f in self.frames_skipped:
            lines.append(f"  skipped frame {f['id']}: {f['reason']}")
        for note in self.notes:
            lines.append(f"  note: {note}")
        for c in self.criteria:
            lines.append(f"  [{c.status}] {c.name}: {c.message}")
        verdict = self.verdict
        if verdict == FIT:
            lines.append(f"verdict: {FIT}")
        else:
            why = self.failed if verdict == NOT_FIT else self.unmeasured
            lines.append(f"verdict: {verdict}: " + "; ".join(f"{c.name}: {c.message}" for c in why))
        return "\n".join(lines)
