"""The control loop: samples in, caps out, on one timed schedule.

Every `sample_period` the backend is polled and each domain's usage samples are added up
(domains.py); every `interval` (a whole number of sample periods) each domain's mean feeds
the filter bank, and the next caps are validated and written where they changed (caps.py).
The loop sleeps to the next deadline, so the schedule does not drift; a late tick is logged
and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence

from viresad.backends.base import Backend, BackendError, DomainInfo, DomainRef
from viresad.caps import CapWriter, ExitResult
from viresad.clock import Clock, sample_deadlines
from viresad.config import Config, apply_reload
from viresad.domains import DomainTracker
from viresad.filters.bank import DomainBank, Estimator
from viresad.metrics import (
    DomainStatus,
    ErrorLog,
    Metrics,
    Snapshot,
    describe_interval,
    domain_statuses,
)
from viresad.reflex import Reflex, in_use
from viresad.state import StateStore

log = logging.getLogger(__name__)

REFLEX_BUDGET = 0.5  # of a sample period: the longest the reflex's writes after a poll may take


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
        state: StateStore | None = None,
    ) -> None:
        self.config = config
        self._make_estimator = estimator or _filter_bank
        self.backend = backend
        self.clock = clock
        self.metrics = metrics
        self.interval_index = 0
        self._bank = self._make_estimator(config)
        self._errors = ErrorLog(metrics)
        self._domains = DomainTracker(config.exclude)
        self._caps = CapWriter(backend, metrics, self._errors, state)
        self._reflex = Reflex()  # the guard's raises within the interval (reflex.py)
        self._reflex_on = in_use(config)  # off by default: nothing per poll
        self._status: dict[str, DomainStatus] = {}  # last known values per controlled domain
        self._started = False
        metrics.interval.set(config.interval)  # a restart-only key: set once

    def start(self) -> bool:
        """Start the backend and read the caps found (for on_exit: restore). A tool that
        fails here (Xen not up yet) is counted and retried at every tick, not fatal."""
        try:
            self.backend.start()
        except BackendError as err:
            self._errors.backend_error(err)
            return False
        self._started = True
        self._caps.read_initial()
        return True

    def apply_config(self, new: Config) -> None:
        """Take a reloaded config. Filters restart (they re-converge within a few intervals);
        caps in force are kept."""
        leaving_dry_run = self.config.dry_run and not new.dry_run
        self.config, kept = apply_reload(self.config, new)
        for key in kept:
            log.warning("reload: %s changed; restart viresad to apply it", key)
        self._bank = self._make_estimator(self.config)
        self._reflex_on = in_use(self.config)
        if leaving_dry_run:  # the dry run's would-be caps were never written: read the real
            self._caps.reread()
        self._forget(self._domains.set_exclude(self.config.exclude))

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
            self._errors.backend_error(err)
            poll = None
            ok = False
        for err in self.backend.drain_errors():
            self._errors.backend_error(err)
        if poll is not None:
            observed = self._domains.observe(poll)
            self._forget(observed.forgotten)
            self.metrics.samples.inc(observed.samples)
            for bad in observed.rejected:  # that domain's sample only; the others count
                self.metrics.samples_rejected.labels(bad.reason).inc()
                self._errors.rate_limited(
                    "sample",
                    "rejected",
                    f"{bad.ref.name}: usage sample {bad.usage_pct!r} % dropped ({bad.reason})",
                )
        self.metrics.subsystem("poll", ok, time.perf_counter() - t0)
        if self._reflex_on and poll is not None and observed.newest_pct:
            try:
                self._raise_pinned(observed.newest_pct)
            except Exception as exc:  # an extra: a fault in it must not cost the samples taken
                self.metrics.backend_errors.labels("loop", "internal").inc()
                if self._errors.rate_limited("reflex", "internal", f"reflex: {exc!r}"):
                    log.exception("internal error in the reflex (the interval goes on)")

    def _raise_pinned(self, newest_pct: Mapping[DomainRef, float]) -> None:
        """The guard's reflex after a poll: caps of domains pinned at them rise now."""
        written: set[DomainRef] | None = None

        def cap_written(ref: DomainRef) -> int:  # the state file is read once, when needed
            nonlocal written
            if written is None:
                written = self._caps.written
            return self._caps.cap_pct(ref) if ref in written else 0

        raises = self._reflex.raises(
            newest_pct,
            cap_written,
            self.config.effective_params,
            lambda name: getattr(self._status.get(name), "pinned_ratio", None),
        )
        if raises:
            names = [r.ref.name for r in raises]
            self._caps.raise_now(
                self.config,
                [self._domains.info(n) for n in names],
                [r.allocation_pct for r in raises],
                [self.config.effective_params(n) for n in names],
                REFLEX_BUDGET * self.config.sample_period,
            )

    def _forget(self, infos: Sequence[DomainInfo]) -> None:
        for info in infos:
            self._bank.remove(info.ref.name)
            self._status.pop(info.ref.name, None)
            self._caps.forget(info.ref)
            self._reflex.forget(info.ref)

    def control_step(self) -> Snapshot:
        """End the interval: step the filters, write the caps, publish and log the status."""
        t0 = time.perf_counter()
        self.interval_index += 1
        measured = self._domains.measured()
        caps_ok = True
        stepped = 0
        if measured.infos:
            refs = measured.refs
            self._caps.verify(self.config)  # caps in force read back: re-write what differs
            cap = self._caps.in_force_pct(refs)
            step = self._bank.step(
                measured.names,
                measured.usage_pct,
                cap,
                self._domains.throttled_share(refs),
                usage_std=measured.usage_std_pct,
            )
            infos = [self._domains.info(n) for n in step.names]
            params = [self.config.effective_params(n) for n in step.names]
            caps_ok = self._caps.apply(self.config, infos, step.allocation, params)
            statuses = domain_statuses(
                step,
                infos,
                params,
                lambda info: self._caps.cap_pct(info.ref),
                self._domains.response_time_s,
            )
            self._status.update((d.name, d) for d in statuses)
            stepped = len(step.names)
        self._domains.end_interval()
        status = tuple(self._status[n] for n in sorted(self._status))
        snapshot = Snapshot(
            self.interval_index,
            self.clock.now(),
            status,
            stepped=stepped,
            host_cpus=self._domains.host_cpus,
        )
        self.metrics.publish(snapshot)
        duration = time.perf_counter() - t0
        self.metrics.intervals.inc()
        self.metrics.step_duration.observe(duration)
        self.metrics.subsystem("control", True, duration)
        self.metrics.subsystem("caps", caps_ok, duration)
        self.metrics.last_control.set(time.time())
        if log.isEnabledFor(logging.INFO):
            dry = " [dry run]" if self.config.dry_run else ""
            summary = describe_interval(snapshot, len(measured.infos), duration)
            log.info("interval %d%s: %s", snapshot.interval, dry, summary)
        return snapshot

    def run(
        self,
        stop: threading.Event,
        on_interval: Callable[[Snapshot], None] | None = None,
        max_intervals: int | None = None,
    ) -> None:
        self._caps.stop = stop
        schedule = sample_deadlines(
            self.clock,
            self.config.sample_period,
            self.config.samples_per_interval,
            stop,
            self._late,
        )
        for ends_interval in schedule:
            try:
                self.tick()
                if ends_interval:
                    snapshot = self.control_step()
                    if on_interval is not None:
                        on_interval(snapshot)
                    if max_intervals is not None and self.interval_index >= max_intervals:
                        break
            except Exception as exc:  # a bug must not take every guest's caps down with it
                self.metrics.backend_errors.labels("loop", "internal").inc()
                if self._errors.rate_limited("loop", "internal", f"internal error: {exc!r}"):
                    log.exception("internal error in the control loop (continuing)")
                self._domains.end_interval()

    def _late(self, late_s: float, missed: int) -> None:
        self.metrics.late_ticks.inc(missed)
        log.warning("loop ran %.2f s late: %d sampling deadline(s) missed", late_s, missed)

    @property
    def keeps_state(self) -> bool:
        """Whether the caps found before viresad's writes are kept in a state file (else in
        memory only, lost with the process)."""
        return self._caps.state.path is not None

    def on_exit(self, deadline: float | None = None) -> ExitResult | None:
        """Apply on_exit until `deadline`: leave the caps, restore those found before
        viresad first wrote them (the state file), or uncap. Called from the main thread
        while the control thread may still run: it works on a snapshot of the domains."""
        return self._caps.on_exit(self.config, self._domains.refs(), deadline)
