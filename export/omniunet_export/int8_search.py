"""INT8 that finds its own mixed precision: the calibration method is chosen by agreement,
and when the fully quantised graph misses the label-agreement target a search keeps the few
most sensitive blocks in FP32.

Everything goes through ``onnxruntime.quantization`` (1.32):

1. **Calibrate once per method.** ``minmax`` on every calibration frame; ``percentile`` and
   ``entropy`` from one shared histogram pass (each calibrator's graph run in priority-based
   node order, :func:`_priority_ordered`: less than half the memory) (value histograms of :data:`HISTOGRAM_BINS`
   bins, ORT's ``HistogramCollector``) on the first :data:`HISTOGRAM_FRAMES` frames. Frames
   are fed one at a time, so a pass holds one frame's activations, not all of them. The
   entropy thresholds are ORT's ``get_entropy_threshold`` arithmetic, vectorised
   (:func:`entropy_threshold`, equal to it; 10x faster). Each method's tensor ranges are
   written once as an ORT calibration cache (``save_tensors_data``); every later
   ``quantize_static`` (any ``nodes_to_exclude``) loads them (``calibration_cache_path``)
   instead of running the model again. SmoothQuant (``extra_options={"SmoothQuant": True}``)
   is tried too where neural-compressor is installed, otherwise skipped with a logged line.
2. **Pick the method by agreement** (``auto``): each method's fully quantised graph is
   measured against the FP32 labels on the held-out frames; min-max goes first and, if it
   meets the target, the others are not tried. A fixed method is used as given.
3. **Search** (when the best full graph misses the target and the search is on).
   Quantisable nodes (MatMul, Conv, ConvTranspose less the logits and head, which stay FP32)
   are grouped by the module that made them (``pkg.torch.onnx.name_scopes`` metadata of the
   exporter): a Swin block ``trunk.layers.N.blocks.M``, a patch merging
   ``trunk.layers.N.downsample``, a tokenizer ``trunk.patch_embed``/``add_patch_embed_K``, a
   decoder stage ``upK``; a node without the metadata is its own group, and
   ``granularity="node"`` makes every node one.

   Candidates are measured on one *switchable* graph (:func:`switchable_graph`): the fully
   quantised QDQ graph with each quantised node input behind a run-time flag, so a candidate
   costs one run per frame of one session instead of a ``quantize_static`` call and a new
   session (on the reduced architecture it gives the real graphs' agreement to 0.2 % or
   better). Sensitivity is measured rather than estimated: the label disagreement on the first
   held-out frame when a unit alone is quantised; first each stage (``trunk.layers.N``, the
   tokenizers, each ``upK``), then one by one the blocks of the stages costing at least
   :data:`EXPAND_RATIO` of the worst stage (the others stay whole units). ``ranking="sqnr"``
   ranks instead with ORT's QDQ debugging helpers (``modify_model_output_intermediate_tensors``,
   ``collect_activations``, ``create_activation_matching``, ``compute_activation_error``,
   ``create_weight_matching``, ``compute_weight_error``): each group's worst activation or
   weight SQNR, from one run; cheaper, but a poor predictor of label damage on these
   networks (it puts the deep, low-resolution stages first, where the high-resolution
   ones flip the labels).

   The k most sensitive units are kept in FP32 for k = 1, 2, 4, ... until the target plus
   :data:`SIM_MARGIN` holds (a failing candidate stops at the first frame that makes it
   unreachable), then k is bisected down to the smallest that holds; a unit that would take
   the FP32 nodes past the cap (a whole unranked stage) is passed over for the next ones. Parts of the kept groups that the target does
   not need (a block's MLP or attention, a decoder stage's up-convolution or convolutions) are
   quantised again, at most :data:`PRUNE_TRIALS` tries. The answer is then built for real
   (``quantize_static`` with ``nodes_to_exclude``, from the cached ranges) and measured on the
   held-out frames; should it miss, the pruned parts come back, then the next units. At most
   :data:`MAX_KEPT_FRACTION` of the quantisable nodes may stay FP32, and the method choice and
   search stop when their time budget (:data:`SEARCH_BUDGET_S` from the end of the first
   calibration) is spent.
3b. **Extended.** Where the fully quantised graph already meets the target, the ops between
   its MatMuls and convolutions (:data:`EXTENDED_OPS`: Add, Mul, Transpose, Reshape, Concat,
   Split, Gather, GatherND, Slice) are quantised too, from ranges calibrated for them by the
   chosen method; that graph is kept when it meets the target as well and runs faster than
   the plain one (interleaved, one process). On weights trained on synthetic scenes
   (``benchmarks/train_synthetic.py``) at 720x900 it ran 640 ms a frame against 778 ms, at the
   same 99.98 % agreement (``benchmarks/results/int8/20261213T205710_weight_sets_720x900.json``).
   Not with symmetric (TensorRT) activations, nor after a search.
4. **Cost.** The latency of the FP32, fully quantised and final graphs (median of
   :data:`LATENCY_RUNS` interleaved runs, two graphs at a time, one process) and what each
   kept group costs: the
   time of its nodes in the final graph less that in the fully quantised one (ORT's
   profiler; the Q/DQ nodes between groups count only in the totals).

The search is measured on the held-out frames it is then gated on (the target is the gate's),
so it cannot make a graph pass that disagrees there; choosing among candidates on those frames
makes the figure slightly optimistic for unseen ones.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import logging
import math
import re
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from omniunet_edge import contract, memory
from omniunet_edge.memory import peak_rss_mb, reset_peak_rss  # noqa: F401  (re-exported for the weight-set script)
from omniunet_edge.errors import ExportError

log = logging.getLogger(__name__)

#: Op types INT8 covers; everything else stays FP32.
INT8_OPS = ["MatMul", "Gemm", "Conv", "ConvTranspose"]
#: Ops the extended graph quantises besides :data:`INT8_OPS` (step 3b): the elementwise and
#: data-movement ops between the quantised MatMuls, whose Q/DQ pairs the plain graph spends
#: its time on. Not Softmax: ONNX Runtime's QLinearSoftmax took 79 ms a frame where the float
#: one took 50 (weights trained on synthetic scenes, 720x900, profiled).
EXTENDED_OPS = ("Add", "Mul", "Transpose", "Reshape", "Concat", "Split", "Gather", "GatherND", "Slice")
#: Calibration methods, cheapest first (the order ``auto`` tries them in).
METHODS = ("minmax", "percentile", "entropy")
CALIBRATIONS = (*METHODS, "auto")
#: Frames of a histogram pass (percentile, entropy); min-max uses every calibration frame.
HISTOGRAM_FRAMES = 4
#: Bins of the value histograms: entropy thresholds are searched between a quarter of the
#: range and all of it (ORT's default through ``quantize_static``, 128 bins, leaves it only
#: the full range, i.e. min-max).
HISTOGRAM_BINS = 512
ENTROPY_QUANTIZED_BINS = 128
PERCENTILE = 99.999
#: At most this fraction of the quantisable nodes may stay FP32.
MAX_KEPT_FRACTION = 0.5
#: Seconds the method choice and search may take after the first calibration.
SEARCH_BUDGET_S = 360.0
LATENCY_RUNS = 3
#: Held-out frames the sensitivity ranking runs on (the first ones).
RANKING_FRAMES = 1
RANKINGS = ("measured", "sqnr")
#: The simulation must clear the target by this much (it differs from the real graphs by
#: up to 0.2 % of labels, mostly less) before a real graph is built.
SIM_MARGIN = 0.001
#: At most this many simulated trials re-quantise parts of the kept groups.
PRUNE_TRIALS = 6
#: A stage's blocks are ranked one by one when the stage alone costs at least this fraction
#: of the worst stage's label disagreement; the others stay whole units.
EXPAND_RATIO = 0.25

Frame = tuple[np.ndarray, np.ndarray]

_GROUP_RE = re.compile(
    r"^(?:model\.)?(trunk\.layers\.\d+\.(?:blocks\.\d+|downsample)|trunk\.(?:add_)?patch_embed(?:_\d+)?|up\d+|outc)$"
)


@dataclass(frozen=True)
class Int8Options:
    """How the INT8 graph is made; the defaults are the export's."""

    #: ``"minmax"``, ``"percentile"``, ``"entropy"``, or ``"auto"`` (chosen by agreement).
    calibration: str = "auto"
    #: Search for groups to keep in FP32 when full quantisation misses the target.
    search: bool = True
    #: int8 activations with zero point 0 (TensorRT) instead of uint8.
    symmetric: bool = False
    #: ``"block"`` (module groups, see the module docstring) or ``"node"``.
    granularity: str = "block"
    #: ``"measured"`` (label damage of each group alone, simulated) or ``"sqnr"`` (ORT's QDQ
    #: debugging helpers, one run).
    ranking: str = "measured"
    #: Re-quantise the nodes of kept groups the target does not need.
    prune_nodes: bool = True
    #: Seconds for the method choice and search (None: :data:`SEARCH_BUDGET_S`).
    budget_s: float | None = None
    #: Measure latencies (FP32, full, final, per kept group).
    measure_latency: bool = True
    #: Where full quantisation meets the target, also try :data:`EXTENDED_OPS` quantised and
    #: keep that graph when it meets the target too and runs faster (step 3b).
    extend: bool = True

    def __post_init__(self) -> None:
        if self.calibration not in CALIBRATIONS:
            raise ExportError(f"INT8 calibration must be one of {', '.join(CALIBRATIONS)}, got {self.calibration!r}")
        if self.granularity not in ("block", "node"):
            raise ExportError(f"INT8 search granularity must be 'block' or 'node', got {self.granularity!r}")
        if self.ranking not in RANKINGS:
            raise ExportError(f"INT8 search ranking must be one of {', '.join(RANKINGS)}, got {self.ranking!r}")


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
    """One candidate the search measured: ``fp32`` nodes kept in FP32, the rest quantised;
    ``simulated`` on the switchable graph, else on a real ``quantize_static`` graph."""

    method: str
    fp32: tuple[str, ...]
    per_frame: tuple[float, ...]
    simulated: bool = False


