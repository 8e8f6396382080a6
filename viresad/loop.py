"""The control loop: samples in, caps out, on one timed schedule.

Every `sample_period` the backend is polled and each domain's usage samples are added up;
every `interval` (a whole number of sample periods) each domain's mean feeds the filter
bank, and the next caps are validated and written where they changed. The loop sleeps to
the next deadline, so the schedule does not drift; a late tick is logged and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from viresad.allocation import cap_problem, to_cap
from viresad.backends.base import Backend, BackendError, DomainInfo, DomainRef
from viresad.clock import Clock
from viresad.config import Config, apply_reload
from viresad.filters.bank import BankStep, DomainBank
from viresad.metrics import DomainStatus, Metrics, Snapshot
from viresad.params import ADAPTIVE

log = logging.getLogger("viresad.loop")

DOM0_ID = 0
ERROR_LOG_EVERY_S = 60.0
# xl names a domain being received `NAME--incoming` (renamed to NAME when done) and the
# sender `NAME--migratedaway`: neither is a stable identity to cap.
MIGRATION_SUFFIXES = ("--incoming", "--migratedaway")
DETAIL_DOMAINS = 4  # up to this many domains, the interval log line lists each one


class Estimator(Protocol):
    """What the loop needs from the filters: the DomainBank, or an experiment's oracle."""

    def step(
        self,
        names: Sequence[str],
        usage: np.ndarray,
        cap: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
    ) -> BankStep: ...

    def remove(self, name: str) -> None: ...


def _counters(t: object) -> tuple[int, int, float] | None:
    """A backend's throttling record (cgroup) as (periods, throttled periods, seconds)."""
    if t is None:
        return None
    return (t.nr_periods, t.nr_throttled, t.throttled_s)  # type: ignore[attr-defined]


def _filter_bank(config: Config) -> DomainBank:
    return DomainBank(config.params_for, config.groups)


