"""The machine the check runs on: host, versions, the paper's figure for it, memory.

The paper's figures (PyTorch eager, 720x900): 673 ms a frame on a Jetson Orin Nano (15 W),
137.5 ms on an RTX 2070. They are taken from the benchmark package's device profiles
(``omniunet_bench.profiles``) where it is installed, else from :data:`PAPER` (the same
figures; the runtime install on a Jetson has no benchmark package). The host is detected by
``omniunet_bench.host.detect_host`` where installed, else by the small reader here: the
device-tree model (``/proc/device-tree/model``) and ``nvidia-smi``'s GPU name.

Every reader takes its source as an argument (a root folder, nvidia-smi's text), so the
tests run them on fake data. What ran here: the readers on this CPU-only machine and on fake
Jetson, RTX 2070 and nvidia-smi data (tests/check/test_host.py). NOT RUN HERE: nvidia-smi
itself and a real Jetson device tree.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

#: The paper's figures by profile name: title, device match, ms per frame (PyTorch eager,
#: 720x900 RGB-D-T, batch 1). The same as benchmarks/omniunet_bench/profiles/*.json.
PAPER = {
    "orin": {"title": "NVIDIA Jetson Orin Nano 8 GB", "kind": "jetson", "match": ["Orin Nano"], "paper_ms": 673.0},
    "rtx2070": {"title": "NVIDIA GeForce RTX 2070 (8 GB)", "kind": "discrete-gpu", "match": ["RTX 2070"],
                "paper_ms": 137.5},
}
#: The input size the paper's figures are for.
PAPER_SIZE = (720, 900)


def _read(path: Path) -> str | None:
    try:
        return path.read_bytes().decode(errors="replace").replace("\x00", "").strip()
    except OSError:
        return None


def nvidia_smi(*query: str, timeout: float = 10.0) -> str | None:
    """``nvidia-smi QUERY...``'s stdout, or None where it is missing or fails. NOT RUN HERE
    (no nvidia-smi on the development machine)."""
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, *query], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


def gpu_name_from_smi(text: str | None) -> str | None:
    """The first GPU's name from ``nvidia-smi --query-gpu=name --format=csv,noheader``."""
    lines = [line.strip() for line in (text or "").splitlines() if line.strip()]
    return lines[0] if lines else None


def _own_detect(root: Path, gpu_name: str | None) -> dict:
    model = _read(root / "proc/device-tree/model")
    jetson = model if model and "jetson" in model.lower() else None
    cpuinfo = _read(root / "proc/cpuinfo") or ""
    names = [line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.lower().startswith("model name")]
    return {"cpu_model": names[0] if names else platform.processor() or "unknown CPU",
            "cpu_count": sum(1 for line in cpuinfo.splitlines() if line.startswith("processor")) or os.cpu_count(),
            "jetson_model": jetson, "power_mode": None, "clocks_locked": None,
            "gpu_name": None if jetson else gpu_name}


def detect_host(root: Path = Path("/"), gpu_name: str | None | Callable[[], str | None] = None,
                use_bench: bool = True) -> dict:
    """This machine as a dict (cpu_model, cpu_count, jetson_model, power_mode, clocks_locked,
    gpu_name), by the benchmark package's reader where installed and ``use_bench``.
    ``gpu_name``: the GPU's name, or a callable that queries it (default: nvidia-smi)."""
    if gpu_name is None:
        gpu_name = lambda: gpu_name_from_smi(nvidia_smi("--query-gpu=name", "--format=csv,noheader"))  # noqa: E731
    name = gpu_name() if callable(gpu_name) else gpu_name
    if use_bench:
        try:
            from omniunet_bench.host import detect_host as bench_detect
        except ImportError:
            pass
        else:
            host = bench_detect(root, gpu_name=name if name is not None else "").to_dict()
            host["gpu_name"] = host.get("gpu_name") or None
            host["detected_by"] = "omniunet_bench.host"
            return host
    host = _own_detect(root, name)
    host["detected_by"] = "omniunet_edge.check.host"
    return host


#: x86 flags (``/proc/cpuinfo``) that change which integer and bf16 kernels ONNX Runtime's
#: MLAS and OpenVINO pick: without VNNI the u8s8 path multiplies with ``vpmaddubsw``, whose
#: int16 sums can saturate (ORT's quantisation docs: use reduce_range or u8u8 there).
X86_KERNEL_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16")


