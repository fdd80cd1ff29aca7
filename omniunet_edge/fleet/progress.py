"""Where a campaign is: the workers report to a :class:`Sink` (a small asyncio Ray actor,
no CPU of its own), the driver drains it between its looks at the tasks and draws one
progress bar (tqdm) across inputs and frames.

Events are dicts: ``start`` (an input begun, with the worker's pid and host), ``total`` (its
frame count), ``frame`` (``done`` frames of it). A report made with ``wait`` returns once the
driver has drained it and run its callbacks (:meth:`Sink.drain` acknowledges what it handed
out the time before): the workers wait so on each input's first frame only.
"""

from __future__ import annotations

import asyncio
import sys


class Sink:
    """The events of the workers, in arrival order, numbered."""

    def __init__(self) -> None:
        self._events: list[tuple[int, dict]] = []
        self._next = 0
        self._acked = -1
        self._cond: asyncio.Condition | None = None
        self._new: asyncio.Event | None = None

    def _sync(self) -> tuple[asyncio.Condition, asyncio.Event]:
        if self._cond is None:  # made on the actor's event loop
            self._cond, self._new = asyncio.Condition(), asyncio.Event()
        return self._cond, self._new

    async def report(self, event: dict, wait: bool = False) -> None:
        cond, new = self._sync()
        seq = self._next
        self._next += 1
        self._events.append((seq, event))
        new.set()
        if wait:
            async with cond:
                await cond.wait_for(lambda: self._acked >= seq)

    async def drain(self, acked: int, timeout_s: float) -> list[tuple[int, dict]]:
        """Acknowledge the events up to ``acked``; then the events since the last drain,
        waiting up to ``timeout_s`` for one."""
        cond, new = self._sync()
        async with cond:
            self._acked = max(self._acked, acked)
            cond.notify_all()
        if not self._events:
            new.clear()
            try:
                await asyncio.wait_for(new.wait(), timeout_s)
            except asyncio.TimeoutError:
                pass
        out, self._events = self._events, []
        return out


class Bar:
    """One tqdm bar over the campaign's frames (the total grows as inputs announce theirs),
    with inputs done/all beside it; None-safe when disabled."""

    def __init__(self, inputs: int, enabled: bool, desc: str = "omniunet-fleet") -> None:
        self.inputs, self.finished = inputs, 0
        self._done: dict[str, int] = {}
        self._totals: dict[str, int] = {}
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=0, desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True)
            self._postfix()

    def _postfix(self) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(f"inputs {self.finished}/{self.inputs}")

    def event(self, ev: dict) -> None:
        if self._bar is None:
            return
        name = ev.get("name")
        if ev["event"] == "start":  # a retry starts its frames again
            self._bar.update(-self._done.pop(name, 0))
        elif ev["event"] == "total":
            self._bar.total += ev["frames"] - self._totals.get(name, 0)  # a retry announces it again
            self._totals[name] = ev["frames"]
            self._bar.refresh()
        elif ev["event"] == "frame":
            step = ev["done"] - self._done.get(name, 0)
            self._done[name] = ev["done"]
            self._bar.update(step)

    def input_done(self) -> None:
        self.finished += 1
        self._postfix()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
