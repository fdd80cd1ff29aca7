"""The workers of a campaign and the loop that hands them inputs, one task each.

Each worker is a :class:`~.worker.Worker` actor with ``max_restarts`` and ``max_task_retries``:
a worker process that dies mid-input (killed, out of memory, its host lost) is restarted by
Ray, loads its Segmenter again and runs that input again from the start (into a new partial
folder; the dead attempt's is removed by the campaign). An input whose every attempt kills its
worker is reported failed, and the worker is replaced by a fresh one, so the campaign goes on.

The loop submits one input to each idle worker, then alternates between the finished tasks
(:func:`ray.wait`, no wall-clock deadline: it only bounds each look) and the progress sink's
events, handed to the callbacks before they are acknowledged (:mod:`.progress`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from ..errors import FleetError, one_line
from .cluster import ray
from .progress import Sink
from .worker import Worker

#: Restarts of one worker process Ray makes (each after the process died).
MAX_RESTARTS = 4
#: Attempts of one input after the first, each after its worker died.
MAX_TASK_RETRIES = 2
#: Workers replaced (restarts spent) before the campaign gives up.
MAX_REPLACEMENTS = 8
#: How long one look at the tasks waits for the progress sink, s (a poll, not a deadline).
POLL_S = 0.2
#: How long the clean-up after an interruption waits for killed workers, s.
STOP_WAIT_S = 120.0


class Pool:
    """``workers`` actors of :class:`~.worker.Worker` on ``model``, and the progress sink."""

    def __init__(self, model: str | Path, settings: dict, workers: int, *, cpus_per_worker: float = 1,
                 gpus_per_worker: float = 0) -> None:
        r = ray()
        total = float(r.cluster_resources().get("CPU", 0))
        if workers * cpus_per_worker > total:
            raise FleetError(f"{workers} workers of {cpus_per_worker:g} CPUs need {workers * cpus_per_worker:g}; the"
                             f" Ray cluster has {total:g}: give fewer --workers or --cpus-per-worker")
        self.model, self.settings = str(model), dict(settings)
        self._cls = r.remote(num_cpus=cpus_per_worker, num_gpus=gpus_per_worker, max_restarts=MAX_RESTARTS,
                             max_task_retries=MAX_TASK_RETRIES)(Worker)
        self.sink = r.remote(num_cpus=0)(Sink).remote()
        self.actors = [self._cls.remote(self.model, self.settings) for _ in range(workers)]
        self.replaced = 0
        self.identities = [self._identity(a) for a in self.actors]

    def _identity(self, actor) -> dict:
        r = ray()
        try:
            return r.get(actor.identity.remote())
        except r.exceptions.RayActorError as exc:  # __init__ raised: the model, the device
            raise FleetError(one_line(f"a worker could not load {self.model}: {_cause(exc)}")) from None

    def _replace(self, k: int) -> None:
        r = ray()
        self.replaced += 1
        if self.replaced > MAX_REPLACEMENTS:
            raise FleetError(f"workers died {self.replaced} times beyond their restarts: giving up")
        r.kill(self.actors[k], no_restart=True)
        self.actors[k] = self._cls.remote(self.model, self.settings)
        self.identities[k] = self._identity(self.actors[k])

    def run(self, jobs: Sequence[dict], method: str, *, on_result: Callable[[dict, dict], None],
            on_event: Callable[[dict], None] | None = None) -> None:
        """Run ``method`` ("relabel", "evaluate") on every job, each on one worker;
        ``on_result(job, result)`` in the driver as each ends (a worker that died on every
        attempt gives ``{"status": "failed", "error": ...}``); ``on_event(event)`` for each
        progress event, before the worker that sent it is acknowledged."""
        r = ray()
        queue = list(jobs)
        idle = list(range(len(self.actors)))
        self.pending: dict = {}
        acked = -1
        while queue or self.pending:
            while queue and idle:
                k, job = idle.pop(0), queue.pop(0)
                self.pending[getattr(self.actors[k], method).remote(job, self.sink)] = (k, job)
            ready, _ = r.wait(list(self.pending), num_returns=1, timeout=0)
            for ref in ready:
                k, job = self.pending.pop(ref)
                try:
                    result = r.get(ref)
                except r.exceptions.RayActorError as exc:
                    result = {"name": job["name"], "status": "failed",
                              "error": one_line(f"its worker died on every attempt ({1 + MAX_TASK_RETRIES}):"
                                                f" {_cause(exc)}", 2000)}
                    self._replace(k)
                except r.exceptions.RayTaskError as exc:  # a bug in the worker, not the input
                    result = {"name": job["name"], "status": "failed",
                              "error": one_line(f"the worker raised {_cause(exc)}", 2000)}
                idle.append(k)
                on_result(job, result)
            events = r.get(self.sink.drain.remote(acked, 0.0 if ready else POLL_S))
            for seq, ev in events:
                if on_event is not None:
                    on_event(ev)
                acked = seq

    def close(self, *, wait: bool = False) -> None:
        """Kill the workers (no restart) and the sink; with ``wait``, until the tasks that
        were running have ended (so nothing of theirs is written after)."""
        r = ray()
        for a in self.actors:
            try:
                r.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone, or Ray itself is stopping
                pass
        pending = list(getattr(self, "pending", {}))
        if wait and pending:
            try:
                r.wait(pending, num_returns=len(pending), timeout=STOP_WAIT_S)
            except Exception:  # noqa: BLE001
                pass
        try:
            r.kill(self.sink)
        except Exception:  # noqa: BLE001
            pass


def _cause(exc: BaseException) -> str:
    """The first line that says why, of a Ray error's long text."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException) and not isinstance(cause, type(exc)):
        return f"{type(cause).__name__}: {cause}"
    text = str(exc).strip().splitlines()
    return next((line for line in reversed(text) if line.strip()), type(exc).__name__) if text else type(exc).__name__