@dataclass
class Int8Report:
    """What the INT8 lowering did; ``lower_precision`` attaches it to its :class:`Agreement`."""

    target: float
    method: str = ""
    #: Fully quantised agreement (mean) per calibration method measured.
    methods: dict[str, float] = field(default_factory=dict)
    #: Methods not tried, and why.
    skipped: dict[str, str] = field(default_factory=dict)
    full: Trial | None = None
    #: The fully quantised graph with float activations (8-bit weights alone), measured when
    #: the full graph misses the target: how much of the agreement the weights spend.
    weights_only: Trial | None = None
    final: Trial | None = None
    trials: list[Trial] = field(default_factory=list)
    #: Group -> its quantisable nodes, in graph order.
    groups: dict[str, tuple[str, ...]] = field(default_factory=dict)
    #: Node -> a readable name (module path, and op where a module has several).
    labels: dict[str, str] = field(default_factory=dict)
    ranking_kind: str = ""
    #: (group, score), most sensitive first: label disagreement alone ("measured") or worst
    #: SQNR dB ("sqnr"); empty when no search ran.
    ranking: list[tuple[str, float]] = field(default_factory=list)
    #: Ranked unit -> its groups (a unit is a group, or a whole stage whose blocks were not ranked).
    units: dict[str, tuple[str, ...]] = field(default_factory=dict)
    searched: bool = False
    #: Nodes the search may keep in FP32 at most.
    max_kept: int = 0
    budget_spent: bool = False
    simulated_runs: int = 0
    latency_ms: dict[str, float] = field(default_factory=dict)
    #: ms a frame that keeping each group in FP32 costs (final graph minus the same with it quantised).
    group_cost_ms: dict[str, float] = field(default_factory=dict)
    calibration_s: dict[str, float] = field(default_factory=dict)
    calibration_peak_rss_mb: dict[str, float] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    #: Step 3b: the extended graph's trial and ms a frame beside the plain one's, whether it
    #: was kept, or why it was not tried (``extended_skipped``).
    extended: Trial | None = None
    extended_ms: dict[str, float] = field(default_factory=dict)
    extended_kept: bool = False
    extended_skipped: str = ""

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
    def best(self) -> Trial | None:
        """The best real trial (simulated ones where no real one was made)."""
        real = [t for t in self.trials if not t.simulated] or self.trials
        return max(real, key=lambda t: (t.mean, -len(t.fp32))) if real else None

    def methods_text(self) -> str:
        parts = [f"{m} {100 * a:.2f} %" for m, a in self.methods.items()]
        parts += [f"{m} skipped ({why})" for m, why in self.skipped.items()]
        return ", ".join(parts)

    def refusal(self) -> str:
        """The one-line reason the graph is refused."""
        full = self.full
        head = (f"int8 graph agrees with FP32 on {100 * full.mean:.2f} % of labels (held-out frames) fully quantised"
                f" ({self.method} calibration; tried {self.methods_text()})") if full else "int8: no graph was measured"
        if not self.searched:
            tail = "; the mixed-precision search was off"
        else:
            best = self.best
            sims = sum(t.simulated for t in self.trials)
            reals = sum(not t.simulated and bool(t.fp32) for t in self.trials)
            tail = (f"; the mixed-precision search ({len(self.groups)} groups ranked by {self.ranking_kind} sensitivity,"
                    f" up to {self.max_kept} of {sum(map(len, self.groups.values()))} nodes in FP32,"
                    f" {sims} simulated and {reals} real trials"
                    f"{', time budget spent' if self.budget_spent else ''})")
            if best is not None:
                n_groups = len(self.kept_by_group(best.fp32))
                tail += (f" reached at best {100 * best.mean:.2f} %{' (simulated)' if best.simulated else ''}"
                         f" keeping {n_groups} groups ({len(best.fp32)} nodes) in FP32")
        if self.weights_only is not None:
            w = self.weights_only
            tail += f"; 8-bit weights alone (activations in FP32) agree on {100 * w.mean:.2f} %"
        return f"{head}{tail}; at least {100 * self.target:.2f} % is required"

    def summary(self) -> str:
        """One line for the log."""
        f, g = self.full, self.final
        text = f"int8: {self.method} calibration ({self.methods_text()})"
        if g is None or f is None:
            return text
        if g.fp32:
            text += (f"; kept in FP32: {self.describe(g.fp32)} ({len(self.kept)} of {len(self.groups)} groups,"
                     f" {len(g.fp32)} nodes); agreement {100 * f.mean:.2f} % -> {100 * g.mean:.2f} %")
        else:
            text += f"; fully quantised, agreement {100 * g.mean:.2f} %"
        if self.extended is not None:
            text += (f"; {'extended' if self.extended_kept else 'not extended'} (Add, Transpose and the other ops"
                     f" between them quantised too: agreement {100 * self.extended.mean:.2f} %"
                     + (", ms/frame " + ", ".join(f"{k} {v:.1f}" for k, v in self.extended_ms.items())
                        if self.extended_ms else "") + ")")
        if self.latency_ms:
            text += "; ms/frame " + ", ".join(f"{k} {v:.1f}" for k, v in self.latency_ms.items())
        if self.group_cost_ms:
            text += " (FP32 cost " + ", ".join(f"{k} {v:+.1f}" for k, v in self.group_cost_ms.items()) + ")"
        return text

    def to_dict(self) -> dict[str, object]:
        def trial(t: Trial | None):
            return None if t is None else {"method": t.method, "fp32": list(t.fp32), "mean": t.mean, "worst": t.worst,
                                           "per_frame": list(t.per_frame), "simulated": t.simulated}

        return {
            "target": self.target, "method": self.method, "methods": self.methods, "skipped": self.skipped,
            "met": self.met, "full": trial(self.full), "weights_only": trial(self.weights_only),
            "final": trial(self.final),
            "kept": {g: [self.part_name(g, n) for n in ns] for g, ns in self.kept.items()},
            "kept_nodes": list(self.kept_nodes), "n_groups": len(self.groups),
            "n_nodes": sum(len(v) for v in self.groups.values()),
            "searched": self.searched, "ranking_kind": self.ranking_kind, "max_kept": self.max_kept,
            "budget_spent": self.budget_spent, "simulated_runs": self.simulated_runs,
            "trials": [trial(t) for t in self.trials], "ranking": [[g, s] for g, s in self.ranking],
            "latency_ms": self.latency_ms, "group_cost_ms": self.group_cost_ms,
            "calibration_s": self.calibration_s, "calibration_peak_rss_mb": self.calibration_peak_rss_mb,
            "timings_s": self.timings_s,
            "extended": {"trial": trial(self.extended), "ms": self.extended_ms, "kept": self.extended_kept,
                         "skipped": self.extended_skipped or None, "ops": list(EXTENDED_OPS)},
        }


