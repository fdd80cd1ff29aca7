"""What machine this is: Jetson model (device tree), power mode and clock lock, GPU name,
CPU model. Every reader takes a ``root`` so tests run it on fake files."""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path

from .profiles import BenchError, Profile


@dataclass(frozen=True)
class Host:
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


def cpu_model(root: Path) -> tuple[str, int]:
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


def nvidia_smi_gpu_name() -> str | None:
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        out = subprocess.run([exe, "--query-gpu=name", "--format=csv,noheader"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    name = out.stdout.strip().splitlines()
    return name[0].strip() if out.returncode == 0 and name else None


def detect_host(root: Path = Path("/"), gpu_name: str | None = None) -> Host:
    """Read this machine (or the fake tree under ``root``); ``gpu_name`` overrides the query."""
    model = _read(root / "proc/device-tree/model")
    jetson = model if model and "jetson" in model.lower() else None
    cpu, count = cpu_model(root)
    return Host(
        cpu_model=cpu,
        cpu_count=count,
        jetson_model=jetson,
        power_mode=jetson_power_mode(root) if jetson else None,
        clocks_locked=gpu_clocks_locked(root) if jetson else None,
        gpu_name=gpu_name if gpu_name is not None else (None if jetson else nvidia_smi_gpu_name()),
    )


def host_matches(profile: Profile, host: Host) -> bool:
    if profile.kind == "cpu":
        return True
    if profile.kind == "jetson":
        return any(m in (host.jetson_model or "") for m in profile.match.get("device_tree_model", []))
    return any(m in (host.gpu_name or "") for m in profile.match.get("gpu_name", []))


def check_host(profile: Profile, host: Host, allow_mismatch: bool) -> bool:
    """Whether the run is on the profile's own hardware. Raises unless ``allow_mismatch``.

    Raises:
        BenchError: the host is not the profile's device and mismatches are not allowed.
    """
    if host_matches(profile, host):
        return True
    if not allow_mismatch:
        raise BenchError(
            f"--device {profile.name} measures a {profile.title}, but this host is: {host.describe()}."
            f" Use --device cpu, or --allow-mismatch to run anyway with every figure labelled with this host."
        )
    return False
