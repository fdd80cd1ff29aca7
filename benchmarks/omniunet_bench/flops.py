"""FLOPs and bytes per node, counted from the ONNX graph itself, and a roofline projection.

Conventions: a multiply-add counts as 2 FLOPs. Matrix ops (MatMul, Gemm, Conv,
ConvTranspose) run on the matrix units at the profile's peak for the precision; the rest at
the fp32 (vector) peak. Bytes are every input (weights included) and output of a node read
or written once at the precision's element size; pure views (Reshape, Squeeze, Unsqueeze,
Flatten, Identity) move nothing. The projection is per node
``max(flops / peak, bytes / bandwidth)``, summed. It is a projection, never a measurement: at a
profile's published peaks a lower bound on that hardware (``records.ROOFLINE_KIND``), at peaks
measured on the host as it ran (the cpu profile) only a projection
(``records.ROOFLINE_MEASURED_KIND``): a measured peak is no true peak. The table never prints
a bound above the latency it measured (:func:`omniunet_bench.table.projection_line`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import onnx
from onnx import TensorProto

from .profiles import Mode
from .records import ROOFLINE_KIND, ROOFLINE_MEASURED_KIND, Roofline

MATRIX_OPS = {"MatMul", "Gemm", "Conv", "ConvTranspose"}
VIEW_OPS = {"Reshape", "Squeeze", "Unsqueeze", "Flatten", "Identity"}
#: FLOPs per output element of the elementwise and normalisation ops.
PER_ELEMENT = {
    "Add": 1, "Sub": 1, "Mul": 1, "Div": 1, "Pow": 1, "Sqrt": 1, "Neg": 1, "Abs": 1, "Relu": 1, "Max": 1, "Min": 1,
    "Where": 1, "Erf": 8, "Exp": 4, "Log": 4, "Tanh": 8, "Sigmoid": 4, "Gelu": 10,
    "LayerNormalization": 8, "BatchNormalization": 2, "Softmax": 5,
    "Resize": 32,  # bicubic 2-D: 4 x 4 taps, a multiply-add each
}
#: FLOPs per input element of the reductions.
PER_INPUT = {"ReduceMax": 1, "ReduceSum": 1, "ReduceMean": 1, "ArgMax": 1}
_FLOAT = {TensorProto.FLOAT, TensorProto.FLOAT16, TensorProto.BFLOAT16, TensorProto.DOUBLE}
_PRECISION_BYTES = {"fp32": 4, "fp16": 2, "int8": 1}


@dataclass(frozen=True)
class NodeCost:
    name: str
    op: str
    flops: float
    bytes: float
    matrix: bool


def _tensor_info(model: onnx.ModelProto) -> dict[str, tuple[tuple[int, ...], int]]:
    """name -> (shape, element type) of every tensor with a static shape."""
    info: dict[str, tuple[tuple[int, ...], int]] = {}
    g = model.graph
    for init in g.initializer:
        info[init.name] = (tuple(init.dims), init.data_type)
    for v in [*g.input, *g.output, *g.value_info]:
        tt = v.type.tensor_type
        if tt.HasField("shape") and all(d.HasField("dim_value") for d in tt.shape.dim):
            info[v.name] = (tuple(d.dim_value for d in tt.shape.dim), tt.elem_type)
    for n in g.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    info[n.output[0]] = (tuple(a.t.dims), a.t.data_type)
    return info


def _elem_bytes(elem_type: int, precision: str) -> int:
    if elem_type in _FLOAT:
        return _PRECISION_BYTES[precision]
    return onnx.helper.tensor_dtype_to_np_dtype(elem_type).itemsize


def count_graph(model: onnx.ModelProto, precision: str = "fp32") -> list[NodeCost]:
    """Cost of every node. Shapes come from ONNX shape inference; a node whose shapes stay
    unknown counts 0 (the export's graphs are fully static)."""
    inferred = onnx.shape_inference.infer_shapes(model)
    info = _tensor_info(inferred)
    costs = []
    for node in inferred.graph.node:
        ins = [info.get(i) for i in node.input if i]
        outs = [info.get(o) for o in node.output if o]
        if any(t is None for t in outs) or any(t is None for t in ins):
            costs.append(NodeCost(node.name, node.op_type, 0.0, 0.0, node.op_type in MATRIX_OPS))
            continue
        out_elems = sum(math.prod(s) for s, _ in outs)
        flops = _flops(node, [s for s, _ in ins], [s for s, _ in outs], out_elems)
        if node.op_type in VIEW_OPS or node.op_type == "Constant":
            moved = 0.0
        else:
            moved = float(sum(math.prod(s) * _elem_bytes(t, precision) for s, t in ins + outs))
        costs.append(NodeCost(node.name, node.op_type, float(flops), moved, node.op_type in MATRIX_OPS))
    return costs


def _flops(node: onnx.NodeProto, ins: list[tuple[int, ...]], outs: list[tuple[int, ...]], out_elems: int) -> float:
    op = node.op_type
    if op == "MatMul":
        return 2.0 * math.prod(outs[0]) * ins[0][-1]
    if op == "Gemm":
        trans_a = next((a.i for a in node.attribute if a.name == "transA"), 0)
        k = ins[0][0] if trans_a else ins[0][-1]
        return 2.0 * math.prod(outs[0]) * k + (math.prod(outs[0]) if len(ins) > 2 else 0)
    if op == "Conv":
        w = ins[1]  # (Cout, Cin / groups, *k)
        return 2.0 * math.prod(outs[0]) * math.prod(w[1:]) + (math.prod(outs[0]) if len(ins) > 2 else 0)
    if op == "ConvTranspose":
        w = ins[1]  # (Cin, Cout / groups, *k): every input element meets every kernel tap
        return 2.0 * math.prod(ins[0]) * math.prod(w[1:]) + (math.prod(outs[0]) if len(ins) > 2 else 0)
    if op in PER_ELEMENT:
        return float(PER_ELEMENT[op] * out_elems)
    if op in PER_INPUT:
        return float(PER_INPUT[op] * math.prod(ins[0]))
    return 0.0


def roofline(costs: list[NodeCost], mode: Mode, precision: str = "fp32") -> Roofline:
    """Per-node ``max(compute, memory)`` time at ``mode``'s peaks, summed: the record's
    :class:`~omniunet_bench.records.Roofline`."""
    if not mode.fp32_tflops or not mode.memory_gbs:
        raise ValueError(f"mode {mode.name} lacks a peak: fp32 {mode.fp32_tflops} TFLOPS, {mode.memory_gbs} GB/s")
    if not mode.has_peak(precision):
        # The fp32 peak would not bound a lower-precision graph: no projection rather than a wrong one.
        raise ValueError(f"mode {mode.name} has no {precision} peak; an fp32-peak projection would not bound it")
    matrix_peak = (mode.peak_tflops(precision) or mode.fp32_tflops) * 1e12
    vector_peak = mode.fp32_tflops * 1e12
    bandwidth = mode.memory_gbs * 1e9
    by_op: dict[str, float] = defaultdict(float)
    total = 0.0
    for c in costs:
        t = max(c.flops / (matrix_peak if c.matrix else vector_peak), c.bytes / bandwidth)
        by_op[c.op] += t * 1e3
        total += t
    return Roofline(
        kind=ROOFLINE_MEASURED_KIND if mode.peak_measured else ROOFLINE_KIND,
        precision=precision,
        gflop=sum(c.flops for c in costs) / 1e9,
        matrix_gflop=sum(c.flops for c in costs if c.matrix) / 1e9,
        megabytes=sum(c.bytes for c in costs) / 1e6,
        lower_bound_ms=total * 1e3,
        by_op_ms=dict(sorted(by_op.items(), key=lambda kv: -kv[1])),
    )
