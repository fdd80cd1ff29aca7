"""``omniunet-fleet eval``: several labelled sets scored at once, one set per task, each with
:func:`~omniunet_edge.eval.metrics.evaluate` on a warm worker; the paper's metrics per set and
pooled over all their images (:func:`pool_evaluations`: the figures of one set holding every
image of them, as :class:`~omniunet_edge.eval.metrics.Evaluation` computes them)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from ..errors import InputError
from ..eval.metrics import Evaluation
from .inputs import name_inputs
from .pool import Pool
from .progress import Bar


def pool_evaluations(evaluations: Mapping[str, Evaluation]) -> Evaluation:
    """One Evaluation of every image of ``evaluations`` (ids prefixed ``<set>/``).

    Raises:
        InputError: none given, or sets scored with other class tables or sensors.
    """
    evs = list(evaluations.items())
    if not evs:
        raise InputError("no set was evaluated")
    first = evs[0][1]
    pooled = Evaluation(first.classes, modalities=first.modalities)
    for name, ev in evs:
        if ev.classes != first.classes or ev.modalities != first.modalities:
            raise InputError(f"set {name} was scored with other classes or sensors than {evs[0][0]}: not pooled")
        pooled.ids += [f"{name}/{i}" for i in ev.ids]
        pooled.confusions += list(ev.confusions)
        for m, n in ev.modality_images.items():
            pooled.modality_images[m] = pooled.modality_images.get(m, 0) + n
    return pooled


def evaluate_sets(sets: Sequence[str | Path], pool: Pool, *, modalities: Sequence[str], split: Path | None = None,
                  limit: int | None = None, progress: bool = False,
                  on_event: Callable[[dict], None] | None = None) -> tuple[dict[str, Evaluation], dict[str, str]]:
    """Each set scored on ``pool``: (name -> Evaluation, name -> why it could not be), names
    as the sets' folder names (collisions resolved as for a campaign's inputs), in order."""
    named = name_inputs([(Path(s), "frames") for s in sets])
    jobs = [{"name": i.name, "data": str(i.path), "modalities": list(modalities),
             "split": str(split) if split else None, "limit": limit} for i in named]
    done: dict[str, Evaluation] = {}
    failed: dict[str, str] = {}
    bar = Bar(len(jobs), progress, desc="omniunet-fleet eval")

    def on_result(job: dict, result: dict) -> None:
        if result.get("status") == "ok":
            done[job["name"]] = result["evaluation"]
        else:
            failed[job["name"]] = result["error"]
        bar.input_done()

    def event(ev: dict) -> None:
        bar.event(ev)
        if on_event is not None:
            on_event(ev)

    try:
        pool.run(jobs, "evaluate", on_result=on_result, on_event=event)
    finally:
        bar.close()
    order = [i.name for i in named]
    return {n: done[n] for n in order if n in done}, {n: failed[n] for n in order if n in failed}