# ---------------------------------------------------------------------------------------
# Graph structure
# ---------------------------------------------------------------------------------------


def head_and_logits_nodes(model: onnx.ModelProto) -> list[str]:
    """Nodes that must stay FP32: the one producing ``logits`` (the last conv) and every
    node downstream of it (the bicubic head)."""
    graph = model.graph
    keep = set()
    logit_producers = [n for n in graph.node if contract.OUTPUT_LOGITS in n.output]
    downstream = {contract.OUTPUT_LOGITS}
    for n in graph.node:
        if any(i in downstream for i in n.input):
            downstream.update(n.output)
            keep.add(n.name)
    keep.update(n.name for n in logit_producers)
    return sorted(keep)


def _scopes(node: onnx.NodeProto) -> list[str]:
    """The exporter's module scopes of a node, outermost first (``pkg.torch.onnx.name_scopes``)."""
    for prop in node.metadata_props:
        if prop.key == "pkg.torch.onnx.name_scopes":
            return [s.strip().strip("'\"") for s in prop.value.strip("[]").split(",")]
    return []


def node_group(node: onnx.NodeProto) -> str:
    """The module group of a node: its deepest name scope that is a Swin block, a patch
    merging, a tokenizer or a decoder stage; the node's own name where it has none."""
    for scope in reversed(_scopes(node)):
        m = _GROUP_RE.match(scope)
        if m:
            return m.group(1)
    return node.name


def node_label(node: onnx.NodeProto) -> str:
    """A readable name: the node's deepest module scope (``trunk.layers.0.blocks.1.mlp.fc2``),
    with the op where that scope is a block (``trunk.layers.0.blocks.1:matmul_1``, an
    attention product); the node's name where it has no scope."""
    scopes = _scopes(node)
    modules = [s for s in scopes if s.startswith("model")]
    if not modules:
        return node.name
    deepest = modules[-1].removeprefix("model.")
    if _GROUP_RE.match(deepest) or deepest.rsplit(".", 1)[-1] in ("mlp", "attn"):
        return f"{deepest}:{scopes[-1]}"
    return deepest


def quantisable_groups(model: onnx.ModelProto, granularity: str = "block") -> dict[str, tuple[str, ...]]:
    """Group name -> names of its quantisable nodes, in graph order (the head excluded)."""
    fixed = set(head_and_logits_nodes(model))
    groups: dict[str, list[str]] = {}
    for n in model.graph.node:
        if n.op_type in INT8_OPS and n.name not in fixed:
            key = node_group(n) if granularity == "block" else n.name
            groups.setdefault(key, []).append(n.name)
    return {k: tuple(v) for k, v in groups.items()}


# ---------------------------------------------------------------------------------------
# Measuring
# ---------------------------------------------------------------------------------------


def _session(path: Path | str):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def _feeds(frame: Frame) -> dict[str, np.ndarray]:
    return {contract.INPUT_IMAGE: frame[0], contract.INPUT_MODALITIES: frame[1]}


class HeldOut:
    """The FP32 graph's labels on the held-out frames, computed once; candidates are
    compared against them."""

    def __init__(self, reference: Path, frames: Sequence[Frame]) -> None:
        self.frames = list(frames)
        sess = _session(reference)
        self.labels = [sess.run([contract.OUTPUT_LABELS], _feeds(f))[0] for f in self.frames]

    def per_frame(self, candidate: Path) -> tuple[float, ...]:
        sess = _session(candidate)
        return tuple(float(np.mean(sess.run([contract.OUTPUT_LABELS], _feeds(f))[0] == ref))
                     for f, ref in zip(self.frames, self.labels))


def latency_ms(paths: dict[str, Path], frame: Frame, runs: int = LATENCY_RUNS) -> dict[str, float]:
    """Median ms a frame of each graph: one warm-up each, then ``runs`` rounds, interleaved."""
    sessions = {k: _session(p) for k, p in paths.items()}
    feeds = _feeds(frame)
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for s in sessions.values():
        s.run(None, feeds)
    for _ in range(runs):
        for k, s in sessions.items():
            t0 = time.perf_counter()
            s.run(None, feeds)
            times[k].append(1000 * (time.perf_counter() - t0))
    return {k: statistics.median(v) for k, v in times.items()}


# ---------------------------------------------------------------------------------------
# Calibration and quantisation
# ---------------------------------------------------------------------------------------


def _reader(frames: Sequence[Frame]):
    from onnxruntime.quantization import CalibrationDataReader

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter(frames)

        def get_next(self):
            frame = next(self._it, None)
            return None if frame is None else _feeds(frame)

        def __len__(self) -> int:
            return len(frames)

    return Reader()


def _method_enum(method: str):
    from onnxruntime.quantization import CalibrationMethod

    return {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
            "entropy": CalibrationMethod.Entropy, "smoothquant": CalibrationMethod.MinMax}[method]