def cpu_features(root: Path = Path("/"), machine: str | None = None) -> dict:
    """The kernels this CPU offers that INT8 and BF16 figures depend on.

    Returns a dict: ``arch`` (``x86_64``, ``aarch64``, ...), ``flags`` (the
    :data:`X86_KERNEL_FLAGS` present, or ARM's ``asimddp``/``i8mm``/``bf16``), ``vnni``
    (bool: AVX-512 VNNI or AVX-VNNI, ARM dot product), ``bf16`` and ``amx`` (bools) and
    ``int8_kernels``: one line naming the INT8 path, e.g. ``x86 AVX-512 without VNNI``.
    ``root``/``machine`` let tests read fake trees."""
    machine = machine or platform.machine() or "unknown"
    text = _read(root / "proc/cpuinfo") or ""
    seen: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            seen.update(value.split())
    arm = machine.lower() in ("aarch64", "arm64") or machine.lower().startswith("arm")
    if arm:
        flags = [f for f in ("asimd", "asimddp", "i8mm", "bf16", "sve") if f in seen]
        vnni, bf16, amx = "asimddp" in seen, "bf16" in seen, False
        kernels = ("ARM NEON with dot product" + (" and I8MM" if "i8mm" in seen else "")) if vnni else "ARM NEON without dot product"
    else:
        flags = [f for f in X86_KERNEL_FLAGS if f in seen]
        vnni = "avx512_vnni" in seen or "avx_vnni" in seen
        bf16, amx = "avx512_bf16" in seen or "amx_bf16" in seen, "amx_tile" in seen
        width = "AVX-512" if "avx512f" in seen else "AVX2" if "avx2" in seen else "SSE"
        if not seen:
            kernels = f"{machine} (CPU flags not readable)"
        elif vnni:
            kernels = f"x86 {width} with {'AVX-512 VNNI' if 'avx512_vnni' in seen else 'AVX-VNNI'}" + (", AMX" if amx else "")
        else:
            kernels = f"x86 {width} without VNNI"
    return {"arch": machine, "flags": flags, "vnni": vnni, "bf16": bf16, "amx": amx, "int8_kernels": kernels}


def paper_profiles(use_bench: bool = True) -> dict[str, dict]:
    """The paper's figure and device match per profile, from the benchmark package's
    profiles where installed, else :data:`PAPER`."""
    if use_bench:
        try:
            from omniunet_bench.profiles import load_profile
        except ImportError:
            pass
        else:
            out = {}
            for name in PAPER:
                p = load_profile(name)
                match = p.match.get("device_tree_model") or p.match.get("gpu_name") or []
                out[name] = {"title": p.title, "kind": p.kind, "match": list(match), "paper_ms": p.paper_ms}
            return out
    return {k: dict(v) for k, v in PAPER.items()}


def paper_figure(host: dict, size: tuple[int, int], profiles: dict[str, dict] | None = None) -> dict | None:
    """The paper's figure for this host (a Jetson Orin Nano or an RTX 2070), or None. Says
    whether it is comparable: only at the paper's 720x900 input."""
    profiles = profiles if profiles is not None else paper_profiles()
    for name, p in profiles.items():
        seen = host.get("jetson_model") if p["kind"] == "jetson" else host.get("gpu_name")
        if seen and any(m in seen for m in p["match"]):
            comparable = tuple(size) == PAPER_SIZE
            return {"profile": name, "title": p["title"], "paper_ms": p["paper_ms"], "comparable": comparable,
                    "note": "PyTorch eager FP32, 720x900, batch 1 (the paper)" if comparable else
                    f"the paper's figure is for 720x900; this model is {size[0]}x{size[1]}: not comparable"}
    return None


def gpu_memory_from_smi(text: str | None, pid: int) -> float | None:
    """MB of GPU memory process ``pid`` holds, from ``nvidia-smi
    --query-compute-apps=pid,used_memory --format=csv,noheader,nounits``; None where it is
    not listed (or nvidia-smi gave nothing: a Jetson's unified memory is not listed)."""
    total, seen = 0.0, False
    for line in (text or "").splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2:
            continue
        try:
            if int(parts[0]) != pid:
                continue
            total += float(parts[1])
            seen = True
        except ValueError:
            continue
    return total if seen else None


def gpu_memory_mb(pid: int | None = None) -> tuple[float | None, str]:
    """(MB, how it was read) of GPU memory this process holds. NOT RUN HERE."""
    pid = os.getpid() if pid is None else pid
    text = nvidia_smi("--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits")
    if text is None:
        return None, "not readable (no nvidia-smi; a Jetson's GPU shares the RSS's memory)"
    mb = gpu_memory_from_smi(text, pid)
    return mb, "nvidia-smi --query-compute-apps" if mb is not None else "not listed by nvidia-smi"


def versions() -> dict[str, str | None]:
    """Versions a bug report needs."""
    import numpy
    import onnxruntime

    from .. import __version__
    from ..providers import tensorrt_version

    try:
        import cv2

        opencv = cv2.__version__
    except ImportError:  # pragma: no cover - a dependency of the runtime
        opencv = None
    return {"omniunet_edge": __version__, "onnxruntime": onnxruntime.__version__, "numpy": numpy.__version__,
            "opencv": opencv, "tensorrt": tensorrt_version(), "python": platform.python_version(),
            "platform": platform.platform()}
