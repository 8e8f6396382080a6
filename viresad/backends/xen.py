"""Xen backend: CPU samples from one long-running `xentop -b -f`, caps with `xl sched-credit[2]`.

Sampling: one `xentop -b -f -d N` child prints a frame (header + one row per named
domain) every N seconds; a daemon thread parses its stdout into frames. xentop has no
domid column, so names are mapped to domids with `xl list -c`, refreshed every few
seconds and whenever the frames suggest a change (new/vanished names, a CPU counter that
went down = a new instance). A row is only reported if it is a real delta of the same
domain instance: the first frame of every xentop child, rows for names absent from the
previous frame (xentop prints 0.0 for them) and rows whose CPU(sec) went down are dropped.

Caps: the scheduler of a domain is that of its cpupool (`xl cpupool-list`); a write that
fails with the "wrong scheduler" texts re-detects the pools and is retried once with the
other command. Every call uses an argument list (never a shell) and a timeout.

Host CPUs: `xl info`'s `nr_cpus` (every online pCPU, in every cpupool), read at start and
again every `HostCpus.EVERY_POLLS` polls (after a failure, `HostCpus.RETRY_POLLS`); a
failure is recorded as operation "host_info" and leaves `Poll.host_cpus` None.

Configuration: `XenConfig`, the `xen:` section, registered as backend "xen" at the end of
this module with the rule it adds to the file (whole-second sample_period: `xentop -d`)
and the `--check` of the tools.
"""

from __future__ import annotations

import collections
import contextlib
import os
import subprocess
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from prometheus_client.registry import Collector

from viresad.backends import BackendSpec, register
from viresad.clock import Clock, RealClock
from viresad.config import Check, Config, Path_, declared_problems, field_names
from viresad.declare import setting

from .base import BackendError, DomainInfo, DomainRef, Frame, HostCpus, Poll
from .xen_tools import (
    XenParseError,
    XentopFrame,
    XentopParser,
    XentopRow,
    XlDomain,
    parse_cpupool_list,
    parse_sched_listing,
    parse_xl_info_cpus,
    parse_xl_listing,
    wrong_scheduler_error,
)

__all__ = ["XenBackend", "XenConfig"]

_SCHED_COMMANDS = {"credit": "sched-credit", "credit2": "sched-credit2"}
_MAX_ERRORS = 1000  # undrained internal errors kept (oldest dropped)
_TOOLS = ("xl", "xentop")


@dataclass(frozen=True)
class XenConfig:
    """`backend: xen`, a Xen Dom0; every key needs a restart."""

    xl: str = setting("/usr/sbin/xl", "Absolute path of the xl tool.", restart=True)
    xentop: str = setting("/usr/sbin/xentop", "Absolute path of the xentop tool.", restart=True)
    timeout_s: float = setting(
        5.0,
        "Time limit of one xl call.",
        unit="s",
        minimum=0,
        maximum=300,
        min_open=True,
        restart=True,
    )


def config_problems(section: XenConfig) -> list[tuple[Path_, str]]:
    """Every rule of a `xen:` section, as (key path, message)."""
    out = declared_problems(section)
    for tool in _TOOLS:
        path = getattr(section, tool)
        if isinstance(path, str) and not os.path.isabs(path):
            out.append(((tool,), f"must be an absolute path, got {path!r}"))
    return out


def _text(data: str | bytes | None) -> str:
    if data is None:
        return ""
    if isinstance(data, bytes):
        return data.decode("utf-8", "replace")
    return data


