"""How many bits the weights of a weight set need before the INT8 gate's target can hold.

    .venv/bin/python benchmarks/weight_bits.py --graphs DIR [--sets timm,kaiming,outlier] [--bits 8,9,10,11,12]
        [--gptq] [--json OUT.json]        (default OUT: benchmarks/results/weight_bits/STAMP_weight_bits_HxW.json)
    .venv/bin/python benchmarks/weight_bits.py --small [--sets ...]     (exports the reduced sets itself)

``DIR`` holds the ``SET_fp32.onnx`` graphs ``benchmarks/int8_weight_sets.py --keep DIR`` writes.
For each graph and bit width ``b`` it rounds the weight of every node the INT8 lowering
quantises (``int8_graph.INT8_OPS`` outside the head, :func:`~omniunet_export.int8_graph.quantisable_groups`)
to ``b`` bits, symmetric per output channel and to nearest (as the INT8 lowering does its
8-bit weights), leaves activations and arithmetic in FP32, and measures label agreement with
the FP32 graph on the gate's held-out frames (:func:`omniunet_export.precision.gate_frames`).
Weights rounded to FP16 (``fp16w``) are the reference point of a perturbation the FP16 gate
passes. ``--gptq`` adds ``gptq8``: the MatMul weights (all but a few convolutions') by GPTQ at
8 bits instead of to nearest, the rest as at 8 bits: whether error-compensating rounding buys
back what 8 bits cost.

At ``b = 8`` this is near the INT8 refusal's "8-bit weights alone" figure, but not equal to it:
the lowering (NNCF) rescales weights first (SmoothQuant, bias correction), this rounds the
checkpoint's own. Agreement at 9 to 12 bits says how far
from 8 bits a graph of these weights must be before weight rounding alone leaves the 99 %
target reachable: what no choice of calibration or of nodes kept in FP32 can buy back.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

ROOT = Path(__file__).resolve().parent.parent
#: Weight axis of each output channel, by op type (ONNX MatMul's B is (in, out); Conv's W is (out, in, kh, kw)).
CHANNEL_AXIS = {"MatMul": 1, "Gemm": 1, "Conv": 0, "ConvTranspose": 1}


def round_weights(w: np.ndarray, bits: int, axis: int) -> np.ndarray:
    """``w`` rounded to ``bits``-bit symmetric integers per channel along ``axis``, to nearest,
    in float (scale: the channel's largest magnitude over ``2**(bits-1) - 1``)."""
    qmax = 2 ** (bits - 1) - 1
    other = tuple(a for a in range(w.ndim) if a != axis)
    absmax = np.max(np.abs(w), axis=other, keepdims=True)
    scale = np.where(absmax > 0, absmax / qmax, 1.0).astype(np.float32)
    return (np.clip(np.round(w / scale), -qmax, qmax) * scale).astype(np.float32)


def quantised_weights(model: onnx.ModelProto, nodes: bool = False) -> dict[str, int] | dict[str, str]:
    """{initialiser name: channel axis} of the weights the INT8 lowering quantises (``nodes``:
    {initialiser name: the node it is the weight of})."""
    from omniunet_export.int8_graph import quantisable_groups

    quantised = {n for names in quantisable_groups(model).values() for n in names}
    inits = {i.name for i in model.graph.initializer}
    return {n.input[1]: n.name if nodes else CHANNEL_AXIS[n.op_type] for n in model.graph.node
            if n.name in quantised and len(n.input) > 1 and n.input[1] in inits}


def gptq_matmul_weights(model: onnx.ModelProto, frames, names: dict[str, str]) -> dict[str, np.ndarray]:
    """{initialiser: 8-bit weights} of the MatMuls among ``names`` ({initialiser: node}), by
    GPTQ (ONNX Runtime's bundled Neural Compressor code: symmetric, per output channel, error
    compensated against the layer inputs of ``frames``). Its 8-bit result stays a float
    MatMul, on GPTQ's own per-channel grid."""
    import contextlib
    import copy
    import io

    from omniunet_export.measure import feeds as _feeds
    from onnxruntime.quantization.neural_compressor import gptq_quantize

    matmuls = {n.name for n in model.graph.node if n.op_type == "MatMul"} & set(names.values())
    config = {n: {"bits": 8, "group_size": -1, "scheme": "sym", "algorithm": "GPTQ"} for n in matmuls}
    with contextlib.redirect_stdout(io.StringIO()):  # its progress bar
        q = gptq_quantize(copy.deepcopy(model), ((_feeds(f), None) for f in frames), weight_config=config,
                          num_bits=8, group_size=-1, scheme="sym", n_samples=-1, perchannel=True)
    q = getattr(q, "model", q)
    inits = {i.name: i for i in q.graph.initializer}
    by_node = {n.name: n for n in q.graph.node}
    return {init: numpy_helper.to_array(inits[by_node[node].input[1]]) for init, node in names.items()
            if node in matmuls}


def agreement_by_bits(fp32: Path, bits: list[int], height: int, width: int, gptq: bool = False) -> dict[str, object]:
    """Label agreement with ``fp32`` on the gate's held-out frames, weights rounded to each
    width in ``bits`` and to FP16 ('fp16w'); with ``gptq`` also the MatMul weights by GPTQ
    calibrated on the gate's calibration frames and the others rounded to 8 bits ('gptq8')."""
    import onnxruntime as ort
    from omniunet_export import precision
    from omniunet_export.measure import HeldOut
    from omniunet_export.measure import feeds as _feeds

    from omniunet_edge import contract

    calib, held_frames = precision.gate_frames(fp32, height, width)
    held = HeldOut(fp32, held_frames)
    model = onnx.load(str(fp32))
    targets = quantised_weights(model)
    gptq_weights = gptq_matmul_weights(model, calib, quantised_weights(model, nodes=True)) if gptq else {}
    by_name = {i.name: i for i in model.graph.initializer if i.name in targets}
    original = {k: numpy_helper.to_array(v) for k, v in by_name.items()}

    def measure(transform) -> list[float]:
        for name, w in original.items():
            by_name[name].CopyFrom(numpy_helper.from_array(transform(name, w, targets[name]), name))
        so = ort.SessionOptions()
        so.log_severity_level = 3
        sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
        return [float(np.mean(sess.run([contract.OUTPUT_LABELS], _feeds(f))[0] == ref))
                for f, ref in zip(held.frames, held.labels)]

    out: dict[str, object] = {"weights_rounded": len(targets)}
    for b in bits:
        out[str(b)] = measure(lambda name, w, axis, b=b: round_weights(w, b, axis))
    out["fp16w"] = measure(lambda name, w, axis: w.astype(np.float16).astype(np.float32))
    if gptq:
        out["gptq8"] = measure(lambda name, w, axis: gptq_weights[name] if name in gptq_weights
                               else round_weights(w, 8, axis))
    return out


def small_graphs(sets: list[str], work: Path, height: int, width: int) -> dict[str, Path]:
    """Export the reduced-architecture weight sets (the CI-sized check)."""
    import torch
    from omniunet_export import weights
    from omniunet_export.exporter import export_onnx
    from omniunet_export.model import OmniUnetConfig

    from omniunet_edge.sample import SMALL_ARCHITECTURE

    cfg = OmniUnetConfig(**SMALL_ARCHITECTURE)
    out = {}
    for name in sets:
        ckpt = work / f"{name}.pt"
        torch.save(weights.weight_set(name, cfg), ckpt)
        out[name] = export_onnx(ckpt, work / f"{name}_fp32.onnx", height=height, width=width, verify=False)
    return out


def main(argv: list[str] | None = None) -> int:
    from omniunet_export.exporter import architecture_name, config_from_metadata
    from omniunet_export.weights import WEIGHT_SETS

    from omniunet_edge.contract import ModelInfo, sha256_file
    from omniunet_edge.engines import read_metadata

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--graphs", type=Path, metavar="DIR", help="folder of SET_fp32.onnx (int8_weight_sets.py --keep)")
    src.add_argument("--small", action="store_true", help="export the reduced test architecture's sets at 72x104")
    p.add_argument("--sets", default=",".join(WEIGHT_SETS),
                   help="comma-separated weight sets (default %(default)s); with --graphs any NAME of a NAME_fp32.onnx there")
    p.add_argument("--bits", default="8,9,10,11,12", help="weight widths to try (default %(default)s)")
    p.add_argument("--gptq", action="store_true",
                   help="also the MatMul weights by GPTQ at 8 bits, the others rounded to nearest ('gptq8')")
    p.add_argument("--json", type=Path, help="write the rows here (default: benchmarks/results/weight_bits/STAMP_weight_bits_HxW.json)")
    args = p.parse_args(argv)
    sets = [s for s in args.sets.split(",") if s]
    try:
        bits = sorted({int(b) for b in args.bits.split(",") if b})
    except ValueError:
        p.error(f"--bits: comma-separated integers, not {args.bits!r}")
    if not bits or min(bits) < 2 or max(bits) > 16:
        p.error("--bits: widths from 2 to 16")
    unknown = [s for s in sets if s not in WEIGHT_SETS]
    if unknown and args.small:
        p.error(f"unknown weight set(s) {', '.join(unknown)}; known: {', '.join(WEIGHT_SETS)}")
    with tempfile.TemporaryDirectory(prefix="weight_bits.") as tmp:
        if args.small:
            graphs = small_graphs(sets, Path(tmp), 72, 104)
        else:
            graphs = {s: args.graphs / f"{s}_fp32.onnx" for s in sets}
            missing = [str(g) for g in graphs.values() if not g.is_file()]
            if missing:
                p.error(f"no such graph: {', '.join(missing)} (make them with int8_weight_sets.py --keep DIR)")
        rows = []
        for name, path in graphs.items():
            info = ModelInfo.from_metadata(read_metadata(path))
            t0 = time.perf_counter()
            res = agreement_by_bits(path, bits, info.height, info.width, gptq=args.gptq)
            row = {"set": name, "architecture": architecture_name(config_from_metadata(info)),
                   "size": [info.height, info.width], "sha256_fp32": sha256_file(path),
                   "weights_rounded": res.pop("weights_rounded"),
                   "agreement": {k: {"mean": float(np.mean(v)), "worst": float(min(v))} for k, v in res.items()},
                   "seconds": time.perf_counter() - t0}
            rows.append(row)
            print(f"{name:8s} " + "  ".join(f"{k}{'-bit' if k.isdigit() else ''} {100 * v['mean']:.2f} %"
                                            for k, v in row["agreement"].items()), flush=True)
    h, w = rows[0]["size"] if rows else (0, 0)
    stamp_s = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    out = args.json or (ROOT / "benchmarks" / "results" / "weight_bits"
                        / f"{stamp_s}_weight_bits_{'small_' if args.small else ''}{h}x{w}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
