"""What a measurement or a verified compile on this host depends on, beside the model: the
CPU model and the flags its kernels use, threads and the engines' versions.

The choice record of ``device="auto"`` (:mod:`.choice`) and the OpenVINO backend's verified
compile (:mod:`.openvino`) are keyed by it; anything that differs is a new measurement.
"""

from __future__ import annotations

import hashlib
import json
import platform
from pathlib import Path

#: CPU flags the engines' kernels depend on (/proc/cpuinfo names).
HOST_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def host_identity(threads: int, precision: str, root: Path = Path("/"), *, openvino: str | None = None) -> dict:
    """What a measured choice depends on, beside the model: CPU, flags, threads, versions
    (``openvino``: the installed OpenVINO's version, which the caller knows)."""
    import onnxruntime as ort

    try:
        cpuinfo = (root / "proc/cpuinfo").read_text(errors="replace")
    except OSError:
        cpuinfo = ""
    lines = cpuinfo.splitlines()
    names = [ln.split(":", 1)[1].strip() for ln in lines if ln.lower().startswith("model name")]
    flags = next((set(ln.split(":", 1)[1].split()) for ln in lines if ln.startswith("flags")), set())
    return {"cpu": names[0] if names else platform.processor() or platform.machine(),
            "machine": platform.machine(), "flags": [f for f in HOST_FLAGS if f in flags],
            "threads": threads, "onnxruntime": ort.__version__, "openvino": openvino,
            "openvino_precision": precision}


def host_key(host: dict) -> str:
    return hashlib.sha256(json.dumps(host, sort_keys=True).encode()).hexdigest()[:12]
