"""INT8 through NNCF's ONNX post-training quantisation, gated on label agreement with FP32.

What the library does (nncf >= 3.4, ONNX backend): min-max ranges on the calibration frames,
SmoothQuant and fast bias correction (``model_type=TRANSFORMER``), Q/DQ placed by its
transformer patterns; ``preset=MIXED`` (uint8 activations with zero points, the u8s8 path of
ONNX Runtime's CPU kernels) or ``PERFORMANCE`` for the TensorRT graph (``symmetric``:
int8 activations with zero point 0, as TensorRT requires). When the fully quantised graph
misses the target, ``quantize_with_accuracy_control`` ranks the quantised ops by what each
costs on the held-out frames (the per-frame agreement is its per-item metric) and returns
ops to FP32 until the target holds (``max_drop = 1 - target``, absolute: FP32 agrees with
itself on every label), at most :attr:`Int8Options.max_reverted` of them.

Where the time goes: every graph NNCF measures is one ONNX Runtime session (the graph
serialised and optimised) and its frames. Its ranking measures one graph per group of
quantisers (hundreds for the published architecture, each on ``ranking_subset_size`` = 1
held-out frame) and ranks again after a revert that did not help; each revert is a graph on
every held-out frame. On 2 cores at 720x900 one ranking took over half an hour. So the search
has a time budget (:attr:`Int8Options.budget_s`, default :data:`DEFAULT_BUDGET_S`): it says
what it may cost when it starts, counts its graphs, checks the budget before each one, and
when the budget is spent stops with the best graph measured so far (the gate then refuses it,
or takes it where it meets the target). NNCF's own limits are passed too: ``max_num_iterations``
(the reverts) and ``ranking_subset_size``.

What stays here: the frames (calibration and held-out kept apart, :func:`precision.gate_frames`),
the metric (labels equal to the FP32 graph's, :class:`measure.HeldOut`), the head and logits
kept out (:func:`head_and_logits_nodes`), the host's weight range (:func:`weight_range`), and
the report: which groups came back to FP32 (read from the graph NNCF returns, which does not
list them), what it measured on which kernels, and the one-line refusal.

The figure is the export host's: INT8 numerics depend on the CPU's kernels (VNNI or not), so
the device's ``omniunet-check`` against the FP32 export is the verdict that counts.

Long because the search, its budget and its report are one state: the metric NNCF calls
records each trial, counts each step and stops on the budget, and the report says what it saw.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from omniunet_edge import contract, memory
from omniunet_edge.errors import ExportError

from .int8_graph import (
    INT8_OPS,
    head_and_logits_nodes,
    node_label,
    quantisable_groups,
    quantised_nodes,
    signed_activations,
    weights_only_graph,
)
from .measure import Frame, HeldOut, engines_here, feeds, host_kernels, latency_ms

log = logging.getLogger(__name__)

#: At most this fraction of the quantised ops may go back to FP32 (None in the options).
MAX_REVERTED_FRACTION = 0.5
#: Seconds the INT8 lowering may spend (calibration, then NNCF's accuracy-control search)
#: before the search stops with the best graph so far: with the FP32 export and its
#: verification, a whole export of the published architecture stays under about 10 minutes
#: on 2 cores. The calibration and the first measurement of the fully quantised graph always run.
DEFAULT_BUDGET_S = 360.0
#: What an engine's INT8 kernels must reach against the FP32 labels for the runtime to run
#: the graph on them: the contract's INT8 figure, whatever ``--min-agreement`` asked of the
#: search on ONNX Runtime; the runtime judges an engine at load by the same figure on the
#: frames the export recorded (:func:`omniunet_edge.recorded.need_for`). One rule, at export
#: and at load.
ENGINE_TARGET = contract.MIN_AGREEMENT["int8"]
#: Held-out frames NNCF ranks each group of quantisers on (its ``ranking_subset_size``).
RANKING_SUBSET_SIZE = 1
#: The search logs its progress at most this often (seconds).
PROGRESS_EVERY_S = 30.0


class _OutOfBudget(BaseException):
    """Raised from the metric NNCF calls when the budget is spent. A BaseException: NNCF's
    evaluator catches ``Exception`` from the metric (it probes the metric's return type), and
    this must end the search, not change its mode."""


@dataclass(frozen=True)
class Int8Options:
    """How the INT8 graph is made; the defaults are the export's."""

    #: int8 activations with zero point 0 (TensorRT: NNCF's PERFORMANCE preset) instead of uint8.
    symmetric: bool = False
    #: When the fully quantised graph misses the target, NNCF's accuracy control.
    search: bool = True
    #: Ops accuracy control may return to FP32 (None: half the quantised ones).
    max_reverted: int | None = None
    #: Measure FP32 and INT8 latency (interleaved) on the export host.
    measure_latency: bool = True
    #: Seconds for the lowering, search included (``inf``: no budget; see :data:`DEFAULT_BUDGET_S`).
    budget_s: float = DEFAULT_BUDGET_S

    def __post_init__(self) -> None:
        if self.max_reverted is not None and self.max_reverted < 0:
            raise ExportError(f"INT8 max_reverted must be at least 0, got {self.max_reverted}")
        if not isinstance(self.budget_s, (int, float)) or not self.budget_s >= 0:  # NaN fails too
            raise ExportError(f"INT8 budget must be at least 0 seconds (inf: none), got {self.budget_s!r}")


def weight_range(features: dict, symmetric: bool = False) -> tuple[str, str]:
    """(NNCF overflow fix, why) for the host's kernels (:func:`omniunet_edge.check.host.cpu_features`).

    ONNX Runtime documents that u8s8 products saturate on x86 AVX2/AVX-512 without VNNI and
    advises ``reduce_range`` (7-bit weights) there; NNCF's ``OverflowFix.ENABLE`` is that
    (half the 8-bit range for every MatMul and Conv weight). u8u8 is the other advice; it is
    not taken because NNCF's presets place signed symmetric weights. With VNNI (or ARM dot
    product), and for the TensorRT graph, full 8-bit weights."""
    if symmetric:
        return "disable", "full 8-bit weights (TensorRT graph)"
    if features.get("arch", "x86_64").startswith(("x86", "AMD64", "i686")) and not features.get("vnni"):
        return "enable", "7-bit weights (reduce range: u8s8 saturates without VNNI)"
    return "disable", "full 8-bit weights (VNNI)" if features.get("vnni") else "full 8-bit weights"


class PerFrame:
    """Label agreement per held-out frame (``per_frame``), its mean and its worst."""

    per_frame: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.per_frame))

    @property
    def worst(self) -> float:
        return float(np.min(self.per_frame))


