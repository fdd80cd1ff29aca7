#!/usr/bin/env bash
# A benchmark record on an NVIDIA machine whose image has CUDA PyTorch and the CPU onnxruntime
# but no onnxruntime-gpu or TensorRT (nothing fetched: the checkout, and wheels carried in,
# installed with --no-index). NOT RUN ON A GPU by the project yet: written for the day such a
# machine is available; under 10 minutes on one GPU and a few CPU cores (estimated, not measured).
#
#   deploy/gpu/bench-gpu.sh [OUT_DIR]      (default benchmarks/results/gpu-<UTC time>)
#
# Measures what that image can:
#   1. the paper's protocol on PyTorch eager CUDA, FP32 (the class of the paper's 137.5 ms
#      RTX 2070 row), synchronised: omniunet-bench --device rtx2070 --allow-mismatch
#      --baseline torch (every figure labelled with this host, not an RTX 2070), beside the
#      runtime's own choice here (device auto: the CPU, since this onnxruntime has no GPU);
#   2. FP16 on PyTorch eager CUDA (autocast): benchmarks/torch_eager.py;
#   3. the runtime's CPU path on this host: omniunet-bench --device cpu.
# On the published architecture, untrained (latency does not depend on the weights), at the
# paper's 720x900, exported here (omniunet-export needs torch, which the image has).
# PYTHON: the interpreter with CUDA torch and this checkout installed (pip install --no-deps -e .).
set -euo pipefail
cd "$(dirname "$0")/../.."
start=$SECONDS
PY=${PYTHON:-python3}
out=${1:-benchmarks/results/gpu-$(date -u +%Y%m%dT%H%M%SZ)}
mkdir -p "$out"
log() { echo "bench-gpu: $*"; }

"$PY" - "$out/host.json" <<'PY'
import json, platform, sys
import onnxruntime as ort
import torch
rec = {"python": platform.python_version(), "machine": platform.machine(), "torch": torch.__version__,
       "cuda": torch.version.cuda, "cuda_available": torch.cuda.is_available(),
       "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
       "onnxruntime": ort.__version__, "providers": ort.get_available_providers()}
open(sys.argv[1], "w").write(json.dumps(rec, indent=1) + "\n")
print(rec)
if not rec["cuda_available"]:
    raise SystemExit("bench-gpu: torch sees no CUDA device here")
PY

model=$out/omniunet_720x900.onnx
if [[ ! -f $model ]]; then
    t0=$SECONDS
    "$PY" -m omniunet_export.cli --untrained -o "$model"
    log "exported the untrained 720x900 model in $((SECONDS - t0)) s"
fi

t0=$SECONDS
"$PY" -m omniunet_bench.cli --device rtx2070 --allow-mismatch --model "$model" --baseline torch \
    --iterations 20 --warmup 3 --json "$out/paper-protocol-fp32.json"
log "paper protocol, PyTorch eager CUDA FP32 vs the runtime's choice here, in $((SECONDS - t0)) s"

t0=$SECONDS
"$PY" benchmarks/torch_eager.py "$model" "$out/torch-eager-cuda.json" --device cuda --iterations 20 --warmup 3
log "PyTorch eager CUDA FP32 and FP16 in $((SECONDS - t0)) s"

t0=$SECONDS
"$PY" -m omniunet_bench.cli --device cpu --model "$model" --iterations 10 --warmup 2 --json "$out/runtime-cpu.json"
log "the runtime's CPU path in $((SECONDS - t0)) s"

log "records in $out ($((SECONDS - start)) s in all)"
