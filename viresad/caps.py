"""From allocations to caps in force: validation, the cap writer, the read-back, and on_exit.

A cap is written only when it is valid (`cap_problem`) and differs enough from the cap in
force; writes go largest rise first within half an interval, so a slow or hanging tool
defers the rest instead of stalling the loop. Before viresad first writes a domain's cap, the
cap it found is saved in the state file (state.py), so on_exit (and `viresad restore`) give
back the operator's caps even after a crash. Every interval the caps in force are read back
(`verify`): a cap that is not what viresad wrote is counted and written again, or, with
`respect_manual_caps`, left to whoever changed it. on_exit writes in parallel within a
deadline; what does not fit stays in the state file.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Collection, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from viresad.backends.base import Backend, BackendError, DomainInfo, DomainRef
from viresad.config import Config
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FilterParams
from viresad.state import Entry, StateStore, in_memory

log = logging.getLogger(__name__)

WRITE_BUDGET = 0.5  # of an interval: the longest the writes of one control step may take
# The read-back (one `xl sched-credit` + `xl sched-credit2` listing) runs at the first control
# step at least this long after the previous one: every interval at the default 5 s, every
# few intervals when they are shorter, so it costs at most 2 xl calls per 5 s.
READBACK_EVERY_S = 5.0
ABSENT_READS = 3  # read-backs in a row without a domain before its state entry goes
EXIT_WORKERS = 4  # parallel cap writes at exit: xl calls wait on Xen, not on our CPU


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


@dataclass(frozen=True)
class ExitResult:
    """What on_exit (or `viresad restore`/`uncap`) did: every target is in one of these."""

    mode: str
    done: tuple[DomainRef, ...] = ()
    failed: Mapping[DomainRef, str] = field(default_factory=dict)  # ref -> why
    left: tuple[DomainRef, ...] = ()  # not finished within the deadline (still in the state)

    @property
    def complete(self) -> bool:
        return not self.failed and not self.left


def run_bounded(
    jobs: Mapping[Hashable, Callable[[], object]], workers: int, deadline: float | None
) -> dict[Hashable, BaseException | None]:
    """Run `jobs` on up to `workers` daemon threads until all finished or time.monotonic()
    reaches `deadline` (None: no deadline). Returns, per finished job, None or its exception;
    the jobs missing were not finished (a hanging tool is abandoned, never waited for:
    daemon threads do not hold the process at exit)."""
    todo: queue.SimpleQueue[Hashable] = queue.SimpleQueue()
    for key in jobs:
        todo.put(key)
    results: dict[Hashable, BaseException | None] = {}
    cond = threading.Condition()

    def work() -> None:
        while True:
            if deadline is not None and time.monotonic() >= deadline:
                return
            try:
                key = todo.get_nowait()
            except queue.Empty:
                return
            try:
                jobs[key]()
                outcome: BaseException | None = None
            except Exception as exc:  # reported per job by the caller
                outcome = exc
            with cond:
                results[key] = outcome
                cond.notify_all()

    for i in range(max(1, min(workers, len(jobs)))):
        threading.Thread(target=work, name=f"viresad-exit-{i}", daemon=True).start()
    with cond:
        while len(results) < len(jobs):
            wait_s = None if deadline is None else deadline - time.monotonic()
            if wait_s is not None and wait_s <= 0:
                break
            cond.wait(wait_s)
        return dict(results)


def split_absent(
    refs: Iterable[DomainRef], present: Collection[DomainRef]
) -> tuple[list[DomainRef], list[DomainRef]]:
    """Of the `refs` not `present`: the instances surely gone (their name now has another
    domid, or their domid another name: rebooted, re-created) and those simply not listed
    (perhaps a row skipped as malformed: an original must not be lost on one listing)."""
    names = {r.name for r in present}
    domids = {r.domid for r in present}
    gone, unlisted = [], []
    for ref in refs:
        if ref in present:
            continue
        (gone if ref.name in names or ref.domid in domids else unlisted).append(ref)
    return gone, unlisted


class CapWriter:
    def __init__(
        self,
        backend: Backend,
        metrics: Metrics,
        errors: ErrorLog,
        state: StateStore | None = None,
    ) -> None:
        self.backend = backend
        self.metrics = metrics
        self.errors = errors
        # What viresad found before its first write of each domain: on_exit restores it.
        self.state = state if state is not None else in_memory(backend.name)
        self.in_force: dict[DomainRef, int] = {}  # read (at start, every interval) or written
        # The caps in force before viresad's writes since the last read-back: a read-back
        # finding one of them means a write did not apply; any other cap is someone else's.
        self._before_writes: dict[DomainRef, set[int]] = {}
        self.hands_off: set[str] = set()  # respect_manual_caps: someone else's cap wins
        self.stop = threading.Event()  # set by the loop's caller; ends a long write phase
        self._lock = threading.Lock()  # _closing and _inflight, between the loop and on_exit
        self._idle = threading.Condition(self._lock)  # notified when a write leaves _inflight
        self._closing = False
        self._inflight: set[DomainRef] = set()
        self.readback_every_s = READBACK_EVERY_S
        self._read_back_at = -math.inf  # time.monotonic() of the last read-back
        self._absent: dict[DomainRef, int] = {}  # state entries not listed, read-backs in a row
        self._deferred: dict[DomainRef, int] = {}  # pending writes, control steps deferred in a row

    @property
    def written(self) -> set[DomainRef]:
        """The domains viresad may have written (their found cap is in the state)."""
        return {r for r, e in self.state.entries().items() if e.written}

    def read_initial(self) -> None:
        """Read the caps in force; the state's entries of instances that are gone go."""
        try:
            caps = self.backend.read_caps()
        except BackendError as err:
            self.errors.backend_error(err)
            return
        self.in_force.update(caps)
        self._prune(caps)

    def _prune(self, present: Mapping[DomainRef, int]) -> None:
        """Drop the entries of instances that are gone: at once when their name now has
        another domid or their domid another name (rebooted, re-created); when simply not
        listed, after ABSENT_READS read-backs in a row (a listing row skipped as malformed
        must not lose an original)."""
        entries = self.state.entries()
        gone, unlisted = split_absent(entries, present)
        for ref in entries.keys() & present.keys():
            self._absent.pop(ref, None)
        for ref in unlisted:
            self._absent[ref] = self._absent.get(ref, 0) + 1
            if self._absent[ref] >= ABSENT_READS:
                gone.append(ref)
        if gone:
            for ref in gone:
                self._absent.pop(ref, None)
            self.state.drop(gone)
            shown = ", ".join(f"{r.name} (domid {r.domid})" for r in gone[:10])
            log.info("state: %d domain instance(s) gone, entries dropped: %s", len(gone), shown)
            self.state.save()

    def reread(self) -> None:
        """Forget the caps in force and read them again (a dry run's were never written)."""
        self.in_force = {}
        self._before_writes.clear()
        try:
            self.in_force.update(self.backend.read_caps())
        except BackendError as err:  # unknown caps are written at the next interval
            self.errors.backend_error(err)

    def forget(self, ref: DomainRef) -> None:
        """A domain no longer controlled (gone, rebooted, excluded). Its state entry stays
        until a read-back shows the instance gone: an excluded domain's cap is still ours."""
        self.in_force.pop(ref, None)
        self._before_writes.pop(ref, None)

    def verify(self, config: Config) -> None:
        """Read the caps in force back (every READBACK_EVERY_S at most) and compare them
        with what viresad wrote.

        A difference on a domain viresad wrote is counted (viresad_cap_mismatches_total) and
        logged at most once a minute; the cap read becomes the one in force, so `apply`
        writes viresad's again. A cap read that was in force before one of viresad's writes
        since the last read-back means that write did not apply (xl said yes, the cap did
        not move): it is always written again. Any other cap is someone else's: with
        respect_manual_caps that domain is left alone until restart, the cap they set
        becoming its original. (Caps that move every interval are still told apart: the
        comparison is with the caps before the writes.)
        """
        now = time.monotonic()
        # Control steps sit on the interval's grid with some jitter: half an interval of
        # tolerance, or a 5 s period at a 5 s interval would skip every other read-back.
        due_s = self.readback_every_s - 0.5 * config.interval
        if config.dry_run or now - self._read_back_at < due_s:
            return
        self._read_back_at = now
        try:
            actual = self.backend.read_caps()
        except BackendError as err:
            self.errors.backend_error(err)
            return
        if self._closing:  # read before on_exit's writes: it must not touch the state now
            return
        self._prune(actual)
        entries = self.state.entries()
        mismatched = []
        for ref, cap in actual.items():
            believed = self.in_force.get(ref)
            before = self._before_writes.pop(ref, set())
            self.in_force[ref] = cap
            entry = entries.get(ref)
            if entry is None or not entry.written or believed is None:
                continue  # not viresad's cap (or not known): nothing to compare
            if believed == cap:
                continue
            self.metrics.cap_mismatches.inc()
            mismatched.append(f"{ref.name} (domid {ref.domid}) {cap}, viresad wrote {believed}")
            if config.respect_manual_caps and cap not in before:
                self.hands_off.add(ref.name)
                self.state.mark_unwritten(ref, cap)
                log.warning(
                    "%s: cap changed to %d by someone else (respect_manual_caps): left alone "
                    "until viresad restarts; on_exit keeps that cap",
                    ref.name,
                    cap,
                )
        if mismatched:
            self.errors.rate_limited(
                "read_back",
                "mismatch",
                f"caps in force differ from viresad's writes: {'; '.join(mismatched[:10])}"
                + (f" (and {len(mismatched) - 10} more)" if len(mismatched) > 10 else ""),
            )
            self.state.save()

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
        return self._apply(config, infos, allocation_pct, params, rises_only=False)

    def raise_now(
        self,
        config: Config,
        infos: Sequence[DomainInfo],
        allocation_pct: Sequence[float],
        params: Sequence[FilterParams],
        budget_s: float,
    ) -> bool:
        """Within the interval (the guard's reflex, reflex.py): write the caps that rise over
        a known cap in force, validated as apply's, within budget_s. What does not fit is
        dropped, not deferred: the interval's end decides the caps again. Returns success."""
        budget_end = time.monotonic() + budget_s
        return self._apply(config, infos, allocation_pct, params, rises_only=True, until=budget_end)

    def _apply(
        self,
        config: Config,
        infos: Sequence[DomainInfo],
        allocation_pct: Sequence[float] | np.ndarray,
        params: Sequence[FilterParams],
        *,
        rises_only: bool,
        until: float | None = None,
    ) -> bool:
        ok = True
        pending: list[tuple[float, DomainInfo, int]] = []
        for info, alloc, p in zip(infos, allocation_pct, params, strict=True):
            current = self.in_force.get(info.ref)
            if info.ref.name in self.hands_off or (rises_only and not current):
                continue
            cap = min(to_cap(float(alloc), p.a_min, p.a_max), 100 * info.max_vcpus)
            problem = cap_problem(cap, p.a_min, p.a_max, info.max_vcpus)
            if problem is not None:
                ok = False
                self.metrics.cap_writes.labels("refused").inc()
                self.errors.rate_limited(
                    "set_cap", "refused", f"{info.ref.name}: not written: {problem}"
                )
            elif rises_only and current is not None and cap <= current:
                continue  # the reflex never lowers a cap: the interval's end does
            elif self._needs_write(config, info, cap, p.a_min, p.a_max):
                rise = float("inf") if current is None else cap - current
                pending.append((rise, info, cap))
        if rises_only and not pending:
            return ok
        return self._write(config, pending, until, defer=not rises_only) and ok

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

    def _known_first(
        self, pending: list[tuple[float, DomainInfo, int]]
    ) -> list[tuple[float, DomainInfo, int]]:
        """Only domains whose original cap is known (in the state, or the cap in force read)
        are written: a domain that appeared since the last read-back has its cap read now;
        one still unknown (the read failed, or did not list it) is deferred, never written
        with an unknown original (restore would uncap a domain that had a cap)."""
        entries = self.state.entries()
        unknown = {i.ref for _, i, _ in pending if i.ref not in self.in_force}
        unknown -= entries.keys()
        if not unknown:
            return pending
        try:
            caps = self.backend.read_caps()
        except BackendError as err:
            self.errors.backend_error(err)
            caps = {}
        for ref in unknown & caps.keys():
            self.in_force[ref] = caps[ref]
        still = unknown - caps.keys()
        if still:
            self.metrics.cap_writes.labels("deferred").inc(len(still))
            shown = ", ".join(sorted(r.name for r in still)[:10])
            self.errors.rate_limited(
                "set_cap",
                "unknown",
                f"{len(still)} cap write(s) deferred: the cap in force is not known yet "
                f"(restore could not give it back): {shown}",
            )
        return [item for item in pending if item[1].ref not in still]

    def _remember_originals(self, refs: Sequence[DomainRef]) -> bool:
        """Before the first write of each domain, save the cap found (write-ahead: a crash
        during the write still leaves the original on disk). An entry from an earlier
        instance keeps its original: those are the operator's caps, not viresad's.

        The entries are made under the lock on_exit takes, and none once it began: they are
        either visible to on_exit or never made (a stop racing this step must not record
        viresad's own cap, read before on_exit restored the original). False when closing.
        """
        with self._lock:
            if self._closing:
                return False
            entries = self.state.entries()
            new = []
            for ref in refs:
                entry = entries.get(ref)
                if entry is None:
                    new.append(Entry(ref.name, ref.domid, self.in_force.get(ref), True))
                elif not entry.written:  # left to someone else before: theirs is the original
                    original = self.in_force.get(ref, entry.original_pct)
                    new.append(Entry(ref.name, ref.domid, original, True))
            self.state.put(new)
        if new and not self.state.save():
            self.errors.rate_limited(
                "state", "write", "state file not saved: a crash now loses original caps"
            )
        return True

    def _write(
        self,
        config: Config,
        pending: list[tuple[float, DomainInfo, int]],
        budget_end: float | None = None,
        defer: bool = True,
    ) -> bool:
        """Write caps, the longest deferred first, then rises before falls, each the largest
        first, within a time budget (`budget_end`, time.monotonic(); default half an interval).

        What does not fit (a slow or hanging xl) is deferred: those domains keep the cap in
        force and are reconsidered next interval, ahead of the others, so that each write lands
        within as many intervals as there are writes (by rise alone, a fall waited behind new
        rises for good: a cap of 90 held for four intervals while 48 was due, on an emulated
        Dom0 where one xl write took 3-5 s). After a timeout the rest of this interval's writes
        are deferred too, so a hanging tool cannot stall the loop. Returns success.
        """
        waited: dict[DomainRef, int] = {}
        if defer:  # raise_now's writes leave the control step's deferrals as they are
            waited, self._deferred = self._deferred, {}
        pending.sort(key=lambda item: (-waited.get(item[1].ref, 0), item[0] <= 0, -abs(item[0])))
        if budget_end is None:
            budget_end = time.monotonic() + WRITE_BUDGET * config.interval
        ok = True
        if not config.dry_run:
            known = self._known_first(pending)
            ok, pending = len(known) == len(pending), known
        if not config.dry_run and not self._remember_originals([i.ref for _, i, _ in pending]):
            return False  # on_exit began: no control write, no new entry
        for done, (_, info, cap) in enumerate(pending):
            with self._lock:
                closing = self._closing
                if not closing and not config.dry_run:
                    self._inflight.add(info.ref)
            if closing or self.stop.is_set() or time.monotonic() > budget_end:
                deferred = len(pending) - done
                if defer:
                    for _, later, _ in pending[done:]:
                        self._deferred[later.ref] = waited.get(later.ref, 0) + 1
                self.metrics.cap_writes.labels("deferred").inc(deferred)
                what = "deferred to the next interval" if defer else "of the reflex dropped"
                self.errors.rate_limited(
                    "set_cap", "deferred", f"{deferred} cap write(s) {what} (time budget exhausted)"
                )
                with self._lock:
                    self._inflight.discard(info.ref)
                    self._idle.notify_all()
                return False
            if config.dry_run:
                self.metrics.cap_writes.labels("dry_run").inc()
                self.in_force[info.ref] = cap  # what would be in force
                continue
            previous = self.in_force.get(info.ref)
            if previous is not None:
                self._before_writes.setdefault(info.ref, set()).add(previous)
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
                    self.in_force.pop(info.ref, None)  # it may have been written: read it back
                    budget_end = 0.0  # defer the rest: the tool is hanging
                continue
            finally:
                with self._lock:
                    self._inflight.discard(info.ref)
                    self._idle.notify_all()
            self.metrics.cap_writes.labels("ok").inc()
            self.in_force[info.ref] = cap
        return ok

    def on_exit(
        self,
        config: Config,
        current: Collection[DomainRef],
        deadline: float | None = None,
        workers: int = EXIT_WORKERS,
    ) -> ExitResult | None:
        """Apply on_exit to the `current` domains: leave the caps, restore the ones found
        before viresad's first write (uncapping those found uncapped or unknown), or uncap
        every one viresad wrote. Writes run in parallel until `deadline` (time.monotonic());
        what is done leaves the state file, what is not stays for the next start or
        `viresad restore`. No control write starts after this is called."""
        with self._lock:
            self._closing = True  # no control write starts from now on
            busy = set(self._inflight)
        mode = config.on_exit
        if mode == "leave" or config.dry_run:
            return None
        entries = {r: e for r, e in self.state.entries().items() if r in current}
        busy &= set(entries)
        targets = exit_targets(mode, [e for r, e in entries.items() if r not in busy])
        first = apply_targets(self.backend, mode, targets, deadline, workers, self.in_force)
        # A control write still running (a slow xl) is not raced: it is waited for, then its
        # domain is given back like the others (left alone, it would keep viresad's cap).
        with self._lock:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            self._idle.wait_for(lambda: not (self._inflight & busy), timeout)
            still = busy & self._inflight
        for ref in sorted(still):
            log.warning(
                "on_exit %s: %s: a cap write is still running, left in the state", mode, ref.name
            )
        late = exit_targets(mode, [entries[r] for r in sorted(busy - still)])
        then = apply_targets(self.backend, mode, late, deadline, workers, self.in_force)
        result = ExitResult(
            mode,
            (*first.done, *then.done),
            {**first.failed, **then.failed},
            (*first.left, *then.left, *sorted(still)),
        )
        # Done, and the domains viresad does not hold a cap of: nothing left to give back.
        self.state.drop((*result.done, *(r for r, e in entries.items() if not e.written)))
        self.state.save()
        return result