class ControlLoop:
    def __init__(
        self,
        config: Config,
        backend: Backend,
        clock: Clock,
        metrics: Metrics,
        estimator: Callable[[Config], Estimator] | None = None,
    ) -> None:
        self.config = config
        self._make_estimator = estimator or _filter_bank
        self.backend = backend
        self.clock = clock
        self.metrics = metrics
        self.interval_index = 0
        self._bank = self._make_estimator(config)
        self._identity: dict[str, DomainInfo] = {}  # controlled name -> current instance
        self._sum: dict[str, float] = {}
        self._count: dict[str, int] = {}
        self._rt_sum: dict[str, float] = {}
        self._rt_count: dict[str, int] = {}
        self._cap_in_force: dict[DomainRef, int] = {}  # read at start or written by us
        self._written: set[DomainRef] = set()
        self.initial_caps: dict[DomainRef, int] = {}
        self._status: dict[str, DomainStatus] = {}
        self._throttle_seen: dict[DomainRef, tuple[int, int, float]] = {}
        self._error_logged_at: dict[tuple[str, str], float] = {}
        self._stop = threading.Event()  # set by run()'s caller; ends a long write phase
        self._started = False

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> bool:
        """Start the backend and read the caps found (for on_exit: restore). A tool that
        fails here (Xen not up yet) is counted and retried at every tick, not fatal."""
        try:
            self.backend.start()
        except BackendError as err:
            self._backend_error(err)
            return False
        self._started = True
        try:
            self.initial_caps = dict(self.backend.read_caps())
            self._cap_in_force.update(self.initial_caps)
        except BackendError as err:
            self._backend_error(err)
        return True

    def apply_config(self, new: Config) -> None:
        """Take a reloaded config. Filters restart (they re-converge within a few intervals);
        caps in force are kept."""
        leaving_dry_run = self.config.dry_run and not new.dry_run
        self.config, kept = apply_reload(self.config, new)
        for key in kept:
            log.warning("reload: %s changed; restart viresad to apply it", key)
        self._bank = self._make_estimator(self.config)
        if leaving_dry_run:  # the dry run's would-be caps were never written: read the real
            self._cap_in_force = {}
            try:
                self._cap_in_force.update(self.backend.read_caps())
            except BackendError as err:  # unknown caps are written at the next interval
                self._backend_error(err)
        for name in list(self._identity):
            if not self._controllable(name, self._identity[name].ref.domid):
                self._forget(name)

    # --- sampling ----------------------------------------------------------------------

    def _controllable(self, name: str, domid: int) -> bool:
        """Domain-0, excluded domains and domains mid-migration are never controlled."""
        return (
            domid != DOM0_ID
            and name not in self.config.exclude
            and not name.endswith(MIGRATION_SUFFIXES)
        )

    def tick(self) -> None:
        """Poll the backend once and add its samples to the running interval."""
        t0 = time.perf_counter()
        if not self._started and not self.start():
            self.metrics.subsystem("poll", False, time.perf_counter() - t0)
            return
        ok = True
        try:
            poll = self.backend.poll()
        except BackendError as err:
            self._backend_error(err)
            poll = None
            ok = False
        for err in self.backend.drain_errors():
            self._backend_error(err)
        if poll is not None:
            self._track(poll.domains)
            n = 0
            for frame in poll.frames:
                for ref, usage in frame.usage_pct:
                    if self._is_current(ref):
                        self._sum[ref.name] = self._sum.get(ref.name, 0.0) + usage
                        self._count[ref.name] = self._count.get(ref.name, 0) + 1
                        n += 1
                for ref, rt in frame.response_time_s:
                    if self._is_current(ref):
                        self._rt_sum[ref.name] = self._rt_sum.get(ref.name, 0.0) + rt
                        self._rt_count[ref.name] = self._rt_count.get(ref.name, 0) + 1
            self.metrics.samples.inc(n)
        self.metrics.subsystem("poll", ok, time.perf_counter() - t0)

    def _is_current(self, ref: DomainRef) -> bool:
        info = self._identity.get(ref.name)
        return info is not None and info.ref == ref

    def _track(self, domains: tuple[DomainInfo, ...]) -> None:
        present = {d.ref.name: d for d in domains if self._controllable(d.ref.name, d.ref.domid)}
        for name, info in list(self._identity.items()):
            now = present.get(name)
            if now is None:
                log.info("domain %s (domid %d) vanished: state dropped", name, info.ref.domid)
                self._forget(name)
            elif now.ref != info.ref:
                log.info("domain %s restarted as domid %d: filter starts over", name,
                         now.ref.domid)  # fmt: skip
                self._forget(name)
        self._identity.update(present)  # new domains, and vCPU counts that changed

    def _forget(self, name: str) -> None:
        info = self._identity.pop(name, None)
        self._bank.remove(name)
        for acc in (self._sum, self._count, self._rt_sum, self._rt_count, self._status):
            acc.pop(name, None)
        if info is not None:
            self._cap_in_force.pop(info.ref, None)
            self._written.discard(info.ref)

    # --- control -----------------------------------------------------------------------

    def control_step(self) -> Snapshot:
        t0 = time.perf_counter()
        self.interval_index += 1
        names = [n for n in self._count if n in self._identity]
        usage = np.array([self._sum[n] / self._count[n] for n in names])
        throttling = self.backend.throttling() if hasattr(self.backend, "throttling") else {}
        step = None
        if names:
            refs = [self._identity[n].ref for n in names]
            step = self._bank.step(names, usage, self._caps_pct(refs),
                                   self._throttled_share(refs, throttling))  # fmt: skip
        caps_ok = True
        if step is not None:
            pending: list[tuple[float, DomainInfo, int]] = []
            filters: list[str] = []
            for i, name in enumerate(step.names):
                info = self._identity[name]
                params = self.config.effective_params(name)
                filters.append(params.filter)
                cap = min(
                    to_cap(float(step.allocation[i]), params.a_min, params.a_max),
                    100 * info.max_vcpus,
                )
                problem = cap_problem(cap, params.a_min, params.a_max, info.max_vcpus)
                if problem is not None:
                    caps_ok = False
                    self.metrics.cap_writes.labels("refused").inc()
                    self._rate_limited("set_cap", "refused", f"{name}: not written: {problem}")
                elif self._needs_write(info, cap, params.a_min, params.a_max):
                    current = self._cap_in_force.get(info.ref)
                    rise = float("inf") if current is None else cap - current
                    pending.append((rise, info, cap))
            caps_ok &= self._write_caps(pending)
            for i, name in enumerate(step.names):
                info = self._identity[name]
                rt = None
                if self._rt_count.get(name):
                    rt = self._rt_sum[name] / self._rt_count[name]
                self._status[name] = DomainStatus(
                    name=name, domid=info.ref.domid,
                    filter=filters[i],
                    usage_pct=float(step.usage[i]), prediction_pct=float(step.prediction[i]),
                    cap_pct=self._cap_in_force.get(info.ref, 0), gain=float(step.gain[i]),
                    response_time_s=rt, throttling=_counters(throttling.get(info.ref)),
                    c=float(step.c[i]),
                    saturated=bool(step.saturated[i]) if filters[i] == ADAPTIVE else None,
                )  # fmt: skip
        self._clear_interval()
        snapshot = Snapshot(
            self.interval_index, self.clock.now(),
            tuple(self._status[n] for n in sorted(self._status)),
            stepped=0 if step is None else len(step.names),
        )  # fmt: skip
        self.metrics.publish(snapshot)
        duration = time.perf_counter() - t0
        self.metrics.intervals.inc()
        self.metrics.step_duration.observe(duration)
        self.metrics.subsystem("control", True, duration)
        self.metrics.subsystem("caps", caps_ok, duration)
        self.metrics.last_control.set(time.time())
        self._log_interval(snapshot, len(names), duration)
        return snapshot

    def _caps_pct(self, refs: Sequence[DomainRef]) -> np.ndarray:
        """The cap in force over the interval just measured; NaN when unknown or uncapped."""
        caps = (self._cap_in_force.get(r) for r in refs)
        return np.array([c if c else np.nan for c in caps], dtype=float)

    def _throttled_share(self, refs: Sequence[DomainRef], now: dict) -> np.ndarray:
        """Per domain, the share of CFS periods throttled since the last interval (NaN where
        the backend does not count throttling, or for a domain's first interval)."""
        share = np.full(len(refs), np.nan)
        if not now and not self._throttle_seen:  # a backend without counters (Xen, fake)
            return share
        for i, ref in enumerate(refs):
            current, before = _counters(now.get(ref)), self._throttle_seen.get(ref)
            if current is not None and before is not None and current[0] > before[0]:
                share[i] = (current[1] - before[1]) / (current[0] - before[0])
        self._throttle_seen = {r: c for r, t in now.items() if (c := _counters(t)) is not None}
        return share

    def _clear_interval(self) -> None:
        for acc in (self._sum, self._count, self._rt_sum, self._rt_count):
            acc.clear()

    def _needs_write(self, info: DomainInfo, cap: int, a_min: float, a_max: float) -> bool:
        """A cap is written when it changed by at least min_cap_change, or when the cap in
        force is unknown or outside the bounds (uncapped, or set by someone else)."""
        current = self._cap_in_force.get(info.ref)
        if current == cap:
            return False
        in_bounds = current is not None and a_min <= current <= a_max
        in_bounds = in_bounds and current <= 100 * info.max_vcpus
        return not in_bounds or abs(cap - current) >= self.config.min_cap_change

    def _write_caps(self, pending: list[tuple[float, DomainInfo, int]]) -> bool:
        """Write caps, largest rise first, within a time budget of half an interval.

        What does not fit (a slow or hanging xl) is deferred: those domains keep the cap in
        force and are reconsidered next interval. After a timeout the rest of this interval's
        writes are deferred too, so a hanging tool cannot stall the loop. Returns success.
        """
        pending.sort(key=lambda item: -item[0])
        budget_end = time.monotonic() + 0.5 * self.config.interval
        ok = True
        for done, (_, info, cap) in enumerate(pending):
            if self._stop.is_set() or time.monotonic() > budget_end:
                deferred = len(pending) - done
                self.metrics.cap_writes.labels("deferred").inc(deferred)
                self._rate_limited("set_cap", "deferred", f"{deferred} cap write(s) deferred "
                                   "to the next interval (time budget exhausted)")  # fmt: skip
                return False
            if self.config.dry_run:
                self.metrics.cap_writes.labels("dry_run").inc()
                self._cap_in_force[info.ref] = cap  # what would be in force
                continue
            try:
                self.backend.set_cap(info.ref, cap)
            except ValueError as err:  # the backend's own last-line check refused it
                ok = False
                self.metrics.cap_writes.labels("refused").inc()
                self._rate_limited("set_cap", "refused", f"{info.ref.name}: {err}")
                continue
            except BackendError as err:
                ok = False
                self.metrics.cap_writes.labels("error").inc()
                self._backend_error(err)
                if err.kind == "timeout":
                    budget_end = 0.0  # defer the rest: the tool is hanging
                continue
            self.metrics.cap_writes.labels("ok").inc()
            self._cap_in_force[info.ref] = cap
            self._written.add(info.ref)
        return ok

    # --- timed loop --------------------------------------------------------------------

    def run(
        self,
        stop: threading.Event,
        on_interval: Callable[[Snapshot], None] | None = None,
        max_intervals: int | None = None,
    ) -> None:
        self._stop = stop
        period = self.config.sample_period
        per_interval = self.config.samples_per_interval
        deadline = self.clock.now()
        ticks = 0
        while not stop.is_set():
            deadline += period
            self.clock.sleep_until(deadline, stop)
            if stop.is_set():
                break
            try:
                self.tick()
                ticks += 1
                if ticks % per_interval == 0:
                    snapshot = self.control_step()
                    if on_interval is not None:
                        on_interval(snapshot)
                    if max_intervals is not None and self.interval_index >= max_intervals:
                        break
            except Exception as exc:  # a bug must not take every guest's caps down with it
                self.metrics.backend_errors.labels("loop", "internal").inc()
                if self._rate_limited("loop", "internal", f"internal error: {exc!r}"):
                    log.exception("internal error in the control loop (continuing)")
                self._clear_interval()
            late = self.clock.now() - deadline
            if late > period:
                missed = int(late // period)
                self.metrics.late_ticks.inc(missed)
                log.warning("loop ran %.2f s late: %d sampling deadline(s) missed", late, missed)
                deadline += missed * period
                ticks += missed

    # --- exit ----------------------------------------------------------------------------

    def on_exit(self) -> None:
        """Apply on_exit: leave the caps, restore those read at start, or uncap."""
        mode = self.config.on_exit
        if mode == "leave" or self.config.dry_run:
            return
        current = {info.ref for info in self._identity.values()}
        if mode == "restore":
            targets = {r: c for r, c in self.initial_caps.items() if r in current}
            targets.update({r: 0 for r in self._written if r not in self.initial_caps})
        else:
            targets = {r: 0 for r in self._written}
        for ref, cap in targets.items():
            if self._cap_in_force.get(ref) == cap:
                continue
            try:
                if cap == 0:
                    self.backend.remove_cap(ref)
                else:
                    self.backend.set_cap(ref, cap)
            except (BackendError, ValueError) as err:
                log.error("on_exit %s: %s: %s", mode, ref.name, err)

    # --- reporting -----------------------------------------------------------------------

    def _backend_error(self, err: BackendError) -> None:
        self.metrics.backend_errors.labels(err.operation, err.kind).inc()
        self._rate_limited(err.operation, err.kind, str(err))

    def _rate_limited(self, operation: str, kind: str, message: str) -> bool:
        """Log once per operation and kind per minute; True when this one was logged."""
        now = time.monotonic()
        key = (operation, kind)
        last = self._error_logged_at.get(key)
        if last is None or now - last >= ERROR_LOG_EVERY_S:
            self._error_logged_at[key] = now
            log.error("%s", message)
            return True
        return False

    def _log_interval(self, snap: Snapshot, stepped: int, duration_s: float) -> None:
        if not log.isEnabledFor(logging.INFO):
            return
        if len(snap.domains) <= DETAIL_DOMAINS:
            parts = []
            for d in snap.domains:
                rt = f" mRT {d.response_time_s:.2f}s" if d.response_time_s is not None else ""
                parts.append(f"{d.name} usage {d.usage_pct:5.1f}% pred {d.prediction_pct:5.1f}% "
                             f"cap {d.cap_pct:3d}{rt}")  # fmt: skip
            body = " | ".join(parts) or "no domains with samples"
        else:
            mean = np.mean([d.usage_pct for d in snap.domains])
            body = (f"{len(snap.domains)} domains, {stepped} stepped, "
                    f"mean usage {mean:.1f}%, step {duration_s * 1e3:.1f} ms")  # fmt: skip
        dry = " [dry run]" if self.config.dry_run else ""
        log.info("interval %d%s: %s", snap.interval, dry, body)
