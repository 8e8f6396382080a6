"""Which domains are controlled, and what they measured in the running interval.

Each poll tells which domains exist; a domain is tracked by name and controlled while it
is the same instance (DomainRef: a reboot keeps the name, not the domid). Samples are
added up per domain until the interval ends; throttling counters are kept as last read,
and turned into a per-interval throttled share at each control step.

Samples are checked here, at the boundary, one domain at a time (`sample_problem`): a
value that is not finite, negative, or above what the domain's vCPUs can use is dropped
and reported, so one guest's absurd reading never reaches the filters nor another guest.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from viresad.backends.base import DomainInfo, DomainRef, Poll, Throttling

log = logging.getLogger(__name__)

DOM0_ID = 0
# xl names a domain being received `NAME--incoming` (renamed to NAME when done) and the
# sender `NAME--migratedaway`: neither is a stable identity to cap.
MIGRATION_SUFFIXES = ("--incoming", "--migratedaway")
# A usage sample may exceed 100 x vCPUs by this share of it: xentop (and the cgroup and
# fake backends) divide CPU time by a wall-clock period measured separately, so a late or
# early frame reads a little high (1.05 x for a 50 ms jitter at 1 s periods). 10 % keeps
# those and still drops a value no guest can have used.
USAGE_TOLERANCE = 0.10


def sample_problem(usage_pct: float, max_vcpus: int) -> str | None:
    """Why a usage sample is not taken (the reason label), or None when it is plausible."""
    if not math.isfinite(usage_pct):
        return "not_finite"
    if usage_pct < 0.0:
        return "negative"
    if usage_pct > 100.0 * max(max_vcpus, 1) * (1.0 + USAGE_TOLERANCE):
        return "above_vcpus"
    return None


@dataclass(frozen=True)
class Rejected:
    """One usage sample dropped at the boundary."""

    ref: DomainRef
    usage_pct: float
    reason: str  # not_finite, negative, above_vcpus


@dataclass(frozen=True)
class Observed:
    """What one poll changed: the usage samples taken, the domains forgotten, the samples
    dropped as implausible."""

    samples: int
    forgotten: tuple[DomainInfo, ...]
    rejected: tuple[Rejected, ...] = ()
    newest_pct: Mapping[DomainRef, float] = field(default_factory=dict)  # per domain sampled


@dataclass(frozen=True, eq=False)
class Measured:
    """The running interval's mean usage of every tracked domain with a sample."""

    infos: tuple[DomainInfo, ...]
    usage_pct: np.ndarray
    # the interval's 1-s samples: their max and (population) std-dev, for the saturation guard
    usage_max_pct: np.ndarray | None = None
    usage_std_pct: np.ndarray | None = None

    @property
    def names(self) -> list[str]:
        return [info.ref.name for info in self.infos]

    @property
    def refs(self) -> list[DomainRef]:
        return [info.ref for info in self.infos]