def entropy_threshold(histogram: tuple, num_quantized_bins: int = ENTROPY_QUANTIZED_BINS) -> tuple:
    """``HistogramCollector.get_entropy_threshold`` of ONNX Runtime 1.32, the same arithmetic
    (candidate windows, bin merging with int64 truncation, ``smooth_distribution``, its KL
    ``entropy``) with the per-bin Python loops vectorised: ~0.12 s -> ~0.01 s a 512-bin
    tensor, the difference between 40 s and 4 s for the published architecture."""
    from onnxruntime.quantization.calibrate import entropy, smooth_distribution

    hist, hist_edges = histogram[0], histogram[1]
    num_bins = hist.size
    zero_bin_index = num_bins // 2
    half_q = num_quantized_bins // 2
    dtype = hist_edges.dtype
    kl_divergence = np.zeros(zero_bin_index - half_q + 1)
    thresholds = []
    cum = np.concatenate([[0], np.cumsum(hist)])  # exact: int64
    for i in range(half_q, zero_bin_index + 1):
        start = zero_bin_index - i
        end = min(zero_bin_index + i + 1, num_bins)
        thresholds.append((hist_edges[start], hist_edges[end]))
        sliced = hist[start:end]
        p = sliced.copy()
        p[0] += cum[start]
        p[-1] += cum[-1] - cum[end]
        nonzeros = (p != 0).astype(np.int64)
        merged = sliced.size // num_quantized_bins
        span = merged * num_quantized_bins
        quantized = sliced[:span].reshape(num_quantized_bins, merged).sum(axis=1)
        quantized[-1] += sliced[span:].sum()
        norm = nonzeros[:span].reshape(num_quantized_bins, merged).sum(axis=1)
        values = np.where(norm != 0, quantized / np.where(norm == 0, 1, norm), 0.0)
        q = np.zeros(p.size, dtype=np.int64)
        q[:span] = np.repeat(values, merged).astype(np.int64)
        p = smooth_distribution(p)
        q = smooth_distribution(q)
        div = np.array(np.inf, dtype=dtype) if p is None or q is None else np.array(entropy(p, q), dtype=dtype)
        kl_divergence[i - half_q] = div
    optimal = thresholds[int(np.argmin(kl_divergence))]
    min_value, max_value = histogram[2], histogram[3]
    if optimal[0] < min_value:
        optimal = (min_value, optimal[1])
    if optimal[1] > max_value:
        optimal = (optimal[0], max_value)
    return optimal


def _priority_ordered(cal, augmented: Path) -> None:
    """Give an ONNX Runtime calibrator a session of its augmented graph (each calibrated
    tensor also feeds a reduction or a graph output) that runs in priority-based node order
    instead of the default. Its own session (``create_inference_session``: optimisations off,
    default order) peaked at 5.5 GB for 3 frames of the published architecture at 720x900;
    this one at 2.3 GB, 1.3x faster, with every range equal (measured on the timm weight set).
    Where this onnxruntime has no execution-order setting, the calibrator keeps its own."""
    import onnxruntime as ort

    order = getattr(getattr(ort, "ExecutionOrder", None), "PRIORITY_BASED", None)
    if order is None:
        return
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # as the calibrator's own
    so.execution_order = order
    so.log_severity_level = 3
    cal.infer_session = None  # its own session goes before the new one is made
    cal.infer_session = ort.InferenceSession(str(augmented), so, providers=cal.execution_providers)


def calibrate(fp32_path: Path, frames: Sequence[Frame], methods: Sequence[str], workdir: Path,
              report: Int8Report | None = None, op_types: Sequence[str] = tuple(INT8_OPS),
              tag: str = "") -> dict[str, Path]:
    """Tensor ranges of every method in ``methods`` for the tensors of ``op_types`` nodes
    (min-max on every frame; percentile and entropy from one histogram pass on the first
    :data:`HISTOGRAM_FRAMES`), each written as an ONNX Runtime calibration cache; returns
    method -> cache path. Times and peak RSS go into ``report`` (names suffixed ``tag``)."""
    from onnxruntime.quantization.calibrate import (
        CalibrationMethod,
        TensorsData,
        create_calibrator,
        save_tensors_data,
    )

    out: dict[str, Path] = {}
    todo = [m for m in methods if m in METHODS]
    passes = (["minmax"] if "minmax" in todo else []) + (
        ["histogram"] if any(m in ("percentile", "entropy") for m in todo) else [])
    for kind in passes:
        t0 = time.perf_counter()
        exact_rss = memory.mark()
        aug = workdir / f"augmented_{kind}.onnx"
        with contextlib.redirect_stdout(io.StringIO()):  # ORT prints progress lines
            if kind == "minmax":
                cal = create_calibrator(fp32_path, list(op_types), augmented_model_path=str(aug),
                                        calibrate_method=CalibrationMethod.MinMax, extra_options={"symmetric": False})
                _priority_ordered(cal, aug)
                for f in frames:
                    cal.collect_data(_reader([f]))
                results = {"minmax": cal.compute_data()}
            else:
                cal = create_calibrator(fp32_path, list(op_types), augmented_model_path=str(aug),
                                        calibrate_method=CalibrationMethod.Entropy,
                                        extra_options={"num_bins": HISTOGRAM_BINS, "symmetric": False,
                                                       "num_quantized_bins": ENTROPY_QUANTIZED_BINS})
                _priority_ordered(cal, aug)
                for f in frames[:HISTOGRAM_FRAMES]:
                    cal.collect_data(_reader([f]))  # one frame's activations at a time
                collector = cal.collector
                results = {}
                if "percentile" in todo:
                    collector.method, collector.symmetric, collector.percentile = "percentile", False, PERCENTILE
                    results["percentile"] = TensorsData(CalibrationMethod.Percentile,
                                                        collector.compute_collection_result())
                if "entropy" in todo:
                    results["entropy"] = TensorsData(CalibrationMethod.Entropy, {
                        name: (*entropy_threshold(h, ENTROPY_QUANTIZED_BINS), *h[:2])
                        for name, h in collector.histogram_dict.items()})
        del cal
        aug.unlink(missing_ok=True)
        for m, data in results.items():
            out[m] = workdir / f"calibration_{m}{tag}.json"
            save_tensors_data(data, out[m])
        if report is not None:
            names = "+".join(results) + tag
            report.calibration_s[names] = time.perf_counter() - t0
            report.calibration_peak_rss_mb[names] = memory.hwm_mb() if exact_rss else float("nan")
        log.info("int8: %s%s calibration on %d frames in %.1f s", "/".join(results), tag,
                 len(frames) if kind == "minmax" else min(len(frames), HISTOGRAM_FRAMES), time.perf_counter() - t0)
    return out


def _quiet_preprocessing(record: logging.LogRecord) -> bool:
    """Drops ``quantize_static``'s advice to run ORT's pre-processing (the exporter's graph
    is already optimised by onnxscript), logged twice a call on the root logger."""
    return not str(record.msg).startswith("Please consider")


