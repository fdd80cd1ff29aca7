"""PyTorch eager latency of an export's architecture, FP32 and FP16, the paper's protocol done
right: batch 1 at the export's size, warm-up runs excluded, the device synchronised around
each timed call (the paper's timing lacks the synchronisation). For deploy/gpu/bench-gpu.sh;
the FP32 figure is also omniunet-bench --baseline torch's, this adds FP16: autocast to float16
(``model.half()`` fails: the windowed attention multiplies a float32 tensor the model makes).

    python benchmarks/torch_eager.py MODEL.onnx OUT.json [--device cuda] [--iterations 20] [--warmup 3]

The weights are the architecture's seeded untrained ones (as omniunet-bench's baseline
without --checkpoint): latency does not depend on them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path


def measure(model_path: Path, device: str, iterations: int, warmup: int) -> dict:
    import onnxruntime as ort
    import torch

    from omniunet_edge.contract import ModelInfo
    from omniunet_export.exporter import config_from_metadata, untrained_model
    from omniunet_export.reference import rule_input

    meta = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    info = ModelInfo.from_metadata(meta)
    dev = torch.device(device)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    out: dict = {"model": model_path.name, "size": [info.height, info.width], "device": str(dev),
                 "torch": torch.__version__, "iterations": iterations, "warmup": warmup,
                 "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None, "runs": {}}
    import contextlib

    for precision in ("fp32", "fp16"):
        model = untrained_model(config_from_metadata(info)).to(dev).eval()
        x = torch.from_numpy(rule_input(info.height, info.width)).to(dev)
        cast = torch.autocast(dev.type, dtype=torch.float16) if precision == "fp16" else contextlib.nullcontext()
        times = []
        with torch.inference_mode(), cast:
            for i in range(warmup + iterations):
                sync()
                t = time.perf_counter()
                model(x)
                sync()
                if i >= warmup:
                    times.append((time.perf_counter() - t) * 1e3)
        out["runs"][precision] = {"median_ms": statistics.median(times), "min_ms": min(times),
                                  "max_ms": max(times), "ms": times}
        del model, x
        if dev.type == "cuda":
            out["runs"][precision]["gpu_peak_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
            torch.cuda.reset_peak_memory_stats(dev)
            torch.cuda.empty_cache()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks/torch_eager.py")
    ap.add_argument("model", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args(argv)
    rec = measure(a.model, a.device, a.iterations, a.warmup)
    a.out.write_text(json.dumps(rec, indent=1) + "\n")
    for p, r in rec["runs"].items():
        print(f"torch eager {p} on {rec['gpu'] or rec['device']}: median {r['median_ms']:.1f} ms"
              f" ({rec['size'][0]}x{rec['size'][1]}, batch 1, {rec['iterations']} runs after {rec['warmup']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