class _Sampler:
    """One xentop child and the daemon thread that parses its stdout."""

    def __init__(self, argv: Sequence[str], max_frames: int) -> None:
        self.argv = tuple(argv)
        self.lock = threading.Lock()
        self.parser = XentopParser()
        self.frames: collections.deque[tuple[XentopFrame, float]] = collections.deque(
            maxlen=max_frames
        )
        self.dropped_frames = 0
        self.started_at = time.monotonic()
        self.last_header_at = self.started_at
        self.last_line_at = self.started_at
        self.pending_since: float | None = None  # arrival of the header of the frame in progress
        self.stderr = ""
        # May raise OSError: the caller turns it into a "spawn" error.
        self.proc = subprocess.Popen(
            list(self.argv),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            encoding="utf-8",
            errors="surrogateescape",
            close_fds=True,
        )
        self.thread = threading.Thread(target=self._read, name="xentop-reader", daemon=True)
        self.thread.start()

    def _push(self, frame: XentopFrame | None) -> None:
        if frame is not None and self.pending_since is not None:
            if len(self.frames) == self.frames.maxlen:
                self.dropped_frames += 1
            self.frames.append((frame, self.pending_since))

    def _read(self) -> None:
        stdout = self.proc.stdout
        assert stdout is not None
        try:
            for line in stdout:
                now = time.monotonic()
                if not line.endswith("\n"):
                    break  # cut by the child's death: not a complete row
                with self.lock:
                    headers = self.parser.headers_seen
                    self._push(self.parser.feed_line(line))
                    if self.parser.headers_seen != headers:
                        self.pending_since = now
                        self.last_header_at = now
                    self.last_line_at = now
        except (OSError, ValueError):
            pass  # pipe closed under us by stop()
        finally:
            with self.lock:
                self._push(self.parser.flush())
                self.pending_since = None
        try:
            if self.proc.stderr is not None:
                self.stderr = self.proc.stderr.read(65536)
        except (OSError, ValueError):
            pass

    def take(self, now: float, quiet_s: float) -> list[tuple[XentopFrame, float]]:
        """Completed frames, oldest first; a frame followed by `quiet_s` of silence counts
        as complete (xentop flushes each frame whole, the next header is a period away)."""
        with self.lock:
            if self.parser.in_frame and now - self.last_line_at >= quiet_s:
                self._push(self.parser.flush())
                self.pending_since = None
            out = list(self.frames)
            self.frames.clear()
        return out

    def exit_code(self) -> int | None:
        return self.proc.poll()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(timeout=5.0)
        self.thread.join(timeout=2.0)
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None and not self.thread.is_alive():
                with contextlib.suppress(OSError):
                    pipe.close()