def exit_targets(mode: str, entries: Collection[Entry]) -> dict[DomainRef, int]:
    """The cap each domain is given by on_exit `mode` (restore or uncap); 0 = no cap."""
    if mode == "restore":
        return {e.ref: e.original_pct or 0 for e in entries if e.written}
    return {e.ref: 0 for e in entries if e.written}


def apply_targets(
    backend: Backend,
    mode: str,
    targets: Mapping[DomainRef, int],
    deadline: float | None,
    workers: int = EXIT_WORKERS,
    in_force: Mapping[DomainRef, int] | None = None,
    label: str = "on_exit",
) -> ExitResult:
    """Write `targets` in parallel until `deadline`; each one's outcome, logged per domain."""
    t0 = time.monotonic()
    already = [r for r, cap in targets.items() if in_force is not None and in_force.get(r) == cap]
    todo = {r: cap for r, cap in targets.items() if r not in already}

    def job(ref: DomainRef, cap: int) -> Callable[[], object]:
        if cap == 0:
            return lambda: backend.remove_cap(ref)
        return lambda: backend.set_cap(ref, cap)

    outcomes = run_bounded({r: job(r, c) for r, c in todo.items()}, workers, deadline)
    done = list(already)
    failed: dict[DomainRef, str] = {}
    for ref, exc in outcomes.items():
        assert isinstance(ref, DomainRef)
        if exc is None:
            done.append(ref)
        else:
            failed[ref] = str(exc)
            log.error("%s %s: %s (domid %d): %s", label, mode, ref.name, ref.domid, exc)
    left = tuple(sorted(r for r in todo if r not in outcomes))
    if targets:
        log.info(
            "%s %s: %d of %d domain(s) done in %.2f s%s%s",
            label,
            mode,
            len(done),
            len(targets),
            time.monotonic() - t0,
            f", {len(failed)} failed" if failed else "",
            f", {len(left)} not done by the deadline (kept in the state file)" if left else "",
        )
    return ExitResult(mode, tuple(sorted(done)), failed, left)