@dataclass(frozen=True)
class Trial(PerFrame):
    """A graph measured on the held-out frames: ``fp32``, the quantisable nodes it keeps in FP32
    that the fully quantised graph quantises."""

    fp32: tuple[str, ...]
    per_frame: tuple[float, ...]


@dataclass
class Int8Report:
    """What the INT8 lowering did; ``lower_precision`` attaches it to its :class:`Agreement`."""

    target: float
    method: str = ""
    #: The INT8 kernels and ORT provider the figures were measured on (:func:`measure.host_kernels`).
    kernels: str = ""
    weight_range: str = ""
    full: Trial | None = None
    #: The fully quantised graph with float activations (8-bit weights alone), measured when the
    #: final graph misses the target.
    weights_only: Trial | None = None
    final: Trial | None = None
    #: Quantised graphs accuracy control measured (full held-out set only), in order.
    trials: list[Trial] = field(default_factory=list)
    #: Group -> its nodes the fully quantised graph quantises, in graph order.
    groups: dict[str, tuple[str, ...]] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)
    searched: bool = False
    max_reverted: int = 0
    latency_ms: dict[str, float] = field(default_factory=dict)
    #: The written graph measured on OpenVINO's CPU plugin (its own INT8 kernels) on the same
    #: held-out frames, where OpenVINO is installed and latency is measured; else None, with
    #: :attr:`openvino_note` saying why.
    openvino: Trial | None = None
    openvino_note: str = ""
    calibration_peak_rss_mb: float = float("nan")
    timings_s: dict[str, float] = field(default_factory=dict)
    #: The budget (seconds, from the start of the lowering) and whether the search stopped on it.
    budget_s: float = float("inf")
    budget_exhausted: bool = False
    #: Graphs the search measured after the fully quantised one: NNCF's ranking graphs (on its
    #: ranking subset) and its reverts (on every held-out frame, each in :attr:`trials`).
    steps: int = 0
    ranked: int = 0
    #: About how many graphs a whole search measures (one ranking pass and every revert allowed),
    #: said when it starts; 0 where no search ran.
    expected_steps: int = 0
    #: Seconds from the start of the lowering to the budget check that stopped the search.
    stopped_at_s: float | None = None
    #: The longest time between two budget checks (one step: a revert or a graph built and measured).
    longest_step_s: float = 0.0

    @property
    def met(self) -> bool:
        return self.final is not None and self.final.mean >= self.target

    @property
    def kept_nodes(self) -> tuple[str, ...]:
        return self.final.fp32 if self.final is not None else ()

    @property
    def kept(self) -> dict[str, tuple[str, ...]]:
        """Group -> its nodes kept in FP32, for every group with at least one."""
        return self.kept_by_group(self.kept_nodes)

    def kept_by_group(self, nodes: Sequence[str]) -> dict[str, tuple[str, ...]]:
        chosen = set(nodes)
        return {g: tuple(n for n in names if n in chosen) for g, names in self.groups.items() if chosen & set(names)}

    def describe(self, nodes: Sequence[str]) -> str:
        parts = []
        for g, kept in self.kept_by_group(nodes).items():
            whole = len(kept) == len(self.groups[g])
            parts.append(g if whole else f"{g} [{', '.join(self.part_name(g, n) for n in kept)}]")
        return ", ".join(parts)

    def part_name(self, group: str, node: str) -> str:
        """A node's label relative to its group: ``mlp.fc2``, ``matmul_1``, ``conv.double_conv.1``."""
        return self.labels.get(node, node).removeprefix(group).lstrip(".:") or node

    @property
    def openvino_met(self) -> bool | None:
        """Whether the graph meets :data:`ENGINE_TARGET` on OpenVINO too (None: not measured there)."""
        return None if self.openvino is None else self.openvino.mean >= ENGINE_TARGET

    @property
    def refused_engines(self) -> tuple[str, ...]:
        """Engines the written graph missed the target on (``ModelInfo.refused_engines``)."""
        return ("openvino",) if self.openvino_met is False else ()

    def best_ms(self, graph: str) -> float | None:
        """The graph's ("fp32", "int8") lowest ms/frame over the engines measured (on OpenVINO
        only where it meets the target there)."""
        ms = [v for k, v in self.latency_ms.items() if k == graph or (
            k.startswith(f"{graph} ") and (graph == "fp32" or self.openvino_met))]
        return min(ms) if ms else None

    @property
    def faster(self) -> bool | None:
        """Whether the INT8 graph ran faster than FP32 here, each on its fastest engine
        (None: not measured)."""
        i8, f32 = self.best_ms("int8"), self.best_ms("fp32")
        return None if i8 is None or f32 is None else i8 < f32

    def refusal(self) -> str:
        """The one-line reason the graph is refused."""
        full, best = self.full, self.final
        head = (f"int8 graph agrees with FP32 on {100 * full.mean:.2f} % of labels (held-out frames) fully quantised"
                f" ({self.method}; measured on {self.kernels})") if full else "int8: no graph was measured"
        if not self.searched:
            tail = "; the accuracy-controlled search was off"
        else:
            tail = (f"; NNCF's accuracy control (up to {self.max_reverted} of {sum(map(len, self.groups.values()))}"
                    f" quantised ops back in FP32, {len(self.trials)} graphs measured)")
            if self.budget_exhausted:
                tail += f" {self.budget_note()}"
            if best is not None:
                tail += (f" reached at best {100 * best.mean:.2f} % keeping {len(self.kept_by_group(best.fp32))}"
                         f" groups ({len(best.fp32)} nodes) in FP32")
        if self.weights_only is not None:
            tail += f"; 8-bit weights alone (activations in FP32) agree on {100 * self.weights_only.mean:.2f} %"
        return f"{head}{tail}; at least {100 * self.target:.2f} % is required"

    def budget_note(self) -> str:
        """Where the search stopped on its budget, e.g. ``stopped by its 360 s budget
        (--int8-budget-s) after 41 of about 260 graphs (40 ranked, 1 reverted)``."""
        return (f"stopped by its {self.budget_s:g} s budget (--int8-budget-s) after {self.steps} of about"
                f" {self.expected_steps} graphs ({self.ranked} ranked, {self.steps - self.ranked} reverted)")

    def summary(self) -> str:
        """One line for the log."""
        f, g = self.full, self.final
        text = f"int8: {self.method}, {self.weight_range}; measured on {self.kernels}"
        if self.budget_exhausted:
            text += f"; search {self.budget_note()}, best graph so far kept"
        if g is None or f is None:
            return text
        if g.fp32:
            text += (f"; kept in FP32: {self.describe(g.fp32)} ({len(self.kept)} of {len(self.groups)} groups,"
                     f" {len(g.fp32)} nodes); agreement {100 * f.mean:.2f} % -> {100 * g.mean:.2f} %")
        else:
            text += f"; fully quantised, agreement {100 * g.mean:.2f} %"
        if self.openvino is not None:
            text += (f"; on OpenVINO agreement {100 * self.openvino.mean:.2f} % (worst {100 * self.openvino.worst:.2f} %)"
                     + ("" if self.openvino_met else f": BELOW the contract's {100 * ENGINE_TARGET:g} %, the runtime will not run it on OpenVINO"))
        elif self.openvino_note:
            text += f"; OpenVINO not measured: {self.openvino_note}"
        if self.latency_ms:
            text += "; ms/frame " + ", ".join(f"{k} {v:.1f}" for k, v in self.latency_ms.items())
        if self.faster is False:
            text += "; INT8 runs SLOWER than FP32 on this host: keep the FP32 export here"
        return text

    def to_dict(self) -> dict[str, object]:
        def trial(t: Trial | None):
            return None if t is None else {"fp32": list(t.fp32), "mean": t.mean, "worst": t.worst,
                                           "per_frame": list(t.per_frame)}

        return {
            "target": self.target, "method": self.method, "kernels": self.kernels, "weight_range": self.weight_range,
            "met": self.met, "full": trial(self.full), "weights_only": trial(self.weights_only),
            "final": trial(self.final), "kept": {g: [self.part_name(g, n) for n in ns] for g, ns in self.kept.items()},
            "kept_nodes": list(self.kept_nodes), "n_groups": len(self.groups),
            "n_nodes": sum(len(v) for v in self.groups.values()), "searched": self.searched,
            "max_reverted": self.max_reverted, "trials": [trial(t) for t in self.trials],
            "latency_ms": self.latency_ms, "faster_than_fp32": self.faster,
            "openvino": trial(self.openvino), "openvino_met": self.openvino_met, "openvino_note": self.openvino_note,
            "refused_engines": list(self.refused_engines),
            "calibration_peak_rss_mb": self.calibration_peak_rss_mb, "timings_s": self.timings_s,
            "budget_s": self.budget_s, "budget_exhausted": self.budget_exhausted, "steps": self.steps,
            "ranked": self.ranked, "expected_steps": self.expected_steps, "stopped_at_s": self.stopped_at_s,
            "longest_step_s": self.longest_step_s,
        }