class XenBackend:
    """The `Backend` protocol on a Xen Dom0 (xl + xentop, Xen >= 4.10)."""

    name = "xen"

    # Tunables (instance attributes may override them, e.g. in tests).
    STALL_PERIODS = 3.0  # restart xentop after this many periods without a frame
    MAPPING_MAX_AGE_S = 5.0  # refresh `xl list -c` at least this often
    STALE_MAPPING_S = 30.0  # refuse set_cap when the mapping could not be refreshed for this long
    QUIET_S = 0.2  # silence after which the frame in progress is complete
    MAX_QUEUED_FRAMES = 120

    def __init__(
        self, xl: str, xentop: str, sample_period_s: int = 1, timeout_s: float = 5.0
    ) -> None:
        problems = config_problems(XenConfig(xl, xentop, timeout_s))
        if problems:
            key, message = problems[0]
            raise ValueError(f"{'.'.join(key)} {message}")
        if (
            isinstance(sample_period_s, bool)
            or not isinstance(sample_period_s, int)
            or sample_period_s < 1
        ):
            raise ValueError(f"sample_period_s must be an int >= 1, got {sample_period_s!r}")
        self._xl = xl
        self._xentop = xentop
        self.sample_period_s = sample_period_s
        self.timeout_s = float(timeout_s)
        self._lock = threading.RLock()
        self._err_lock = threading.Lock()
        self._errors: collections.deque[BackendError] = collections.deque(maxlen=_MAX_ERRORS)
        self._started = False
        self._closed = False
        self._sampler: _Sampler | None = None
        self._restart_failures = 0
        self._next_spawn_at = 0.0
        # name <-> domid mapping (`xl list -c`) and cpupool schedulers
        self._by_domid: dict[int, XlDomain] = {}
        self._unique: dict[str, XlDomain] = {}  # known names held by exactly one domain
        self._pools: dict[str, str] = {}
        self._map_time = float("-inf")
        self._names_at_refresh: frozenset[str] | None = None
        # frame-to-frame state
        self._prev_rows: dict[str, XentopRow] | None = None  # None: next frame is a first one
        self._xentop_vcpus: dict[str, int] = {}
        self._drop_next: set[str] = set()
        self._suspect: set[str] = set()  # rebooted, mapping not yet refreshed: drop their rows
        self._infos: tuple[DomainInfo, ...] | None = None
        self._early: list[Frame] = []  # frames completed while start() waited
        self._counters: collections.Counter[str] = collections.Counter()
        self._host_cpus = HostCpus(self._read_host_cpus)

    # ------------------------------------------------------------------ public API

    def start(self) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("XenBackend is closed")
            if self._started:
                return
            self._refresh_mapping()
            self._sampler = self._spawn()  # raises BackendError(kind="spawn")
            self._started = True
            self._host_cpus.poll(self._record)  # never fatal: the count is only reported
            self._await_first_frame()

    def _await_first_frame(self) -> None:
        """Wait (at most timeout_s) for xentop's first frame: it is dropped as a sample but
        tells every domain's max vCPUs, the cap limit, before the first poll."""
        deadline = time.monotonic() + self.timeout_s
        while self._sampler is not None and self._sampler.exit_code() is None:
            frames = self._sampler.take(time.monotonic(), self.QUIET_S)
            for xframe, arrived in frames:
                frame = self._process(xframe, arrived)  # None for a first frame
                if frame is not None:
                    self._early.append(frame)
            if frames or time.monotonic() >= deadline:
                return
            time.sleep(0.02)

    def poll(self) -> Poll:
        with self._lock:
            if not self._started or self._closed:
                return Poll(domains=self._domain_infos())
            now = time.monotonic()
            batch: list[tuple[XentopFrame, float]] = []
            if self._sampler is not None:
                batch = self._sampler.take(now, self.QUIET_S)
            frames, self._early = self._early, []
            for xframe, arrived in batch:
                frame = self._process(xframe, arrived)
                if frame is not None:
                    frames.append(frame)
            self._supervise(time.monotonic())
            if time.monotonic() - self._map_time >= self.MAPPING_MAX_AGE_S:
                changed = self._try_refresh()
                if changed is not None:
                    self._drop_next |= changed
                    if self._prev_rows is not None:
                        self._names_at_refresh = frozenset(self._prev_rows)
            host_cpus = self._host_cpus.poll(self._record)
            return Poll(domains=self._domain_infos(), frames=tuple(frames), host_cpus=host_cpus)

    def read_caps(self) -> dict[DomainRef, int]:
        with self._lock:
            caps: dict[DomainRef, int] = {}
            for command in self._cap_listings():
                argv = [self._xl, command]
                out = self._run("read_caps", argv)
                try:
                    rows, bad = parse_sched_listing(out.stdout)
                except XenParseError as exc:
                    raise self._parse_error("read_caps", argv, exc, out.stderr) from None
                if bad:  # skipped and counted: the other domains' caps are still read
                    self._counters["sched_bad_rows"] += len(bad)
                    detail = "; ".join(str(e) for e in bad[:3])
                    self._record(
                        BackendError(
                            "read_caps",
                            "bad_row",
                            f"{len(bad)} `xl {command}` row(s) skipped: {detail}",
                            tuple(argv),
                        )
                    )
                for row in rows:
                    dom = self._by_domid.get(row.domid)
                    if dom is not None and dom.name == row.name and self._is_unique(dom):
                        caps[DomainRef(dom.name, dom.domid)] = row.cap
            return caps

    def _cap_listings(self) -> tuple[str, ...]:
        """The `xl sched-*` listings that can hold a cap here: those of the schedulers the
        cpupools run (the mapping refresh re-reads the pools when a domain's is unknown),
        both until the pools are known. Each listing is an xl call under xl's lock: on an
        emulated Dom0 one took 3-5 s, and the one of an unused scheduler timed out."""
        if not self._pools:
            return ("sched-credit", "sched-credit2")
        used = {_SCHED_COMMANDS[s] for s in self._pools.values() if s in _SCHED_COMMANDS}
        return tuple(c for c in ("sched-credit", "sched-credit2") if c in used)

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        self._write_cap(domain, cap_pct, "set_cap")

    def remove_cap(self, domain: DomainRef) -> None:
        """Cap 0 ("no cap"): only on_exit asks for it, never the control step."""
        self._write_cap(domain, 0, "remove_cap")

    def _write_cap(self, domain: DomainRef, cap_pct: int, operation: str) -> None:
        if isinstance(cap_pct, bool) or not isinstance(cap_pct, int):
            raise ValueError(f"cap must be an int, got {cap_pct!r}")
        if not isinstance(domain, DomainRef):
            raise ValueError(f"not a DomainRef: {domain!r}")
        if isinstance(domain.domid, bool) or not isinstance(domain.domid, int) or domain.domid <= 0:
            raise ValueError(f"refusing to cap domid {domain.domid!r} (Domain-0 or invalid)")
        with self._lock:
            dom = self._by_domid.get(domain.domid)
            if dom is None or dom.name != domain.name or not self._is_unique(dom):
                seen = "absent" if dom is None else repr(dom.name)
                raise BackendError(
                    operation,
                    "identity",
                    f"domid {domain.domid} is {seen} in the current mapping, "
                    f"not {domain.name!r}: not writing",
                )
            age = time.monotonic() - self._map_time
            if age > max(self.STALE_MAPPING_S, 10 * self.sample_period_s):
                raise BackendError(
                    operation, "identity", f"domain mapping is {age:.0f} s old: not writing"
                )
            limit = 100 * self._max_vcpus(dom)
            lowest = 0 if operation == "remove_cap" else 1
            if not lowest <= cap_pct <= limit or (operation == "remove_cap" and cap_pct):
                raise ValueError(f"cap {cap_pct} outside 1..{limit} for {domain.name!r}")
            sched = self._pools.get(dom.cpupool or "")
            if sched is not None and sched not in _SCHED_COMMANDS:
                raise BackendError(
                    operation,
                    "unsupported",
                    f"cpupool {dom.cpupool!r} runs the {sched!r} scheduler, which has no cap",
                )
            command = _SCHED_COMMANDS.get(sched or "credit2", "sched-credit2")
            domid = str(dom.domid)
        # xl runs outside the lock: on_exit writes in parallel, and a hanging write stalls
        # neither the other writes nor the polls (the identity was checked just above).
        try:
            self._run(operation, [self._xl, command, "-d", domid, "-c", str(cap_pct)])
        except BackendError as exc:
            if exc.kind != "exit_status" or not wrong_scheduler_error(exc.stderr):
                raise
            with self._lock:
                self._counters["wrong_scheduler"] += 1
                try:
                    self._refresh_pools()
                except BackendError as pool_exc:
                    self._record(pool_exc)
            other = "sched-credit" if command == "sched-credit2" else "sched-credit2"
            self._run(operation, [self._xl, other, "-d", domid, "-c", str(cap_pct)])

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            sampler, self._sampler = self._sampler, None
        if sampler is not None:
            sampler.stop()

    def collectors(self) -> tuple[Collector, ...]:
        """No series of its own."""
        return ()

    def drain_errors(self) -> list[BackendError]:
        """Errors handled inside the backend (xentop restarts, bad rows, failed refreshes)."""
        with self._err_lock:
            out = list(self._errors)
            self._errors.clear()
        return out

    def stats(self) -> dict[str, int]:
        """Monotonic counters (frames, dropped rows, restarts, subprocess calls...)."""
        with self._lock:
            return dict(self._counters)

    def __enter__(self) -> XenBackend:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ subprocesses

    def _run(self, operation: str, argv: Sequence[str]) -> subprocess.CompletedProcess[str]:
        command = tuple(argv)
        with self._lock:
            self._counters["xl_calls"] += 1
        try:
            out = subprocess.run(
                list(argv),
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                encoding="utf-8",
                errors="surrogateescape",
                timeout=self.timeout_s,
                check=False,
                close_fds=True,
            )
        except subprocess.TimeoutExpired as exc:
            raise BackendError(
                operation,
                "timeout",
                f"no answer within {self.timeout_s:g} s",
                command,
                None,
                _text(exc.stderr),
            ) from None
        except OSError as exc:
            raise BackendError(operation, "spawn", f"cannot run: {exc}", command) from None
        if out.returncode != 0:
            raise BackendError(
                operation,
                "exit_status",
                f"exited with status {out.returncode}",
                command,
                out.returncode,
                out.stderr,
            )
        return out

    @staticmethod
    def _parse_error(
        operation: str, argv: Sequence[str], exc: XenParseError, stderr: str
    ) -> BackendError:
        return BackendError(operation, "parse", str(exc), tuple(argv), 0, stderr)

    def _record(self, error: BackendError) -> None:
        self._counters[f"error_{error.operation}_{error.kind}"] += 1
        with self._err_lock:
            self._errors.append(error)

    # ------------------------------------------------------------------ mapping

    def _read_host_cpus(self) -> int:
        argv = [self._xl, "info"]
        out = self._run("host_info", argv)
        try:
            return parse_xl_info_cpus(out.stdout)
        except XenParseError as exc:
            raise self._parse_error("host_info", argv, exc, out.stderr) from None

    def _refresh_pools(self) -> None:
        argv = [self._xl, "cpupool-list"]
        out = self._run("pools", argv)
        try:
            self._pools = parse_cpupool_list(out.stdout)
        except XenParseError as exc:
            raise self._parse_error("pools", argv, exc, out.stderr) from None
        self._counters["pool_refreshes"] += 1

    def _refresh_mapping(self) -> set[str]:
        """Re-read `xl list -c`; return the names whose domain instance changed."""
        argv = [self._xl, "list", "-c"]
        out = self._run("list", argv)
        try:
            listing = parse_xl_listing(out.stdout)
        except XenParseError as exc:
            raise self._parse_error("list", argv, exc, out.stderr) from None
        if listing.bad_rows:  # skipped and counted; every other domain stays controlled
            self._counters["xl_list_bad_rows"] += len(listing.bad_rows)
            detail = "; ".join(str(e) for e in listing.bad_rows[:3])
            self._record(
                BackendError(
                    "list",
                    "bad_row",
                    f"{len(listing.bad_rows)} `xl list` row(s) skipped: {detail}",
                    tuple(argv),
                )
            )
        doms = listing.domains
        holders: collections.Counter[str] = collections.Counter(
            d.name for d in doms if d.name_known
        )
        unique = {d.name: d for d in doms if d.name_known and holders[d.name] == 1}
        pools = {d.cpupool for d in doms if d.cpupool}
        if not self._pools or not pools <= self._pools.keys():
            self._refresh_pools()
        changed = {
            name
            for name, old in self._unique.items()
            if name not in unique or unique[name].domid != old.domid
        }
        self._by_domid = {d.domid: d for d in doms}
        self._unique = unique
        self._map_time = time.monotonic()
        self._infos = None
        self._xentop_vcpus = {
            name: n
            for name, n in self._xentop_vcpus.items()
            if name in unique and name not in changed
        }
        self._counters["mapping_refreshes"] += 1
        return changed

    def _try_refresh(self) -> set[str] | None:
        try:
            changed = self._refresh_mapping()
        except BackendError as exc:
            self._record(exc)
            return None
        self._suspect.clear()
        return changed

    def _is_unique(self, dom: XlDomain) -> bool:
        return dom.name_known and self._unique.get(dom.name) is dom

    def _max_vcpus(self, dom: XlDomain) -> int:
        # xentop's VCPUS is max_vcpu_id + 1 (the cap limit); xl list shows online vCPUs.
        return max(1, dom.vcpus, self._xentop_vcpus.get(dom.name, 0))

    def _domain_infos(self) -> tuple[DomainInfo, ...]:
        if self._infos is None:
            self._infos = tuple(
                DomainInfo(DomainRef(d.name, d.domid), self._max_vcpus(d))
                for d in sorted(self._unique.values(), key=lambda d: d.domid)
            )
        return self._infos

    # ------------------------------------------------------------------ sampling

    def _spawn(self) -> _Sampler:
        argv = [self._xentop, "-b", "-f", "-d", str(self.sample_period_s)]
        try:
            sampler = _Sampler(argv, self.MAX_QUEUED_FRAMES)
        except OSError as exc:
            raise BackendError("sample", "spawn", f"cannot run: {exc}", tuple(argv)) from None
        self._prev_rows = None  # a new child's first frame is all 0.0
        self._counters["xentop_spawns"] += 1
        return sampler

    def _supervise(self, now: float) -> None:
        """Restart a dead or stalled xentop child (errors are recorded, never raised)."""
        sampler = self._sampler
        if sampler is not None:
            code = sampler.exit_code()
            stalled_s = now - sampler.last_header_at
            if code is not None:
                sampler.thread.join(timeout=0.5)  # let it collect stderr
                error = BackendError(
                    "sample",
                    "exit_status",
                    f"xentop exited with status {code}",
                    sampler.argv,
                    code,
                    sampler.stderr,
                )
            elif stalled_s > self.STALL_PERIODS * self.sample_period_s:
                error = BackendError(
                    "sample", "timeout", f"no xentop frame for {stalled_s:.1f} s", sampler.argv
                )
            else:
                return
            self._record(error)
            sampler.stop()
            self._sampler = None
            self._prev_rows = None
            self._restart_failures += 1
            delay = 0.0
            if self._restart_failures > 1:
                delay = min(60.0, self.sample_period_s * 2.0 ** (self._restart_failures - 1))
            self._next_spawn_at = now + delay
        if self._sampler is None and now >= self._next_spawn_at:
            try:
                self._sampler = self._spawn()
                self._counters["xentop_restarts"] += 1
            except BackendError as exc:
                self._record(exc)
                self._restart_failures += 1
                self._next_spawn_at = now + min(
                    60.0, self.sample_period_s * 2.0 ** max(0, self._restart_failures - 1)
                )

    def _process(self, xframe: XentopFrame, arrived: float) -> Frame | None:
        self._counters["xentop_frames"] += 1
        if xframe.bad_rows:
            self._counters["bad_rows"] += xframe.bad_rows
            self._record(
                BackendError("sample", "parse", f"{xframe.bad_rows} malformed xentop row(s)")
            )
        if xframe.duplicate_rows:
            self._counters["duplicate_rows"] += xframe.duplicate_rows
        self._restart_failures = 0
        current = xframe.by_name()
        previous, self._prev_rows = self._prev_rows, current
        self._note_vcpus(xframe.rows)
        if previous is None:
            self._counters["first_frames_dropped"] += 1
            return None
        rebooted = {
            name
            for name, row in current.items()
            if name in previous and row.cpu_s < previous[name].cpu_s
        }
        names = frozenset(current)
        drop = self._drop_next | rebooted
        self._drop_next = set()
        if rebooted or (names != self._names_at_refresh and names != self._unique.keys()):
            self._names_at_refresh = names
            changed = self._try_refresh()
            if changed is None:
                self._suspect |= rebooted
            else:
                drop |= changed
        usage: list[tuple[DomainRef, float]] = []
        for row in xframe.rows:
            if row.name not in previous or row.name in drop or row.name in self._suspect:
                continue
            dom = self._unique.get(row.name)
            if dom is None:
                continue
            usage.append((DomainRef(dom.name, dom.domid), row.cpu_pct))
        self._counters["rows_dropped"] += len(xframe.rows) - len(usage)
        if not usage:
            return None
        return Frame(time_s=arrived, usage_pct=tuple(usage))

    def _note_vcpus(self, rows: Iterable[XentopRow]) -> None:
        known = self._xentop_vcpus
        for row in rows:
            if known.get(row.name) != row.vcpus:
                known[row.name] = row.vcpus
                self._infos = None


