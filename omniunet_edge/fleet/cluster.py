"""The Ray instance a campaign runs on: a local one started for it (embedded, the default),
or a running cluster joined at an address; and the one place this wing imports Ray.

Embedded, Ray is started with this machine's CPUs, no dashboard and a small object store
(the tasks pass file paths and summaries, never frames), and it listens on loopback only:
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` makes Ray take the loopback address as the node's,
so its servers (GCS, raylet, workers) bind 127.0.0.1 alone (tests/fleet checks the sockets).
Ray's token authentication stays on: where the environment names no mode and no token, a
fresh token is made for this instance and handed to its processes in the environment
(nothing is written to ``~/.ray``); joining a cluster, Ray finds the cluster's token as it
always does (``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH``, ``~/.ray/auth_token``).

``ray.init`` replaces the process's SIGTERM handler; the one in place before is put back, so
``omniunet-fleet`` still stops (and cleans up) on SIGTERM as every other tool does.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

from ..errors import FleetError, one_line

log = logging.getLogger(__name__)

#: The environment a local instance is started with (names Ray reads).
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
AUTH_MODE_ENV = "RAY_AUTH_MODE"
AUTH_TOKEN_ENV = "RAY_AUTH_TOKEN"
#: A local instance's object store: records and evaluations only pass through it.
OBJECT_STORE_BYTES = 256 << 20


def ray():
    """The ``ray`` module (imported here, on first use).

    Raises:
        FleetUnavailable: Ray is not installed.
    """
    from . import INSTALL_HINT  # noqa: F401  (the package checked Ray is there)

    import ray as _ray

    return _ray


@dataclass
class Cluster:
    """A connection to Ray: ``embedded`` (a local instance this process started), or a
    cluster joined at ``address``; ``owned``: this process connected and disconnects."""

    address: str | None
    embedded: bool
    owned: bool
    start_s: float
    cpus: float
    _env: dict[str, str | None] = field(default_factory=dict, repr=False)

    def shutdown(self) -> None:
        """Disconnect (and stop a local instance) where this process connected; the
        environment set for a local instance is put back."""
        if self.owned:
            with _keep_sigterm():
                ray().shutdown()
            self.owned = False
        for k, v in self._env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        self._env.clear()


class _keep_sigterm:
    """Put the SIGTERM handler back after Ray replaced it (main thread only)."""

    def __enter__(self):
        self.main = threading.current_thread() is threading.main_thread()
        self.handler = signal.getsignal(signal.SIGTERM) if self.main else None
        return self

    def __exit__(self, *exc) -> None:
        if self.main and self.handler is not None:
            signal.signal(signal.SIGTERM, self.handler)


def connect(address: str | None = None, *, num_cpus: int | None = None) -> Cluster:
    """Start a local Ray instance (``address`` None) with ``num_cpus`` (default this machine's),
    or join the cluster at ``address`` ("auto", "HOST:PORT", "ray://HOST:PORT"). A process
    already connected to Ray keeps that connection (``owned`` False: it is not shut down).

    Raises:
        FleetError: Ray could not start, or the cluster could not be joined (one line).
    """
    started = time.perf_counter()
    if "ray" in sys.modules and sys.modules["ray"].is_initialized():
        r = sys.modules["ray"]
        return Cluster(address, False, False, 0.0, float(r.cluster_resources().get("CPU", 0)))
    env: dict[str, str | None] = {}
    if address is None:
        wanted = {LOOPBACK_ENV: "0"}
        if "ray" in sys.modules:  # its settings were read at import: Ray's own default token (~/.ray)
            log.warning("Ray was imported before the local instance was set up: it may listen beyond loopback")
        elif AUTH_MODE_ENV not in os.environ and AUTH_TOKEN_ENV not in os.environ:
            wanted.update({AUTH_MODE_ENV: "token", AUTH_TOKEN_ENV: secrets.token_hex(32)})
        for k, v in wanted.items():
            env[k] = os.environ.get(k)
            os.environ[k] = v
    r = ray()
    kwargs = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    if address is None:
        kwargs.update(num_cpus=num_cpus or os.cpu_count() or 1, object_store_memory=OBJECT_STORE_BYTES)
    try:
        with _keep_sigterm():
            r.init(address=address, **kwargs)
    except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError, its own types
        for k, v in env.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
        where = f"join the Ray cluster at {address}" if address else "start a local Ray instance"
        raise FleetError(one_line(f"cannot {where}: {type(exc).__name__}: {exc}")) from None
    cpus = float(r.cluster_resources().get("CPU", 0))
    return Cluster(address, address is None, True, time.perf_counter() - started, cpus, env)