def quantize(fp32_path: Path, out_path: Path, method: str, cache: Path | None, exclude: Sequence[str] = (),
             symmetric: bool = False, calibration: Sequence[Frame] | None = None,
             op_types: Sequence[str] = tuple(INT8_OPS)) -> Path:
    """Static QDQ of the ``op_types`` nodes of ``fp32_path`` from the cached ranges ``cache``
    of ``method`` (calibrated for those op types), with the head and ``exclude`` (node names)
    in FP32. SmoothQuant needs ``calibration`` frames (it transforms the graph, so it cannot
    reuse a cache)."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    model = onnx.load(str(fp32_path), load_external_data=False)
    fixed = head_and_logits_nodes(model)
    del model
    extra: dict[str, object] = {"ActivationSymmetric": symmetric, "WeightSymmetric": True}
    reader = None
    if method == "smoothquant":
        extra.update({"SmoothQuant": True, "SmoothQuantAlpha": 0.5})
        reader, cache = _reader(list(calibration or [])), None
    root = logging.getLogger()
    root.addFilter(_quiet_preprocessing)
    try:
        quantize_static(
            str(fp32_path), str(out_path), reader,
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=list(op_types),
            per_channel=True,
            activation_type=QuantType.QInt8 if symmetric else QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=sorted(set(fixed) | set(exclude)),
            calibrate_method=_method_enum(method),
            extra_options=extra,
            calibration_cache_path=str(cache) if cache is not None else None,
        )
    finally:
        root.removeFilter(_quiet_preprocessing)
    return out_path


# ---------------------------------------------------------------------------------------
# Sensitivity
# ---------------------------------------------------------------------------------------


def rank_groups(fp32_path: Path, qdq_path: Path, frames: Sequence[Frame], groups: dict[str, tuple[str, ...]],
                workdir: Path) -> list[tuple[str, float]]:
    """Groups by sensitivity, most sensitive first: each group scores the worst SQNR (dB) of
    the activations its nodes read (pre- vs post-QDQ in the quantised graph, ORT's
    ``qdq_loss_debug``) and of its weights."""
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations,
        compute_activation_error,
        compute_weight_error,
        create_activation_matching,
        create_weight_matching,
        modify_model_output_intermediate_tensors,
    )

    fp32 = onnx.load(str(fp32_path))
    initializers = {i.name for i in fp32.graph.initializer}
    node_of = {n.name: n for n in fp32.graph.node}
    activation_of: dict[str, set[str]] = {}
    weight_of: dict[str, set[str]] = {}
    for g, names in groups.items():
        for name in names:
            for i in node_of[name].input:
                (weight_of if i in initializers else activation_of).setdefault(i, set()).add(g)
    del fp32, node_of

    # Save only what the comparison needs: Q inputs (pre) and DQ outputs (post) of activations.
    aug = workdir / "sensitivity.onnx"
    modify_model_output_intermediate_tensors(str(qdq_path), str(aug), ["QuantizeLinear", "DequantizeLinear"])
    m = onnx.load(str(aug))
    inits = {i.name for i in m.graph.initializer}
    weight_dq = {o for n in m.graph.node if n.op_type == "DequantizeLinear" and n.input[0] in inits for o in n.output}
    drop = {f"{o}_ReshapedSavedOutput" for o in weight_dq}
    keep_out = [o for o in m.graph.output if o.name not in drop]
    del m.graph.output[:]
    m.graph.output.extend(keep_out)
    keep_nodes = [n for n in m.graph.node if not (n.op_type == "Reshape" and n.output[0] in drop)]
    del m.graph.node[:]
    m.graph.node.extend(keep_nodes)
    onnx.save(m, str(aug))
    del m

    act_err: dict[str, list[float]] = {}
    for f in frames[:RANKING_FRAMES]:
        acts = collect_activations(str(aug), _reader([f]))  # one frame at a time
        matching = create_activation_matching(acts)
        for match in matching.values():
            match.setdefault("float", [])  # compute_activation_error reads it unconditionally
        for name, err in compute_activation_error(matching).items():
            act_err.setdefault(name, []).append(err["qdq_err"])
        del acts
    aug.unlink(missing_ok=True)
    with contextlib.redirect_stdout(io.StringIO()):
        w_err = compute_weight_error(create_weight_matching(str(fp32_path), str(qdq_path)))

    score = {g: math.inf for g in groups}
    for name, errs in act_err.items():
        for g in activation_of.get(name, ()):
            score[g] = min(score[g], float(np.mean(errs)))
    for name, err in w_err.items():
        for g in weight_of.get(name, ()):
            score[g] = min(score[g], float(err))
    order = {g: i for i, g in enumerate(groups)}
    return sorted(score.items(), key=lambda kv: (kv[1], order[kv[0]]))


# ---------------------------------------------------------------------------------------
# Simulation: one graph whose groups are switched between INT8 and FP32 at run time
# ---------------------------------------------------------------------------------------

FLAGS_INPUT = "int8_search_flags"


def weights_only_graph(qdq_path: Path) -> onnx.ModelProto:
    """The QDQ graph with its weights' DequantizeLinear nodes kept and every activation's
    QuantizeLinear/DequantizeLinear pair bypassed: 8-bit weights, float activations. No INT8
    kernel runs this way; its label agreement says how much of the target the weights
    alone already spend (:attr:`Int8Report.weights_only`)."""
    model = onnx.load(str(qdq_path))
    g = model.graph
    inits = {i.name for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    bypass: dict[str, str] = {}
    drop: set[int] = set()
    for n in g.node:
        if n.op_type != "DequantizeLinear" or n.input[0] in inits:
            continue
        q = producer.get(n.input[0])
        if q is None or q.op_type != "QuantizeLinear":
            continue
        bypass[n.output[0]] = q.input[0]
        drop.update((id(n), id(q)))
    outputs = {o.name for o in g.output}
    if outputs & set(bypass):
        raise ExportError("int8: a graph output is an activation's DequantizeLinear; cannot bypass it")
    kept = [n for n in g.node if id(n) not in drop]
    for n in kept:
        for k, name in enumerate(n.input):
            n.input[k] = bypass.get(name, name)
    del g.node[:]
    g.node.extend(kept)
    return model


def switchable_graph(fp32_path: Path, qdq_path: Path, nodes: Sequence[str]) -> onnx.ModelProto:
    """The fully quantised QDQ graph with every quantised input of every node behind a switch:
    ``If(flags[node] > 0.5)`` runs its QuantizeLinear/DequantizeLinear (a weight's
    DequantizeLinear), else passes the float value (the tensor before quantisation, the FP32
    weight or bias). ``flags`` (input :data:`FLAGS_INPUT`, one float per node of ``nodes``, in
    that order) chooses per run which nodes compute on quantised values, so any
    mixed-precision candidate is one run of one session, not a ``quantize_static`` call and a
    new session; only the branch taken runs (1.2-1.3x an FP32 run at 360x450, published
    architecture; ``Where`` on both values measured 14 % slower). An activation between two
    quantisable nodes is quantised when either is (as ``quantize_static`` does: the producer
    quantises its output, the consumer its input). Arithmetic is float on quantised values:
    INT8 kernels accumulate exactly in int32, so it agrees with the real graph up to rounding
    (0.2 % of labels at most seen); the search checks its answer on a real graph."""
    from onnx import TensorProto, helper

    q = onnx.load(str(qdq_path))
    f = onnx.load(str(fp32_path))
    f_inits = {i.name: i for i in f.graph.initializer}
    g = q.graph
    q_inits = {i.name for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    index = {name: i for i, name in enumerate(nodes)}
    pre: list[onnx.NodeProto] = []
    conds: dict[tuple[int, ...], str] = {}
    added: set[str] = set()

    def cond(idxs: set[int]) -> str:
        key = tuple(sorted(idxs))
        if key not in conds:
            tag = f"sw_{len(conds)}"
            idx = helper.make_tensor(f"{tag}_idx", TensorProto.INT64, [len(key)], list(key))
            half = helper.make_tensor(f"{tag}_half", TensorProto.FLOAT, [], [0.5])
            g.initializer.extend([idx, half])
            pre.extend([
                helper.make_node("Gather", [FLAGS_INPUT, idx.name], [f"{tag}_sel"], name=f"{tag}_gather"),
                helper.make_node("ReduceMax", [f"{tag}_sel"], [f"{tag}_max"], name=f"{tag}_max", keepdims=0),
                helper.make_node("Greater", [f"{tag}_max", half.name], [f"{tag}_on"], name=f"{tag}_greater"),
            ])
            conds[key] = f"{tag}_on"
        return conds[key]

    rewired: list[onnx.NodeProto] = []
    for n in g.node:
        for k, name in enumerate(n.input):
            dq = producer.get(name)
            if dq is None or dq.op_type != "DequantizeLinear":
                continue
            src = dq.input[0]
            idxs: set[int] = set()
            if n.name in index:
                idxs.add(index[n.name])
            if src in q_inits:  # a weight or a bias (whose DQ output keeps the bias's own name)
                orig = src[: -len("_quantized")] if src.endswith("_quantized") else ""
                if orig not in f_inits or not idxs:
                    continue
                flt = orig if orig != name else f"{orig}__fp32"
                if flt not in added:
                    init = copy.copy(f_inits[orig])
                    init.name = flt
                    g.initializer.append(init)
                    added.add(flt)
            else:
                qn = producer.get(src)
                if qn is None or qn.op_type != "QuantizeLinear":
                    continue
                flt = qn.input[0]
                p = producer.get(flt)
                if p is not None and p.name in index:
                    idxs.add(index[p.name])
                if not idxs:
                    continue
            out = f"{name}__sw_{n.name}_{k}"
            # Only the branch taken runs: quantised, the Q/DQ pair (the weight's DQ); FP32, the float.
            on = [copy.deepcopy(dq)] if src in q_inits else [copy.deepcopy(producer[src]), copy.deepcopy(dq)]
            for j, m in enumerate(on):
                m.name = f"{out}_then{j}"
            on[-1].output[0] = f"{out}_q"
            then = helper.make_graph(on, f"{out}_then", [], [
                helper.make_tensor_value_info(f"{out}_q", TensorProto.FLOAT, None)])
            other = helper.make_graph([helper.make_node("Identity", [flt], [f"{out}_f"], name=f"{out}_else0")],
                                      f"{out}_else", [], [helper.make_tensor_value_info(f"{out}_f", TensorProto.FLOAT, None)])
            rewired.append(helper.make_node("If", [cond(idxs)], [out], name=f"{out}_if", then_branch=then,
                                            else_branch=other))
            n.input[k] = out
        rewired.append(n)
    # Drop the Q/DQ nodes left without a consumer (each branch has its own copy).
    while True:
        used = {o.name for o in g.output}
        for n in rewired:
            used.update(n.input)
            for attr in n.attribute:
                if attr.type == onnx.AttributeProto.GRAPH:
                    used.update(i for m in attr.g.node for i in m.input)
        live = [n for n in rewired if n.op_type not in ("QuantizeLinear", "DequantizeLinear")
                or any(o in used for o in n.output)]
        if len(live) == len(rewired):
            break
        rewired = live
    del g.node[:]
    g.node.extend(pre + rewired)
    g.input.append(helper.make_tensor_value_info(FLAGS_INPUT, TensorProto.FLOAT, [len(nodes)]))
    return q


class Simulation:
    """A session of :func:`switchable_graph`, measuring candidates against the FP32 labels."""

    def __init__(self, fp32_path: Path, qdq_path: Path, nodes: Sequence[str], held: HeldOut, workdir: Path) -> None:
        self.nodes = list(nodes)
        self.held = held
        path = workdir / "switchable.onnx"
        onnx.save(switchable_graph(fp32_path, qdq_path, self.nodes), str(path))
        self.session = _session(path)
        path.unlink(missing_ok=True)
        self.runs = 0

    def close(self) -> None:
        """Release the session (and its memory)."""
        self.session = None

    def flags(self, fp32: Sequence[str]) -> np.ndarray:
        """Every node quantised but those in ``fp32``."""
        keep = set(fp32)
        return np.array([0.0 if n in keep else 1.0 for n in self.nodes], np.float32)

    def per_frame(self, fp32: Sequence[str], frames: Sequence[int] | None = None,
                  target: float | None = None) -> tuple[float, ...]:
        """Agreement per held-out frame with ``fp32`` nodes in FP32. With ``target``, stops
        as soon as the mean over all frames can no longer reach it (the frames measured so far
        come back, fewer than asked)."""
        idx = list(range(len(self.held.frames)) if frames is None else frames)
        flags = self.flags(fp32)
        out: list[float] = []
        for i in idx:
            feeds = _feeds(self.held.frames[i])
            feeds[FLAGS_INPUT] = flags
            labels = self.session.run([contract.OUTPUT_LABELS], feeds)[0]
            out.append(float(np.mean(labels == self.held.labels[i])))
            self.runs += 1
            if target is not None and (sum(out) + len(idx) - len(out)) / len(idx) < target:
                break
        return tuple(out)


# ---------------------------------------------------------------------------------------
# The search
# ---------------------------------------------------------------------------------------


def _smoothquant_reason() -> str | None:
    if importlib.util.find_spec("neural_compressor") is None:
        return "neural-compressor is not installed"
    return None


class _Budget:
    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock = clock
        self.deadline: float | None = None

    def start(self, seconds: float) -> None:
        if self.deadline is None:
            self.deadline = self.clock() + seconds

    @property
    def spent(self) -> bool:
        return self.deadline is not None and self.clock() > self.deadline


def search_int8(fp32_path: Path, out_path: Path, calibration: Sequence[Frame], held_out: Sequence[Frame],
                target: float, options: Int8Options | None = None,
                clock: Callable[[], float] = time.perf_counter) -> Int8Report:
    """Write the INT8 graph of ``fp32_path`` to ``out_path`` (see the module docstring) and
    return the report. The graph written is the best one found even when it misses
    ``target``; the caller refuses it (:meth:`Int8Report.refusal`)."""
    opts = options or Int8Options()
    if not calibration:
        raise ExportError("INT8 needs calibration frames")
    if not held_out:
        raise ExportError("INT8 needs held-out frames")
    report = Int8Report(target=target)
    t_start = clock()
    budget = _Budget(clock)
    work = Path(tempfile.mkdtemp(prefix=".int8.", dir=Path(out_path).parent))
    try:
        fp32 = onnx.load(str(fp32_path), load_external_data=False)
        report.groups = quantisable_groups(fp32, opts.granularity)
        report.labels = {n.name: node_label(n) for n in fp32.graph.node}
        del fp32
        held = HeldOut(fp32_path, held_out)

        methods = list(METHODS) if opts.calibration == "auto" else [opts.calibration]
        if opts.calibration == "auto":
            reason = _smoothquant_reason()
            if reason is None:
                methods.append("smoothquant")
            else:
                report.skipped["smoothquant"] = reason
                log.info("int8: SmoothQuant skipped: %s", reason)
        caches: dict[str, Path] = {}
        graphs: dict[str, Path] = {}

        def real(method: str, fp32_nodes: Sequence[str], path: Path) -> Trial:
            quantize(fp32_path, path, method, caches.get(method), fp32_nodes, opts.symmetric, calibration)
            trial = Trial(method, tuple(fp32_nodes), held.per_frame(path))
            report.trials.append(trial)
            log.info("int8: %s with %d node(s) in FP32: agreement mean %.4f, worst %.4f", method, len(fp32_nodes),
                     trial.mean, trial.worst)
            return trial

        # 1-2. Calibrate, quantise fully and measure each method.
        full: dict[str, Trial] = {}
        for i, method in enumerate(methods):
            if budget.spent:
                report.skipped[method] = "time budget spent"
                continue
            if method in METHODS and method not in caches:
                wanted = [method] if method == "minmax" else [m for m in methods if m in ("percentile", "entropy")]
                caches.update(calibrate(fp32_path, calibration, wanted, work, report))
            budget.start(SEARCH_BUDGET_S if opts.budget_s is None else opts.budget_s)
            try:
                full[method] = real(method, (), work / f"full_{method}.onnx")
            except Exception as exc:  # an optional method may fail; a fixed or min-max one may not
                if method == "minmax" or opts.calibration != "auto":
                    raise
                report.skipped[method] = f"failed: {type(exc).__name__}"
                log.info("int8: %s failed (%s: %s); skipped", method, type(exc).__name__, exc)
                continue
            graphs[method] = work / f"full_{method}.onnx"
            report.methods[method] = full[method].mean
            if i == 0 and full[method].mean >= target:
                break  # the cheapest method already meets the target
        best = max(full.values(), key=lambda t: t.mean)
        report.method, report.full, report.final = best.method, best, best
        final_path = graphs[best.method]
        report.timings_s["methods"] = clock() - t_start

        if best.mean < target:  # what the weights alone cost: one more graph, float activations
            wo = work / "weights_only.onnx"
            onnx.save(weights_only_graph(final_path), str(wo))
            report.weights_only = Trial(best.method, (), held.per_frame(wo))
            wo.unlink(missing_ok=True)
            log.info("int8: 8-bit weights alone (activations in FP32): agreement mean %.4f", report.weights_only.mean)

        # 3. Search, from the best method with cached ranges (SmoothQuant changes the graph).
        base = max((t for t in full.values() if t.method in caches), key=lambda t: t.mean, default=None)
        if best.mean < target and opts.search and base is not None:
            report.searched = True
            report.method, report.full = base.method, base
            found = _search(fp32_path, graphs[base.method], base.method, held, target, opts, report, budget, work,
                            lambda nodes, path: real(base.method, nodes, path))
            if found is not None and (found[0].mean >= target or found[0].mean > report.final.mean):
                report.final, final_path = found

        # 3b. Where the full graph holds, the ops between its MatMuls quantised too, if faster.
        if report.met and not report.kept_nodes:
            final_path = _extend(fp32_path, final_path, calibration, held, target, opts, report, work)

        # 4. Latency, and what keeping each group in FP32 costs.
        if opts.measure_latency and report.met:
            _measure_costs(fp32_path, graphs[report.method], final_path, report, held, caches, opts, budget, work)
        shutil.copyfile(final_path, out_path)
        report.timings_s["total"] = clock() - t_start
        log.info("%s", report.summary())
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _extend(fp32_path: Path, full_path: Path, calibration: Sequence[Frame], held: HeldOut, target: float,
            opts: Int8Options, report: Int8Report, work: Path) -> Path:
    """Step 3b: the fully quantised graph with :data:`EXTENDED_OPS` quantised too, calibrated
    for them by the chosen method; returns it where it meets ``target`` and runs faster than
    ``full_path`` (interleaved, one process), else ``full_path``."""
    why = ("off" if not opts.extend else "symmetric (TensorRT) activations" if opts.symmetric
           else f"{report.method} ranges cannot be reused" if report.method not in METHODS else "")
    if why:
        report.extended_skipped = why
        return full_path
    t0 = time.perf_counter()
    ops = (*INT8_OPS, *EXTENDED_OPS)
    cache = calibrate(fp32_path, calibration, [report.method], work, report, ops, "+extended")[report.method]
    path = quantize(fp32_path, work / "extended.onnx", report.method, cache, (), False, calibration, ops)
    trial = Trial(report.method, (), held.per_frame(path))
    report.extended = trial
    log.info("int8: extended (%s quantised too): agreement mean %.4f, worst %.4f", ", ".join(EXTENDED_OPS),
             trial.mean, trial.worst)
    if trial.mean >= target:
        ms = latency_ms({"int8 full": full_path, "int8 extended": path}, held.frames[0])
        report.extended_ms = ms
        report.extended_kept = ms["int8 extended"] < ms["int8 full"]
    if report.extended_kept:
        report.final = trial
    report.timings_s["extended"] = time.perf_counter() - t0
    return path if report.extended_kept else full_path


def _search(fp32_path: Path, qdq_path: Path, method: str, held: HeldOut, target: float, opts: Int8Options,
            report: Int8Report, budget: _Budget, work: Path,
            real: Callable[[Sequence[str], Path], Trial]) -> tuple[Trial, Path] | None:
    """Step 3 of the module docstring; returns the best real trial and its graph (None if
    none was made)."""
    clock = budget.clock
    t0 = clock()
    groups = report.groups
    names = list(groups)
    nodes = [n for g in names for n in groups[g]]
    weight_sizes = _weight_sizes(fp32_path, nodes)
    goal = target + SIM_MARGIN  # what the simulation must show
    sim = Simulation(fp32_path, qdq_path, nodes, held, work)
    report.timings_s["switchable graph"] = clock() - t0

    def simulate(fp32_nodes: Sequence[str], frames: Sequence[int] | None = None) -> Trial:
        """All held-out frames (stopping once the target is out of reach) and recorded as a
        trial; or the ``frames`` given, for the ranking."""
        per = sim.per_frame(fp32_nodes, frames, goal if frames is None else None)
        trial = Trial(method, tuple(fp32_nodes), per, simulated=True)
        if frames is None:
            report.trials.append(trial)
        report.simulated_runs = sim.runs
        return trial

    def meets(t: Trial) -> bool:
        return len(t.per_frame) == len(held.frames) and t.mean >= goal

    # Rank: each stage alone quantised, then the blocks of the stages that matter.
    t1 = clock()
    units: dict[str, tuple[str, ...]]
    if opts.ranking == "sqnr":
        report.ranking_kind = "SQNR"
        report.ranking = rank_groups(fp32_path, qdq_path, held.frames, groups, work)
        units = {g: (g,) for g in names}
    else:
        report.ranking_kind = "measured"
        frames = list(range(min(RANKING_FRAMES, len(held.frames))))

        def alone(members: Sequence[str]) -> float:
            quantised = {n for g in members for n in groups[g]}
            return 1.0 - simulate([n for n in nodes if n not in quantised], frames).mean

        stages: dict[str, list[str]] = {}
        for g in names:
            stages.setdefault(stage_of(g), []).append(g)
        loss: dict[str, float] = {}
        units = {}
        for st, members in stages.items():
            if budget.spent:
                break
            loss[st] = alone(members)
            units[st] = tuple(members)
        top = max(loss.values(), default=0.0)
        for st in sorted(loss, key=lambda st: -loss[st]):
            members = stages[st]
            if len(members) == 1 or loss[st] <= 0 or loss[st] < EXPAND_RATIO * top:
                continue
            if budget.spent:
                break
            sub = {}
            for g in members:
                if budget.spent:
                    break
                sub[g] = alone([g])
            if len(sub) == len(members):  # the stage is replaced by its blocks
                del units[st], loss[st]
                units.update({g: (g,) for g in members})
                loss.update(sub)
        if budget.spent:
            report.budget_spent = True
        order = {g: i for i, g in enumerate(names)}
        ranked_units = sorted(loss, key=lambda u: (-loss[u], order[units[u][0]]))
        report.ranking = [(u, loss[u]) for u in ranked_units]
    report.units = units
    report.timings_s["ranking"] = clock() - t1
    log.info("int8: most sensitive (%s): %s", report.ranking_kind,
             ", ".join(f"{g} ({s:.4g})" for g, s in report.ranking[:6]))
    # In rank order, the units that fit under the cap together (a whole stage too big to fit
    # is passed over for the smaller units after it).
    report.max_kept = max(1, int(MAX_KEPT_FRACTION * len(nodes)))
    ranked, total = [], 0
    for u, _ in report.ranking:
        size = sum(len(groups[g]) for g in units[u])
        if total + size <= report.max_kept:
            ranked.append(u)
            total += size
    k_max = len(ranked)

    def prefix(k: int) -> list[str]:
        return [n for u in ranked[:k] for g in units[u] for n in groups[g]]

    # Smallest k: doubling, then bisection, on the simulation.
    t2 = clock()
    sims: dict[int, Trial] = {}
    lo, hi, k = 0, None, 1
    while ranked and k <= k_max and not budget.spent:
        sims[k] = simulate(prefix(k))
        if meets(sims[k]):
            hi = k
            break
        lo = k
        if k == k_max:
            break
        k = min(2 * k, k_max)
    while hi is not None and hi - lo > 1 and not budget.spent:
        mid = (lo + hi) // 2
        sims[mid] = simulate(prefix(mid))
        if meets(sims[mid]):
            hi = mid
        else:
            lo = mid
    if budget.spent:
        report.budget_spent = True

    # Re-quantise the parts of the kept groups the target does not need (a Swin block's MLP
    # or attention, a decoder stage's up-convolution or convolutions): least sensitive first.
    chosen: list[str] = prefix(hi) if hi is not None else []
    if hi is not None and opts.prune_nodes and opts.granularity == "block":
        parts = [part for u in reversed(ranked[:hi]) for g in units[u] for part in _parts(groups[g], report.labels)]
        for part in sorted(parts, key=lambda pt: -sum(weight_sizes.get(n, 0) for n in pt))[:PRUNE_TRIALS]:
            if budget.spent:
                report.budget_spent = True
                break
            rest = [c for c in chosen if c not in set(part)]
            if rest and rest != chosen and meets(simulate(rest)):
                chosen = rest
    report.timings_s["simulated search"] = clock() - t2
    report.simulated_runs = sim.runs
    sim.close()  # its session holds FP32 and INT8 weights and an FP32-sized arena

    # Build it for real; add units while the real graph misses.
    t3 = clock()
    out: tuple[Trial, Path] | None = None
    if hi is None:  # not reached: one real graph of the best simulated candidate, for the record
        k_best = max(sims, key=lambda j: (sims[j].mean, -j), default=None)
        if k_best is not None:
            path = work / f"real_{k_best}.onnx"
            out = (real(prefix(k_best), path), path)
    else:  # the pruned answer, then the unpruned one, then one more unit at a time
        attempts = [chosen] + ([prefix(hi)] if chosen != prefix(hi) else [])
        attempts += [prefix(k) for k in range(hi + 1, k_max + 1)]
        for i, candidate in enumerate(attempts):
            if i and budget.spent:
                report.budget_spent = True
                break
            path = work / f"real_{i}.onnx"
            trial = real(candidate, path)
            if out is None or trial.mean > out[0].mean:
                out = (trial, path)
            if trial.mean >= target:
                break
    report.timings_s["real check"] = clock() - t3
    return out


def stage_of(group: str) -> str:
    """The stage a group belongs to: ``trunk.layers.N`` for its blocks and patch merging,
    ``trunk.tokenizers`` for the patch embeddings, else the group itself."""
    m = re.match(r"^(trunk\.layers\.\d+)\.", group)
    if m:
        return m.group(1)
    if re.match(r"^trunk\.(add_)?patch_embed", group):
        return "trunk.tokenizers"
    return group


def _parts(names: Sequence[str], labels: dict[str, str]) -> list[tuple[str, ...]]:
    """A group's nodes by the submodule they belong to (a Swin block's ``attn`` and ``mlp``,
    the attention products counting as ``attn``; a decoder stage's ``up`` and ``conv``)."""
    out: dict[str, list[str]] = {}
    for n in names:
        label = labels.get(n, n)
        tail = label.split(":")[0]
        key = "attn"
        for part in ("mlp", "attn", "up", "conv", "reduction", "proj"):
            if f".{part}" in tail:
                key = part
                break
        out.setdefault(key, []).append(n)
    return [tuple(v) for v in out.values()] if len(out) > 1 else []