# --- registration --------------------------------------------------------------------------


def _parse(chk: Check, raw: Any, path: Path_) -> XenConfig:
    sec = chk.mapping(raw, path, field_names(XenConfig))
    section = XenConfig(**chk.declared(XenConfig, sec, path))
    chk.report(path, config_problems(section))
    return section


def _validate(chk: Check, config: Config) -> None:
    if config.sample_period != int(config.sample_period):
        chk.err(("sample_period",), "must be whole seconds with the xen backend (xentop -d)")


def _create(config: Config) -> tuple[XenBackend, Clock]:
    section: XenConfig = config.section("xen")
    backend = XenBackend(
        section.xl,
        section.xentop,
        sample_period_s=int(config.sample_period),
        timeout_s=section.timeout_s,
    )
    return backend, RealClock()


def _check(config: Config) -> list[str]:
    """The tools exist and may be run (a file checked off the Dom0 only warns)."""
    section: XenConfig = config.section("xen")
    return [
        f"{config.source}: xen.{tool}: {path} is not an executable file"
        for tool in _TOOLS
        if not (os.path.isfile(path := getattr(section, tool)) and os.access(path, os.X_OK))
    ]


register(
    BackendSpec("xen", XenConfig, parse=_parse, create=_create, validate=_validate, check=_check)
)
