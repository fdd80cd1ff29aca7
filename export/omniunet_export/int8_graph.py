"""Reading INT8 graphs: which nodes must stay FP32, how nodes group into modules, which nodes a
QDQ graph runs in 8 bits, and the same graph with 8-bit weights alone."""

from __future__ import annotations

import re

import numpy as np

import onnx

from omniunet_edge import contract
from omniunet_edge.errors import ExportError

#: Op types INT8 covers; everything else stays FP32.
INT8_OPS = ("MatMul", "Gemm", "Conv", "ConvTranspose")
#: Ops a Q/DQ pair may sit before without changing what reaches the next op (NNCF puts them
#: there: ``DequantizeLinear -> Slice -> Conv``).
MOVEMENT_OPS = ("Transpose", "Reshape", "Gather", "GatherND", "Slice", "Squeeze", "Unsqueeze", "Flatten", "Split",
                "Concat")

_GROUP_RE = re.compile(
    r"^(?:model\.)?(trunk\.layers\.\d+\.(?:blocks\.\d+|downsample)|trunk\.(?:add_)?patch_embed(?:_\d+)?|up\d+|outc)$"
)


def head_and_logits_nodes(model: onnx.ModelProto) -> list[str]:
    """Nodes that must stay FP32: the one producing ``logits`` (the last conv) and every
    node downstream of it (the bicubic head)."""
    graph = model.graph
    keep = {n.name for n in graph.node if contract.OUTPUT_LOGITS in n.output}
    downstream = {contract.OUTPUT_LOGITS}
    for n in graph.node:
        if any(i in downstream for i in n.input):
            downstream.update(n.output)
            keep.add(n.name)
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


def quantisable_groups(model: onnx.ModelProto) -> dict[str, tuple[str, ...]]:
    """Group name -> names of its :data:`INT8_OPS` nodes, in graph order (the head excluded)."""
    fixed = set(head_and_logits_nodes(model))
    groups: dict[str, list[str]] = {}
    for n in model.graph.node:
        if n.op_type in INT8_OPS and n.name not in fixed:
            groups.setdefault(node_group(n), []).append(n.name)
    return {k: tuple(v) for k, v in groups.items()}


def quantised_nodes(model: onnx.ModelProto) -> set[str]:
    """Names of the :data:`INT8_OPS` nodes a QDQ graph runs in 8 bits: both their operands
    come from a DequantizeLinear, directly or through :data:`MOVEMENT_OPS` only (ONNX
    Runtime fuses those into the quantised kernel)."""
    producer = {o: n for n in model.graph.node for o in n.output}

    def from_dq(name: str) -> bool:
        for _ in range(16):
            n = producer.get(name)
            if n is None:
                return False
            if n.op_type == "DequantizeLinear":
                return True
            if n.op_type not in MOVEMENT_OPS:
                return False
            name = n.input[0]
        return False

    return {n.name for n in model.graph.node
            if n.op_type in INT8_OPS and len(n.input) >= 2 and from_dq(n.input[0]) and from_dq(n.input[1])}


def weights_only_graph(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of the QDQ graph with its weights' DequantizeLinear nodes kept and every
    activation's QuantizeLinear/DequantizeLinear pair bypassed: 8-bit weights, float
    activations. No INT8 kernel runs this way; its label agreement says how much of the target
    the weights alone already spend (:attr:`int8.Int8Report.weights_only`)."""
    model = onnx.ModelProto.FromString(model.SerializeToString())
    g = model.graph
    inits = {i.name for i in g.initializer}
    producer = {o: n for n in g.node for o in n.output}
    bypass: dict[str, str] = {}
    drop: set[int] = set()
    for n in g.node:
        if n.op_type != "DequantizeLinear" or n.input[0] in inits:
            continue
        q = producer.get(n.input[0])
        if q is None or q.op_type != "QuantizeLinear" or q.input[0] in inits:
            continue  # a weight's pair (quantised from an initializer) stays
        bypass[n.output[0]] = q.input[0]
        drop.update((id(n), id(q)))
    if {o.name for o in g.output} & set(bypass):
        raise ExportError("int8: a graph output is an activation's DequantizeLinear; cannot bypass it")
    kept = [n for n in g.node if id(n) not in drop]
    for n in kept:
        for k, name in enumerate(n.input):
            n.input[k] = bypass.get(name, name)
    del g.node[:]
    g.node.extend(kept)
    return model


def signed_activations(model: onnx.ModelProto) -> int:
    """Make every uint8 Q/DQ pair with zero point 0 a signed int8 one in place (scale x
    255/127, the same range at one bit less), as TensorRT takes signed Q/DQ only; NNCF's
    PERFORMANCE preset leaves non-negative tensors (the image) unsigned. Returns how many
    zero points it changed."""
    from onnx import numpy_helper

    g = model.graph
    inits = {i.name: i for i in g.initializer}
    pairs = [n for n in g.node if n.op_type in ("QuantizeLinear", "DequantizeLinear") and len(n.input) > 2
             and n.input[2] in inits and inits[n.input[2]].data_type == onnx.TensorProto.UINT8]
    changed: set[str] = set()
    typed = {v.name: v for v in (*g.value_info, *g.output)}
    for n in pairs:
        if n.op_type == "QuantizeLinear" and n.output[0] in typed:  # the 8-bit tensor's declared type
            typed[n.output[0]].type.tensor_type.elem_type = onnx.TensorProto.INT8
        zp, scale = inits[n.input[2]], inits[n.input[1]]
        if numpy_helper.to_array(zp).any():
            raise ExportError(f"int8: {n.name} has an unsigned zero point other than 0; not a symmetric graph")
        if zp.name not in changed:
            zp.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(zp).astype(np.int8), zp.name))
            changed.add(zp.name)
        if scale.name not in changed:
            scale.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(scale) * np.float32(255 / 127), scale.name))
            changed.add(scale.name)
    return len([c for c in changed if inits[c].data_type == onnx.TensorProto.INT8])
