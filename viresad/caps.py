"""From allocations to caps in force: validation, the cap writer, and on_exit.

A cap is written only when it is valid (`cap_problem`) and differs enough from the cap in
force; writes go largest rise first within half an interval, so a slow or hanging tool
defers the rest instead of stalling the loop. The writer remembers the caps in force
(read at start or written by viresad) and which domains it has capped, for on_exit.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Collection, Sequence

import numpy as np

from viresad.backends.base import Backend, BackendError, DomainInfo, DomainRef
from viresad.config import Config
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FilterParams

log = logging.getLogger(__name__)

WRITE_BUDGET = 0.5  # of an interval: the longest the writes of one control step may take


def cap_problem(cap: object, a_min: float, a_max: float, max_vcpus: int) -> str | None:
    """Why `cap` must not be written to the hypervisor, or None when it is safe.

    A Xen cap is an integer percent of one pCPU; 0 means "uncapped" and xl parses -c with
    strtol, so anything but a positive int inside [a_min, a_max] and 100 * max_vcpus is refused.
    A non-finite allocation (to_cap passes it through) is refused: the cap in force stays.
    """
    if isinstance(cap, float) and not math.isfinite(cap):
        return f"allocation {cap!r} is not finite: the cap in force stays"
    if isinstance(cap, bool) or not isinstance(cap, int):
        return f"cap {cap!r} is not an integer"
    if cap <= 0:
        return f"cap {cap} would remove the cap (0) or be ignored (negative)"
    if cap > 100 * max_vcpus:
        return f"cap {cap} exceeds 100 x {max_vcpus} vCPUs"
    if not (np.ceil(a_min) <= cap <= np.floor(a_max)):
        return f"cap {cap} outside [a_min, a_max] = [{a_min:g}, {a_max:g}]"
    return None


def to_cap(allocation_pct: float, a_min: float, a_max: float) -> int | float:
    """Round an allocation to the integer cap Xen takes, staying inside [a_min, a_max].

    A NaN or infinite allocation becomes NaN (never cast: int() would raise; NaN, unlike
    inf, survives min() with the vCPU limit), for cap_problem to refuse: only that
    domain's write is skipped."""
    if not math.isfinite(allocation_pct):
        return math.nan
    lo, hi = int(np.ceil(a_min)), int(np.floor(a_max))
    return int(min(max(round(allocation_pct), lo), hi))


