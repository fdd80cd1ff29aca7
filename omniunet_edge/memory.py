"""This process's peak resident set: the one reader every part of the project uses (the
check, the bench's workers, the INT8 calibration's per-step figures).

Linux's ``VmHWM`` (``/proc/self/status``) belongs to the process's own memory map, so a
spawned worker reads its own peak (``ru_maxrss`` would carry the parent's across the
spawn's execve); it can be restarted by writing ``5`` to ``/proc/self/clear_refs``, which is
how a step measures itself. Elsewhere ``ru_maxrss`` is the fallback (KiB on Linux, bytes on
macOS) and a reset is not possible. What ran here: Linux only.
"""

from __future__ import annotations

import resource
import sys
from pathlib import Path

_peak_before_mark = 0.0


def hwm_mb() -> float:
    """The kernel's high-water mark of this process's RSS, MB (since the last :func:`mark`)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 2**20 if sys.platform == "darwin" else kib / 1024.0


def mark() -> bool:
    """Restart the kernel's high-water mark so :func:`hwm_mb` measures from now; the peak so
    far is kept for :func:`peak_rss_mb`. False where it cannot be restarted (then
    :func:`hwm_mb` still includes everything before)."""
    global _peak_before_mark
    _peak_before_mark = max(_peak_before_mark, hwm_mb())
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def reset_peak_rss() -> None:
    """Start measuring :func:`peak_rss_mb` from now (forgets the peak so far)."""
    global _peak_before_mark
    mark()
    _peak_before_mark = 0.0


def peak_rss_mb() -> float:
    """Peak RSS (MB) of this process since it started or since :func:`reset_peak_rss`,
    across the :func:`mark` calls made in between."""
    return round(max(_peak_before_mark, hwm_mb()), 1)
