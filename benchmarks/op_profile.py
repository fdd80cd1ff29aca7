"""Where a graph's time goes on ONNX Runtime's CPU provider, by op type.

    .venv/bin/python benchmarks/op_profile.py MODEL.onnx [MODEL.onnx ...] [--runs 3] [--top 20] [--json OUT]

Each graph is opened as the runtime opens it (a QDQ graph without the optimisers
``omniunet_edge.providers.disabled_optimizers`` names), run once to warm up and ``--runs``
times under ONNX Runtime's profiler on one seeded frame (:func:`omniunet_edge.backends.base.seeded_feeds`;
the profile is :func:`omniunet_export.measure.node_profile`'s);
it prints the mean ms a frame of each op type of the optimised graph (fused nodes under their
fused type: ``MatMulIntegerToFloat``, ``BiasGelu``), its share and its node count. It is how
``docs/int8.md`` splits the INT8 graph's time into what runs in 8 bits and what stays float.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path


def op_times_ms(path: Path, runs: int = 3) -> dict[str, tuple[float, int]]:
    """Op type -> (mean ms a frame, nodes) of ``path``'s optimised graph, warm-up excluded
    (:func:`omniunet_export.measure.node_profile`, summed by op type)."""
    from omniunet_export.measure import node_profile

    from omniunet_edge.backends.base import seeded_feeds
    from omniunet_edge.contract import ModelInfo
    from omniunet_edge.engines import read_metadata

    info = ModelInfo.from_metadata(read_metadata(path))
    total: Counter[str] = Counter()
    count: Counter[str] = Counter()
    for op, ms in node_profile(path, seeded_feeds((info.height, info.width), seed=0), runs).values():
        total[op] += ms
        count[op] += 1
    return {op: (total[op], count[op]) for op in total}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", nargs="+", type=Path)
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--top", type=int, default=20)
    p.add_argument("--json", type=Path, help="write {model: {op: [ms, nodes]}} here")
    args = p.parse_args(argv)
    out = {}
    for path in args.models:
        times = op_times_ms(path, args.runs)
        out[str(path)] = {op: list(v) for op, v in times.items()}
        whole = sum(ms for ms, _ in times.values())
        print(f"{path.name}: {whole:.0f} ms a frame in kernels")
        for op, (ms, nodes) in sorted(times.items(), key=lambda kv: -kv[1][0])[: args.top]:
            print(f"  {op:24s} {ms:8.1f} ms  {100 * ms / whole:5.1f} %  {nodes:4d} nodes")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
