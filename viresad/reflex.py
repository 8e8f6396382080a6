"""The guard's reflex (`guard: probe`): a pinned domain's cap raised within the interval.

The loop acts on each interval's mean usage, so a domain whose demand steps up waits the
rest of the interval at its old cap; in the simulated host's client steps that is where the
SLO is lost (docs/research.md, docs/adaptive/reflex.txt). After each 1-s poll, a
domain whose newest sample reads at its cap, `guard_reflex_polls` polls running, gets
`guard_growth` x its cap at once: within a_max and its vCPUs, only upward, only over a cap
viresad wrote, by caps.py's validated write within half a sample period. The interval's end
then steps the filters and writes the caps as before (it may lower the cap again).

At its cap means sample >= (r - guard_margin) x cap, r the domain's learned pinned reading
(filters/guard.py), 1 until learned: where the accounting is exact a pinned domain reads its
cap. Where r - guard_margin < MIN_LEVEL, a pinned 1-s reading cannot be told from a steady
domain's at the paper's c (the real Xen's pinned guests read r = 0.87-0.91 of the cap and its
1-s samples jitter by 0.05, against a steady c = 0.8): there the reflex does nothing and the
guard works alone, at the interval's end.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from viresad.backends.base import DomainRef
from viresad.config import Config
from viresad.params import FilterParams

MIN_LEVEL = 0.9  # of the cap: a pinned reading below it is not told apart from a steady one


def enabled(p: FilterParams) -> bool:
    return p.guard == "probe" and p.guard_reflex_polls > 0


def in_use(config: Config) -> bool:
    """Whether any domain's parameters turn the reflex on: the loop skips it otherwise."""
    params = (config.controller, *config.domains.values(), *(g.params for g in config.groups))
    return any(enabled(p) for p in params)


@dataclass(frozen=True)
class Raise:
    """One domain's cap to raise now: `allocation_pct`, before caps.py's validation."""

    ref: DomainRef
    allocation_pct: float


class Reflex:
    """Counts each domain's polls running at its cap; says which caps to raise."""

    def __init__(self) -> None:
        self._at_cap: dict[DomainRef, int] = {}

    def forget(self, ref: DomainRef) -> None:
        self._at_cap.pop(ref, None)

    def raises(
        self,
        newest_pct: Mapping[DomainRef, float],
        cap_pct: Callable[[DomainRef], int],
        params_for: Callable[[str], FilterParams],
        learned_ratio: Callable[[str], float | None],
    ) -> list[Raise]:
        """After one poll: `newest_pct` is each domain's newest sample, `cap_pct` the cap in
        force that viresad wrote (0: none), `learned_ratio` the guard's r (None: not yet)."""
        out = []
        for ref, usage in newest_pct.items():
            p = params_for(ref.name)
            if not enabled(p):
                self._at_cap.pop(ref, None)
                continue
            cap = cap_pct(ref)
            ratio = learned_ratio(ref.name)
            level = (1.0 if ratio is None or not math.isfinite(ratio) else ratio) - p.guard_margin
            if not cap or level < MIN_LEVEL:
                self._at_cap.pop(ref, None)
                continue
            polls = self._at_cap.get(ref, 0) + 1 if usage >= level * cap else 0
            if polls >= p.guard_reflex_polls and cap < p.a_max:
                out.append(Raise(ref, min(p.guard_growth * cap, p.a_max)))
                polls = 0
            self._at_cap[ref] = polls
        return out
