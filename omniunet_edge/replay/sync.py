"""Pairing recorded colour, depth and thermal messages by stamp, as the ROS 2 node does.

The node runs two approximate-time synchronisers with the same window: colour + depth +
thermal, and colour + depth alone, which is used only while no triple has come for
``thermal_timeout_s`` (:func:`omniunet_edge.ros.messages.thermal_missing`). Offline the
same rule is applied to the whole recording at once, deterministically: every colour frame
takes the nearest unused depth frame within ``slop_s`` (none: dropped), then the nearest
unused thermal frame within ``slop_s``; without one it runs on colour + depth only where
the node would (thermal missing for longer than the timeout), and is dropped otherwise.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass

from ..ros.messages import SYNC_SLOP_S, THERMAL_TIMEOUT_S, thermal_missing


@dataclass(frozen=True)
class Match:
    """One synchronised set: indices into the colour, depth and thermal lists (thermal None
    when colour + depth ran alone)."""

    colour: int
    depth: int
    thermal: int | None


@dataclass(frozen=True)
class Dropped:
    """A colour frame that was not segmented, and why."""

    colour: int
    reason: str


def _nearest(stamps: Sequence[float], used: set[int], t: float, slop: float) -> int | None:
    """Index of the unused stamp nearest to ``t`` within ``slop`` (``stamps`` sorted)."""
    lo = bisect.bisect_left(stamps, t - slop)
    hi = bisect.bisect_right(stamps, t + slop)
    best = None
    for i in range(lo, hi):
        if i not in used and (best is None or abs(stamps[i] - t) < abs(stamps[best] - t)):
            best = i
    return best


def synchronise(colour: Sequence[float], depth: Sequence[float], thermal: Sequence[float],
                slop_s: float = SYNC_SLOP_S, thermal_timeout_s: float = THERMAL_TIMEOUT_S
                ) -> tuple[list[Match], list[Dropped]]:
    """Match colour stamps (seconds) to depth and thermal ones; every list sorted ascending.

    Returns the matches in colour order and the colour frames dropped, with the reason.
    """
    for name, s in (("colour", colour), ("depth", depth), ("thermal", thermal)):
        if any(b < a for a, b in zip(s, s[1:])):
            raise ValueError(f"{name} stamps must be sorted")
    used_d: set[int] = set()
    used_t: set[int] = set()
    matches: list[Match] = []
    dropped: list[Dropped] = []
    last_triple: float | None = None
    for i, t in enumerate(colour):
        d = _nearest(depth, used_d, t, slop_s)
        if d is None:
            dropped.append(Dropped(i, f"no depth frame within {slop_s * 1e3:.0f} ms"))
            continue
        th = _nearest(thermal, used_t, t, slop_s)
        if th is not None:
            used_d.add(d)
            used_t.add(th)
            last_triple = t
            matches.append(Match(i, d, th))
        elif thermal_missing(last_triple, t, thermal_timeout_s):
            used_d.add(d)
            matches.append(Match(i, d, None))
        else:
            dropped.append(Dropped(i, f"waiting for thermal (last triple {t - last_triple:.3f} s ago)"))
    return matches, dropped