class DomainTracker:
    def __init__(self, exclude: Collection[str] = frozenset()) -> None:
        self._exclude = frozenset(exclude)
        self._identity: dict[str, DomainInfo] = {}  # controlled name -> current instance
        self._sum: dict[str, float] = {}
        self._count: dict[str, int] = {}
        self._sq: dict[str, float] = {}  # sum of squared samples (the std-dev)
        self._max: dict[str, float] = {}
        self._rt_sum: dict[str, float] = {}
        self._rt_count: dict[str, int] = {}
        self._throttling: dict[DomainRef, Throttling] = {}  # latest read, current domains
        self._throttle_seen: dict[DomainRef, Throttling] = {}  # as of the last interval
        self.host_cpus: float | None = None  # as the last poll gave it (None: unknown)

    def controllable(self, name: str, domid: int) -> bool:
        """Domain-0, excluded domains and domains mid-migration are never controlled."""
        return (
            domid != DOM0_ID and name not in self._exclude and not name.endswith(MIGRATION_SUFFIXES)
        )

    def set_exclude(self, exclude: Collection[str]) -> tuple[DomainInfo, ...]:
        """Take a new exclude list; returns the domains no longer controlled (forgotten)."""
        self._exclude = frozenset(exclude)
        gone = [
            i for i in self._identity.values() if not self.controllable(i.ref.name, i.ref.domid)
        ]
        return tuple(self._forget(info.ref.name) for info in gone)

    def observe(self, poll: Poll) -> Observed:
        """Track the domains of one poll, then add its samples to the running interval."""
        forgotten = self._track(poll.domains)
        self.host_cpus = poll.host_cpus
        n = 0
        rejected: list[Rejected] = []
        newest: dict[DomainRef, float] = {}
        for frame in poll.frames:
            for ref, usage in frame.usage_pct:
                if self._is_current(ref):
                    reason = sample_problem(usage, self._identity[ref.name].max_vcpus)
                    if reason is not None:
                        rejected.append(Rejected(ref, usage, reason))
                        continue
                    self._sum[ref.name] = self._sum.get(ref.name, 0.0) + usage
                    self._sq[ref.name] = self._sq.get(ref.name, 0.0) + usage * usage
                    self._max[ref.name] = max(self._max.get(ref.name, usage), usage)
                    self._count[ref.name] = self._count.get(ref.name, 0) + 1
                    newest[ref] = usage
                    n += 1
            for ref, rt in frame.response_time_s:
                if self._is_current(ref) and math.isfinite(rt):
                    self._rt_sum[ref.name] = self._rt_sum.get(ref.name, 0.0) + rt
                    self._rt_count[ref.name] = self._rt_count.get(ref.name, 0) + 1
        self._throttling.update((r, t) for r, t in poll.throttling if self._is_current(r))
        return Observed(n, forgotten, tuple(rejected), newest)

    def _is_current(self, ref: DomainRef) -> bool:
        info = self._identity.get(ref.name)
        return info is not None and info.ref == ref

    def _track(self, domains: tuple[DomainInfo, ...]) -> tuple[DomainInfo, ...]:
        present = {d.ref.name: d for d in domains if self.controllable(d.ref.name, d.ref.domid)}
        forgotten = []
        for name, info in list(self._identity.items()):
            now = present.get(name)
            if now is None:
                log.info("domain %s (domid %d) vanished: state dropped", name, info.ref.domid)
                forgotten.append(self._forget(name))
            elif now.ref != info.ref:
                log.info("domain %s restarted as domid %d: filter starts over", name, now.ref.domid)
                forgotten.append(self._forget(name))
        self._identity.update(present)  # new domains, and vCPU counts that changed
        return tuple(forgotten)

    def _forget(self, name: str) -> DomainInfo:
        info = self._identity.pop(name)
        for acc in (self._sum, self._count, self._sq, self._max, self._rt_sum, self._rt_count):
            acc.pop(name, None)
        self._throttling.pop(info.ref, None)
        return info

    def info(self, name: str) -> DomainInfo:
        return self._identity[name]

    def refs(self) -> frozenset[DomainRef]:
        """The current instances, from a copy: on_exit calls this from another thread while
        the control thread may change the tracker (dict.copy is one step under the GIL)."""
        return frozenset(info.ref for info in self._identity.copy().values())

    def measured(self) -> Measured:
        names = [n for n in self._count if n in self._identity]
        count = np.array([self._count[n] for n in names], dtype=float)
        usage = np.array([self._sum[n] for n in names]) / np.maximum(count, 1.0)
        mean_sq = np.array([self._sq[n] for n in names]) / np.maximum(count, 1.0)
        std = np.sqrt(np.maximum(mean_sq - usage * usage, 0.0))  # rounding can go below 0
        std = np.where(count >= 2, std, np.nan)  # one sample has no spread: unknown
        peak = np.array([self._max[n] for n in names], dtype=float)
        return Measured(tuple(self._identity[n] for n in names), usage, peak, std)

    def response_time_s(self, name: str) -> float | None:
        """The interval's mean response time (fake backend only), None without samples."""
        if not self._rt_count.get(name):
            return None
        return self._rt_sum[name] / self._rt_count[name]

    def throttled_share(self, refs: Sequence[DomainRef]) -> np.ndarray:
        """Per domain, the share of CFS periods throttled since the last interval (NaN where
        the backend does not count throttling, or for a domain's first interval)."""
        share = np.full(len(refs), np.nan)
        now = self._throttling
        if not now and not self._throttle_seen:  # a backend without counters (Xen, fake)
            return share
        for i, ref in enumerate(refs):
            current, before = now.get(ref), self._throttle_seen.get(ref)
            if current is not None and before is not None:
                periods = current.nr_periods - before.nr_periods
                if periods > 0:
                    share[i] = (current.nr_throttled - before.nr_throttled) / periods
        self._throttle_seen = dict(now)
        return share

    def end_interval(self) -> None:
        """Start the next interval's accumulation (throttling counters are cumulative)."""
        for acc in (self._sum, self._count, self._sq, self._max, self._rt_sum, self._rt_count):
            acc.clear()