def _weight_sizes(fp32_path: Path, nodes: Sequence[str]) -> dict[str, int]:
    """Elements of each node's weight initializers."""
    model = onnx.load(str(fp32_path), load_external_data=False)
    sizes = {i.name: int(np.prod(i.dims)) for i in model.graph.initializer}
    wanted = set(nodes)
    return {n.name: sum(sizes.get(i, 0) for i in n.input) for n in model.graph.node if n.name in wanted}


def node_times_ms(path: Path, frame: Frame, runs: int = LATENCY_RUNS) -> dict[str, float]:
    """ms a frame each node of the optimised graph takes (ORT's profiler, mean of ``runs``
    runs after one warm-up); fused nodes keep the name of the node they replace."""
    import json

    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.enable_profiling = True
    so.profile_file_prefix = str(path.with_suffix("")) + "_profile"
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    feeds = _feeds(frame)
    sess.run(None, feeds)
    times: dict[str, float] = {}
    for _ in range(runs):
        sess.run(None, feeds)
    profile = Path(sess.end_profiling())
    events = json.loads(profile.read_text())
    profile.unlink(missing_ok=True)
    seen_warmup: set[str] = set()
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        name = e["name"][: -len("_kernel_time")]
        if name not in seen_warmup:  # the first occurrence is the warm-up run
            seen_warmup.add(name)
            continue
        times[name] = times.get(name, 0.0) + e["dur"] / 1000 / runs
    return times