def activation_quantisers(model: onnx.ModelProto) -> int:
    """QuantizeLinear nodes on activations (not on an initialiser): about the number of
    groups NNCF's accuracy control ranks (a group cuts at least one of them)."""
    inits = {i.name for i in model.graph.initializer}
    return sum(n.op_type == "QuantizeLinear" and n.input[0] not in inits for n in model.graph.node)


def search_int8(fp32_path: Path, out_path: Path, calibration: Sequence[Frame], held_out: Sequence[Frame],
                target: float, options: Int8Options | None = None, *, features: dict | None = None,
                clock: Callable[[], float] = time.perf_counter) -> Int8Report:
    """Quantise ``fp32_path`` with NNCF (see the module docstring), measure it on ``held_out``
    against the FP32 labels, and write it to ``out_path`` only where it meets ``target``;
    otherwise nothing is written and :meth:`Int8Report.refusal` says why. The search stops on
    :attr:`Int8Options.budget_s` (seconds of ``clock`` from the start) with the best graph so
    far. ``features``: the host's kernels (default :func:`omniunet_edge.check.host.cpu_features`,
    a seam for tests); ``clock``: seconds (a seam for tests: no wall clock in them)."""
    os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")  # the export never reports home
    import nncf
    from nncf.quantization.advanced_parameters import (
        AdvancedAccuracyRestorerParameters,
        AdvancedQuantizationParameters,
        OverflowFix,
    )

    from omniunet_edge.check.host import cpu_features

    nncf.set_log_level(logging.WARNING)  # its per-op lines; the report says what it did
    opts = options or Int8Options()
    if not calibration:
        raise ExportError("INT8 needs calibration frames")
    if not held_out:
        raise ExportError("INT8 needs held-out frames")
    features = cpu_features() if features is None else features
    fix, why = weight_range(features, opts.symmetric)
    preset = nncf.QuantizationPreset.PERFORMANCE if opts.symmetric else nncf.QuantizationPreset.MIXED
    report = Int8Report(target=target, kernels=host_kernels(features), weight_range=why,
                        method=f"NNCF {preset.value} (transformer: SmoothQuant, fast bias correction)",
                        budget_s=float(opts.budget_s))
    t0 = clock()
    fp32 = onnx.load(str(fp32_path))
    report.labels = {n.name: node_label(n) for n in fp32.graph.node}
    held = HeldOut(fp32_path, held_out)
    full_q: set[str] | None = None
    candidates = quantisable_groups(fp32)
    best: list = [None, None]  # (trial, its graph): what a search stopped on its budget keeps
    last_check = [0.0, 0.0]  # (clock at the last budget check, at the last progress line)

    def budget_check() -> None:
        """Before each graph of the search: count it, log progress, stop on the budget."""
        now = clock() - t0
        if report.steps or report.expected_steps:
            report.longest_step_s = max(report.longest_step_s, now - last_check[0])
        last_check[0] = now
        if not report.expected_steps:  # the first graph of the search: say what it may cost
            full = report.trials[0]
            report.expected_steps = activation_quantisers(best[1]) + report.max_reverted
            one = report.timings_s.get("full graph", 0.0)
            log.info("int8: fully quantised %.2f %% < target %.2f %%: NNCF's accuracy control ranks up to about"
                     " %d groups of quantisers (a graph each on %d held-out frame) and returns up to %d ops to FP32 (a graph"
                     " each on %d frames): about %d graphs; one took %.1f s here, so a whole search is about %.0f"
                     " min; budget %.0f s (--int8-budget-s), %.0f s spent, then the best graph so far is taken",
                     100 * full.mean, 100 * target, report.expected_steps - report.max_reverted,
                     RANKING_SUBSET_SIZE, report.max_reverted, len(held.frames), report.expected_steps, one,
                     report.expected_steps * one / 60, opts.budget_s, now)
        if now > opts.budget_s:
            report.budget_exhausted = True
            report.stopped_at_s = now
            raise _OutOfBudget
        if now - last_check[1] >= PROGRESS_EVERY_S:
            last_check[1] = now
            log.info("int8 search: graph %d of about %d (%d ranked, %d reverted), %.0f s of %.0f s",
                     report.steps + 1, report.expected_steps, report.ranked, report.steps - report.ranked, now,
                     opts.budget_s)

    def measured(model: onnx.ModelProto, items) -> tuple[float, list[float]]:
        nonlocal full_q
        searching = bool(report.trials) and opts.search  # the fully quantised graph is measured
        if searching:
            budget_check()
        if opts.symmetric:  # measure the graph that is written: TensorRT's signed Q/DQ
            signed_activations(model)
        idx = list(items)
        t = clock()
        per = held.per_frame(model, idx)
        q = quantised_nodes(model)
        trial = None
        if q and len(idx) == len(held.frames):  # a quantised graph on every frame: a trial
            if full_q is None:
                full_q = q
                report.timings_s["full graph"] = clock() - t
            trial = Trial(tuple(n for g in candidates.values() for n in g if n in full_q - q), per)
            report.trials.append(trial)
            if best[0] is None or trial.mean > best[0].mean:
                best[:] = [trial, model]
        if searching:
            report.steps += 1
            report.ranked += trial is None
        return float(np.mean(per)), list(per)

    common = dict(preset=preset, model_type=nncf.ModelType.TRANSFORMER, subset_size=len(calibration),
                  ignored_scope=nncf.IgnoredScope(names=head_and_logits_nodes(fp32)),
                  advanced_quantization_parameters=AdvancedQuantizationParameters(overflow_fix=OverflowFix(fix)))
    calib = nncf.Dataset(list(calibration), feeds)
    memory.reset_peak_rss()
    if opts.search:
        n_ops = sum(n.op_type in INT8_OPS for n in fp32.graph.node)
        report.searched = True
        report.max_reverted = int(n_ops * MAX_REVERTED_FRACTION) if opts.max_reverted is None else opts.max_reverted
        try:
            q = nncf.quantize_with_accuracy_control(
                fp32, calib, nncf.Dataset(list(range(len(held.frames)))), measured, max_drop=1.0 - target,
                drop_type=nncf.DropType.ABSOLUTE,
                advanced_accuracy_restorer_parameters=AdvancedAccuracyRestorerParameters(
                    max_num_iterations=report.max_reverted, ranking_subset_size=RANKING_SUBSET_SIZE), **common)
        except _OutOfBudget:
            q = best[1]  # the best graph measured on every held-out frame
            log.info("int8 search %s", report.budget_note())
    else:
        adv = common.pop("advanced_quantization_parameters")
        q = nncf.quantize(fp32, calib, advanced_parameters=adv, **common)
        measured(q, range(len(held.frames)))
    if opts.symmetric:
        signed_activations(q)  # in place, idempotent: NNCF's graph after its last measurement
    report.calibration_peak_rss_mb = memory.peak_rss_mb()
    report.timings_s["quantise"] = clock() - t0
    if not report.trials:  # NNCF quantised nothing
        raise ExportError("int8: NNCF returned a graph with no quantised op")
    report.groups = {g: tuple(n for n in ns if n in full_q) for g, ns in candidates.items() if set(ns) & full_q}
    report.full = report.trials[0]
    final_q = quantised_nodes(q)  # the graph returned: its trial is the last one measured of it
    if report.budget_exhausted:
        report.final = best[0]
    else:
        report.final = next((t for t in reversed(report.trials)
                             if set(t.fp32) == {n for ns in report.groups.values() for n in ns} - final_q), None)
    if report.final is None:  # returned without a full measurement of its own
        kept = tuple(n for ns in report.groups.values() for n in ns if n not in final_q)
        report.final = Trial(kept, held.per_frame(q))
    best.clear()
    if not report.met:
        if not report.budget_exhausted:  # one graph more: not past a spent budget
            report.weights_only = Trial((), held.per_frame(weights_only_graph(q)))
        log.info("%s", report.summary())
        return report
    onnx.save(q, str(out_path))
    if opts.measure_latency:
        engines = engines_here()
        if "openvino" in engines:
            try:
                report.openvino = Trial((), held.per_frame(Path(out_path), engine="openvino"))
            except Exception as exc:  # OpenVINO's own exception types: its refusal is a figure here
                report.openvino_note = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
                engines = ("onnxruntime",)
        else:
            report.openvino_note = "OpenVINO is not installed"
        report.latency_ms = latency_ms({"fp32": Path(fp32_path), "int8": Path(out_path)}, held.frames[0],
                                       engines=engines)
    report.timings_s["total"] = clock() - t0
    log.info("%s", report.summary())
    return report
