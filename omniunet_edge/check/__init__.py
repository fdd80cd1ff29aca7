"""Flight-readiness wing: ``omniunet-check``, one verdict on whether a model is fit to fly on
this device.

Polygraphy's ``polygraphy run --trt --onnxrt`` idea for this model, without Polygraphy: the
model under test on the chosen provider against a CPU FP32 reference on the same normalised
inputs (the built-in sample and the user's frames), the node assignment per provider (which
op types fell back from TensorRT), warm latency against a budget and the paper's figures,
memory, and one verdict, ``fit to fly`` or ``not fit`` with every failed criterion, with a
JSON report for bug reports. Node op types and metadata come straight from the ONNX file
through the core's :mod:`omniunet_edge.onnxfile` (no ``onnx`` package).

=============== =====================================================================
module          what
=============== =====================================================================
``run``         the check: sessions, inputs, the per-frame loop, timing (``run_check``)
``compare``     per-frame figures (agreement, per class, max |dlogit|, drift, non-finite)
``assignment``  provider per node from ONNX Runtime's assignment API or profiling trace;
                the TensorRT fallback
``host``        the host (the project's one reader), versions, the paper's 673 ms (Orin) /
                137.5 ms (RTX 2070) from ``data/paper.json``, memory
``verdict``     the criteria and thresholds, the verdict, the JSON report
=============== =====================================================================

Imports numpy and onnxruntime only (no torch, no onnx, no benchmark package: it runs on the
Jetson's runtime install). What ran here: everything on the CPU provider, on real FP32, FP16
and INT8 exports of the reduced architecture and a graph that outputs NaN (tests/check/).
NOT RUN HERE (no GPU): TensorRT and CUDA sessions, nvidia-smi, a Jetson device tree; those
lines sit behind small seams (the backend's own ``provider_args``, ``assignment.from_assignment_info`` /
``from_profile``, ``host.detect_host`` / ``gpu_memory_from_smi``) tested with fake data.
"""