def group_times_ms(times: dict[str, float], groups: dict[str, tuple[str, ...]]) -> dict[str, float]:
    """Time of each group's nodes (a profiled node counts for a group node of its name or
    of its name's stem, ``node_conv2d_1_token_224`` for ``node_conv2d_1``)."""
    owner = {n: g for g, names in groups.items() for n in names}
    out = dict.fromkeys(groups, 0.0)
    for name, ms in times.items():
        stem = name
        while stem and stem not in owner:
            stem = stem.rpartition("_")[0]
        if stem:
            out[owner[stem]] += ms
    return out


def _measure_costs(fp32_path: Path, full_path: Path, final_path: Path, report: Int8Report, held: HeldOut,
                   caches: dict[str, Path], opts: Int8Options, budget: _Budget, work: Path) -> None:
    """Latency of the FP32, fully quantised and final graphs (FP32 and full interleaved, then
    full and final, or the pair step 3b measured; the final figure is the full one plus the
    second pair's difference), and
    what each kept group costs: its nodes' time in the final graph less that in the fully
    quantised one (ORT's profiler; the Q/DQ nodes between groups count in the totals only)."""
    t0 = budget.clock()
    kept = report.kept
    # Two sessions at a time (three FP32-sized arenas at 720x900 would be a few GB more).
    report.latency_ms = latency_ms({"fp32": fp32_path, "int8 full": full_path}, held.frames[0])
    pair = None
    if report.extended_kept:  # the extended graph's pair, measured when it was chosen
        pair = {"int8 full": report.extended_ms["int8 full"], "int8": report.extended_ms["int8 extended"]}
    elif kept:
        pair = latency_ms({"int8 full": full_path, "int8": final_path}, held.frames[0])
    if pair is not None:
        report.latency_ms["int8"] = pair["int8"] + report.latency_ms["int8 full"] - pair["int8 full"]
    if kept:
        sub = {g: report.groups[g] for g in kept}
        final = group_times_ms(node_times_ms(final_path, held.frames[0]), sub)
        full = group_times_ms(node_times_ms(full_path, held.frames[0]), sub)
        report.group_cost_ms = {g: final[g] - full[g] for g in kept}
    report.timings_s["latency"] = budget.clock() - t0
