"""Which execution provider ran which node, and what fell back from TensorRT.

Two sources, both read as plain data so that the fallback logic is tested without a GPU:

* ONNX Runtime's ``InferenceSession.get_provider_graph_assignment_info()`` (ONNX Runtime
  1.24 and later; the pinned 1.32 has it, with the session config entry
  ``session.record_ep_graph_assignment_info=1``): subgraphs, each with ``ep_name`` and
  ``get_nodes()`` whose items have ``name``, ``op_type`` and ``domain``;
* where that API is missing (the Jetson pin, onnxruntime-gpu 1.20), ONNX Runtime's profiling
  trace: one ``"cat": "Node"`` event per kernel run, with ``args.provider`` and
  ``args.op_name``. TensorRT's fused subgraphs appear there as one kernel each
  (``TRTKernel_...``), so its count is kernels, not nodes; the nodes that fell back to CUDA or
  CPU appear one by one with their op types either way.

Both name the nodes of ONNX Runtime's optimised graph (fused nodes such as a Gemm get new
names) and give each node's op type themselves. Where an op type is missing, it is looked up
by node name in the ONNX file, read with the small protobuf reader of :mod:`omniunet_edge.onnxfile` (the
runtime does not depend on the ``onnx`` package); the file's node count goes in the report.

What ran here: both readers on CPU-only sessions and on fake TensorRT/CUDA/CPU data
(tests/check/test_assignment.py). NOT RUN HERE: a TensorRT session's real assignment.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from ..providers import CPU, TENSORRT
from ..onnxfile import graph_op_types

#: Node names of a fallback listed in the report, at most.
MAX_LISTED = 50
_KERNEL_SUFFIX = "_kernel_time"


@dataclass
class Assignment:
    """Nodes per execution provider: ``nodes[ep]`` is a list of ``[name, op_type]``."""

    source: str  # "assignment_info", "profile" or "unavailable"
    nodes: dict[str, list[list[str]]] = field(default_factory=dict)
    note: str = ""

    @property
    def counts(self) -> dict[str, int]:
        return {ep: len(ns) for ep, ns in self.nodes.items()}

    @property
    def known(self) -> bool:
        return bool(self.nodes)


def from_assignment_info(subgraphs: Iterable) -> Assignment:
    """The assignment from ``get_provider_graph_assignment_info()``'s subgraphs (each node
    counted once per provider, by name)."""
    nodes: dict[str, dict[str, str]] = {}
    for sub in subgraphs:
        per_ep = nodes.setdefault(str(sub.ep_name), {})
        for node in sub.get_nodes():
            per_ep.setdefault(str(node.name), str(getattr(node, "op_type", "") or ""))
    return Assignment("assignment_info", {ep: [[n, op] for n, op in ns.items()] for ep, ns in nodes.items()})


def from_profile(events: Iterable[Mapping]) -> Assignment:
    """The assignment from an ONNX Runtime profiling trace (the parsed JSON list): each
    kernel that ran, once, under the provider that ran it."""
    nodes: dict[str, dict[str, str]] = {}
    for ev in events:
        if not isinstance(ev, Mapping) or ev.get("cat") != "Node":
            continue
        name = str(ev.get("name", ""))
        args = ev.get("args") or {}
        if not name.endswith(_KERNEL_SUFFIX) or "provider" not in args:
            continue
        nodes.setdefault(str(args["provider"]), {}).setdefault(name[: -len(_KERNEL_SUFFIX)], str(args.get("op_name", "")))
    return Assignment("profile", {ep: [[n, op] for n, op in ns.items()] for ep, ns in nodes.items()},
                      note="from the profiling trace: TensorRT's fused subgraphs count as one kernel each")


def read_profile(path: str | Path) -> Assignment:
    """:func:`from_profile` of a trace file (``InferenceSession.end_profiling()``)."""
    return from_profile(json.loads(Path(path).read_text()))


def session_assignment(session) -> Assignment | None:
    """The assignment of a live ``onnxruntime.InferenceSession`` created with
    ``session.record_ep_graph_assignment_info=1``; None where this onnxruntime lacks the API
    or recorded nothing."""
    get = getattr(session, "get_provider_graph_assignment_info", None)
    if get is None:
        return None
    try:
        subgraphs = list(get())
    except Exception:  # onnxruntime's own exception types
        return None
    a = from_assignment_info(subgraphs)
    return a if a.known else None


@dataclass
class Fallback:
    """Nodes that ran on another provider than the primary one."""

    primary: str
    total: int
    on_primary: int
    nodes: int
    op_types: dict[str, int]
    by_provider: dict[str, int]
    listed: list[list[str]]  # [provider, name, op_type], at most MAX_LISTED

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    def describe(self) -> str:
        ops = ", ".join(f"{op} x{n}" for op, n in sorted(self.op_types.items(), key=lambda kv: (-kv[1], kv[0])))
        where = ", ".join(f"{n} on {ep}" for ep, n in sorted(self.by_provider.items()))
        return f"{self.nodes} of {self.total} nodes not on {self.primary} ({where}): {ops}"


def fallback(assignment: Assignment, primary: str = TENSORRT, graph_ops: Mapping[str, str] | None = None) -> Fallback:
    """What did not run on ``primary``; op types missing from the assignment are taken from
    ``graph_ops`` (node name -> op type of the ONNX file, :func:`graph_op_types`)."""
    graph_ops = graph_ops or {}
    on_primary = len(assignment.nodes.get(primary, []))
    ops: Counter[str] = Counter()
    by_ep: Counter[str] = Counter()
    listed: list[list[str]] = []
    for ep in sorted(assignment.nodes):
        if ep == primary:
            continue
        for name, op in assignment.nodes[ep]:
            op = op or graph_ops.get(name, "") or "unknown"
            ops[op] += 1
            by_ep[ep] += 1
            if len(listed) < MAX_LISTED:
                listed.append([ep, name, op])
    n = sum(by_ep.values())
    return Fallback(primary, on_primary + n, on_primary, n, dict(ops), dict(by_ep), listed)


__all__ = ["CPU", "TENSORRT", "Assignment", "Fallback", "fallback", "from_assignment_info", "from_profile",
           "graph_op_types", "read_profile", "session_assignment"]
