"""The machine this runs on: host, versions, the paper's figure for it, memory. The one
host reader of the project: the benchmarks build on it (``omniunet_bench.host``).

The paper's figures (PyTorch eager, 720x900): 673 ms a frame on a Jetson Orin Nano (15 W),
137.5 ms on an RTX 2070, with the devices' names and how each is recognised, are package
data, ``omniunet_edge/data/paper.json`` (:func:`paper_devices`); the benchmark's device
profiles take them from there. The host is read from the device-tree model
(``/proc/device-tree/model``), ``/proc/cpuinfo``, a Jetson's nvpmodel status and GPU devfreq,
and ``nvidia-smi``'s GPU name (:func:`read_host`).

Every reader takes its source as an argument (a root folder, nvidia-smi's text), so the
tests run them on fake data. What ran here: the readers on this CPU-only machine and on fake
Jetson, RTX 2070 and nvidia-smi data (tests/check/test_host.py, tests/bench/test_bench.py).
NOT RUN HERE: nvidia-smi itself and a real Jetson device tree.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path


@functools.cache
def _paper() -> dict:
    return json.loads(resources.files("omniunet_edge").joinpath("data", "paper.json").read_text())


def paper_devices() -> dict[str, dict]:
    """The paper's devices by profile name: ``title``, ``kind`` (``jetson``, ``discrete-gpu``),
    ``match`` (substrings of the device-tree model or GPU name, keyed by which), ``paper_ms``
    (PyTorch eager, 720x900 RGB-D-T, batch 1) and ``paper_note`` (how the paper timed it).
    A fresh copy each call."""
    return json.loads(json.dumps(_paper()["devices"]))


def paper_size() -> tuple[int, int]:
    """The input size (height, width) the paper's figures are for."""
    h, w = _paper()["input_size"]
    return int(h), int(w)


@dataclass(frozen=True)
class Host:
    """This machine, as the check's report and the benchmark's records name it."""

    cpu_model: str
    cpu_count: int
    jetson_model: str | None = None
    power_mode: str | None = None
    clocks_locked: bool | None = None
    gpu_name: str | None = None

    @property
    def name(self) -> str:
        """The host as records and tables name it: the Jetson, else the GPU, else the CPU."""
        return self.jetson_model or self.gpu_name or self.cpu_model

    def describe(self) -> str:
        parts = [self.jetson_model or self.gpu_name or "no GPU", f"CPU {self.cpu_model} ({self.cpu_count} cores)"]
        if self.power_mode:
            parts.append(f"power mode {self.power_mode}")
        if self.clocks_locked is not None:
            parts.append("clocks locked" if self.clocks_locked else "clocks not locked")
        return ", ".join(parts)

    def to_dict(self) -> dict:
        return asdict(self)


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


def cpu_model(root: Path) -> tuple[str, int]:
    """(model name, logical CPUs) from ``/proc/cpuinfo``; an ARM CPU without a model name is
    named by its part number."""
    text = _read(root / "proc/cpuinfo") or ""
    names = [line.split(":", 1)[1].strip() for line in text.splitlines() if line.lower().startswith("model name")]
    count = sum(1 for line in text.splitlines() if line.startswith("processor"))
    if names:
        return names[0], count or len(names)
    parts = [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("CPU part")]
    return (f"ARM CPU part {parts[0]}" if parts else "unknown CPU"), count


def jetson_power_mode(root: Path) -> str | None:
    """The nvpmodel mode name: the id in /var/lib/nvpmodel/status looked up in /etc/nvpmodel.conf."""
    status = _read(root / "var/lib/nvpmodel/status")
    if not status or "pmode:" not in status:
        return None
    mode_id = int(status.split("pmode:", 1)[1].split()[0])
    conf = _read(root / "etc/nvpmodel.conf") or ""
    for line in conf.splitlines():
        line = line.strip()
        if line.startswith("< POWER_MODEL") and f"ID={mode_id} " in line + " ":
            for token in line.strip("<> ").split():
                if token.startswith("NAME="):
                    return token[len("NAME="):]
    return f"mode {mode_id}"


def gpu_clocks_locked(root: Path) -> bool | None:
    """True when the GPU's devfreq minimum equals its maximum (jetson_clocks)."""
    base = root / "sys/class/devfreq"
    if not base.is_dir():
        return None
    for d in sorted(base.iterdir()):
        if "gpu" in d.name or "ga10b" in d.name or "gv11b" in d.name:
            lo, hi = _read(d / "min_freq"), _read(d / "max_freq")
            if lo and hi:
                return lo == hi
    return None


def smi_gpu_name() -> str | None:
    """The first GPU's name by nvidia-smi; None without one. NOT RUN HERE."""
    return gpu_name_from_smi(nvidia_smi("--query-gpu=name", "--format=csv,noheader"))


def read_host(root: Path = Path("/"), gpu_name: str | None | Callable[[], str | None] = None) -> Host:
    """This machine (or the fake tree under ``root``).

    ``gpu_name``: the GPU's name, or a callable that queries it (default: nvidia-smi); asked
    only off a Jetson, whose GPU the device tree names. An empty name means no GPU."""
    model = _read(root / "proc/device-tree/model")
    jetson = model if model and "jetson" in model.lower() else None
    cpu, count = cpu_model(root)
    gpu = None
    if not jetson:
        gpu = (gpu_name or smi_gpu_name)() if gpu_name is None or callable(gpu_name) else gpu_name
    return Host(
        cpu_model=cpu,
        cpu_count=count,
        jetson_model=jetson,
        power_mode=jetson_power_mode(root) if jetson else None,
        clocks_locked=gpu_clocks_locked(root) if jetson else None,
        gpu_name=gpu or None,
    )


def detect_host(root: Path = Path("/"), gpu_name: str | None | Callable[[], str | None] = None) -> dict:
    """:func:`read_host` as the check's report holds it: a dict (cpu_model, cpu_count,
    jetson_model, power_mode, clocks_locked, gpu_name)."""
    return read_host(root, gpu_name).to_dict()


def device_matches(kind: str, match: dict[str, list[str]], jetson_model: str | None, gpu_name: str | None) -> bool:
    """Whether a host with this device-tree model and GPU name is the device ``kind`` and
    ``match`` describe (:func:`paper_devices`; a benchmark profile). A ``cpu`` device is any host."""
    if kind == "cpu":
        return True
    if kind == "jetson":
        return any(m in (jetson_model or "") for m in match.get("device_tree_model", []))
    return any(m in (gpu_name or "") for m in match.get("gpu_name", []))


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


def paper_figure(host: dict, size: tuple[int, int], devices: dict[str, dict] | None = None) -> dict | None:
    """The paper's figure for this host (a :func:`detect_host` dict: a Jetson Orin Nano or an
    RTX 2070), or None. Says whether it is comparable: only at the paper's 720x900 input."""
    devices = devices if devices is not None else paper_devices()
    for name, p in devices.items():
        if p["kind"] != "cpu" and device_matches(p["kind"], p["match"], host.get("jetson_model"), host.get("gpu_name")):
            ph, pw = paper_size()
            comparable = tuple(size) == (ph, pw)
            return {"profile": name, "title": p["title"], "paper_ms": p["paper_ms"], "comparable": comparable,
                    "note": f"PyTorch eager FP32, {ph}x{pw}, batch 1 (the paper)" if comparable else
                    f"the paper's figure is for {ph}x{pw}; this model is {size[0]}x{size[1]}: not comparable"}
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