class CapWriter:
    def __init__(self, backend: Backend, metrics: Metrics, errors: ErrorLog) -> None:
        self.backend = backend
        self.metrics = metrics
        self.errors = errors
        self.in_force: dict[DomainRef, int] = {}  # read at start or written by us
        self.initial: dict[DomainRef, int] = {}  # read at start: what on_exit restores
        self.written: set[DomainRef] = set()
        self.stop = threading.Event()  # set by the loop's caller; ends a long write phase

    def read_initial(self) -> None:
        try:
            self.initial = dict(self.backend.read_caps())
            self.in_force.update(self.initial)
        except BackendError as err:
            self.errors.backend_error(err)

    def reread(self) -> None:
        """Forget the caps in force and read them again (a dry run's were never written)."""
        self.in_force = {}
        try:
            self.in_force.update(self.backend.read_caps())
        except BackendError as err:  # unknown caps are written at the next interval
            self.errors.backend_error(err)

    def forget(self, ref: DomainRef) -> None:
        self.in_force.pop(ref, None)
        self.written.discard(ref)

    def cap_pct(self, ref: DomainRef) -> int:
        """The cap in force, 0 when uncapped or unknown (as exported)."""
        return self.in_force.get(ref, 0)

    def in_force_pct(self, refs: Sequence[DomainRef]) -> np.ndarray:
        """The cap in force over the interval just measured; NaN when unknown or uncapped."""
        caps = (self.in_force.get(r) for r in refs)
        return np.array([c if c else np.nan for c in caps], dtype=float)

    def apply(
        self,
        config: Config,
        infos: Sequence[DomainInfo],
        allocation_pct: np.ndarray,
        params: Sequence[FilterParams],
    ) -> bool:
        """Validate each domain's cap and write those that need it. Returns success."""
        ok = True
        pending: list[tuple[float, DomainInfo, int]] = []
        for info, alloc, p in zip(infos, allocation_pct, params, strict=True):
            cap = min(to_cap(float(alloc), p.a_min, p.a_max), 100 * info.max_vcpus)
            problem = cap_problem(cap, p.a_min, p.a_max, info.max_vcpus)
            if problem is not None:
                ok = False
                self.metrics.cap_writes.labels("refused").inc()
                self.errors.rate_limited(
                    "set_cap", "refused", f"{info.ref.name}: not written: {problem}"
                )
            elif self._needs_write(config, info, cap, p.a_min, p.a_max):
                current = self.in_force.get(info.ref)
                rise = float("inf") if current is None else cap - current
                pending.append((rise, info, cap))
        return self._write(config, pending) and ok

    def _needs_write(
        self, config: Config, info: DomainInfo, cap: int, a_min: float, a_max: float
    ) -> bool:
        """A cap is written when it changed by at least min_cap_change, or when the cap in
        force is unknown or outside the bounds (uncapped, or set by someone else)."""
        current = self.in_force.get(info.ref)
        if current == cap:
            return False
        in_bounds = current is not None and a_min <= current <= a_max
        in_bounds = in_bounds and current <= 100 * info.max_vcpus
        return not in_bounds or abs(cap - current) >= config.min_cap_change

    def _write(self, config: Config, pending: list[tuple[float, DomainInfo, int]]) -> bool:
        """Write caps, largest rise first, within a time budget of half an interval.

        What does not fit (a slow or hanging xl) is deferred: those domains keep the cap in
        force and are reconsidered next interval. After a timeout the rest of this interval's
        writes are deferred too, so a hanging tool cannot stall the loop. Returns success.
        """
        pending.sort(key=lambda item: -item[0])
        budget_end = time.monotonic() + WRITE_BUDGET * config.interval
        ok = True
        for done, (_, info, cap) in enumerate(pending):
            if self.stop.is_set() or time.monotonic() > budget_end:
                deferred = len(pending) - done
                self.metrics.cap_writes.labels("deferred").inc(deferred)
                self.errors.rate_limited(
                    "set_cap",
                    "deferred",
                    f"{deferred} cap write(s) deferred to the next interval "
                    "(time budget exhausted)",
                )
                return False
            if config.dry_run:
                self.metrics.cap_writes.labels("dry_run").inc()
                self.in_force[info.ref] = cap  # what would be in force
                continue
            try:
                self.backend.set_cap(info.ref, cap)
            except ValueError as err:  # the backend's own last-line check refused it
                ok = False
                self.metrics.cap_writes.labels("refused").inc()
                self.errors.rate_limited("set_cap", "refused", f"{info.ref.name}: {err}")
                continue
            except BackendError as err:
                ok = False
                self.metrics.cap_writes.labels("error").inc()
                self.errors.backend_error(err)
                if err.kind == "timeout":
                    budget_end = 0.0  # defer the rest: the tool is hanging
                continue
            self.metrics.cap_writes.labels("ok").inc()
            self.in_force[info.ref] = cap
            self.written.add(info.ref)
        return ok

    def on_exit(self, config: Config, current: Collection[DomainRef]) -> None:
        """Apply on_exit to the `current` domains: leave the caps, restore those read at
        start (uncapping the others viresad capped), or uncap every one viresad capped."""
        mode = config.on_exit
        if mode == "leave" or config.dry_run:
            return
        if mode == "restore":
            targets = {r: c for r, c in self.initial.items() if r in current}
            targets.update({r: 0 for r in self.written if r not in self.initial})
        else:
            targets = {r: 0 for r in self.written}
        for ref, cap in targets.items():
            if self.in_force.get(ref) == cap:
                continue
            try:
                if cap == 0:
                    self.backend.remove_cap(ref)
                else:
                    self.backend.set_cap(ref, cap)
            except (BackendError, ValueError) as err:
                log.error("on_exit %s: %s: %s", mode, ref.name, err)
