"""What machine this is, for the benchmark: the runtime's host reader
(:mod:`omniunet_edge.check.host`: Jetson model, power mode and clock lock, GPU name, CPU
model) and whether the host is a device profile's own hardware."""

from __future__ import annotations

from omniunet_edge.check.host import Host, device_matches, read_host

from .profiles import BenchError, Profile

#: The benchmark reads the host as the check does: one reader (``read_host``).
detect_host = read_host

__all__ = ["Host", "check_host", "detect_host", "host_matches"]


def host_matches(profile: Profile, host: Host) -> bool:
    """Whether ``host`` is ``profile``'s device (the CPU profile: any host)."""
    return device_matches(profile.kind, profile.match, host.jetson_model, host.gpu_name)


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
