"""cgroup backend: each configured cgroup is a domain (KVM guests under machine.slice, containers).

Layout, detected at `CgroupConfig.root` by `start()` (`detect_layout`):

* v2 (unified) if `<root>/cgroup.controllers` exists: a domain path is `<root>/<path>`;
  usage is `cpu.stat` `usage_usec`, the cap is `cpu.max` ("QUOTA PERIOD", "max PERIOD").
* v1 otherwise, with the `cpu` and `cpuacct` controllers at `<root>/cpu` and
  `<root>/cpuacct`, or together at `<root>/cpu,cpuacct` (a `cpu` mount that also holds
  `cpuacct.usage` counts as combined). A domain path is relative to each controller mount;
  usage is `cpuacct.usage` (cumulative ns), the cap `cpu.cfs_quota_us` over
  `cpu.cfs_period_us` (quota -1 = no cap).

Units as everywhere in viresad: percent of ONE CPU. A cap C is written as a quota of
C / 100 * `period_us` microseconds per period (at least the kernel's minimum of 1000 µs);
`read_caps` gives quota / period * 100 rounded to an int (at least 1 when capped), 0 for no
cap. The number of CPUs a group may use (`DomainInfo.max_vcpus`, the cap limit 100 * n) is
that of the nearest cpuset found for the group's path (v2 `cpuset.cpus.effective`, v1
`cpuset.effective_cpus` under the cpuset mount), else `os.cpu_count()`. The host's CPUs
(`Poll.host_cpus`) are those the current groups may use: the union of their cpusets, or
`os.cpu_count()` when one of them has none; unknown while no group is there.

Sampling: `start()` reads every group's counter once; each `poll()` reads them again and
reports usage = counter delta / elapsed clock time over the period since the previous read
of that group, in one Frame (time_s = the clock at the poll). The first read of a group
instance, a read less than `MIN_ELAPSED_FRACTION` of `sample_period_s` after the previous
one (the baseline is kept, so the next poll covers the whole time) and a counter that went
backwards give no sample.

Identity: a domain is `DomainRef(name, domid)` with a synthetic domid, 1, 2, ... in order of
discovery, never reused in one process: it is kept while the group's directory (v1: both
directories) keeps its (device, inode); a group that disappears, or is found re-created,
gets a new domid (like a reboot). A missing group is absent from `Poll.domains`, and one
`BackendError("sample", "not_found")` per disappearance goes to `drain_errors()`. Caps are
only written for the ref of the instance seen by the last poll (else kind "identity"); the
write goes through a descriptor of the group directory whose inode was checked, so a group
re-created under our feet is never written.

Throttling: each poll reads the CFS bandwidth counters of `cpu.stat` and reports them in
`Poll.throttling`, per current domain: `Throttling(nr_periods, nr_throttled, throttled_s,
time_s)`, all cumulative since the group was created (v1 `throttled_time` ns, v2
`throttled_usec`). The backend's collector (`collectors()`) exports the latest as the
counters viresad_domain_cfs_periods, _cfs_throttled_periods and _cfs_throttled_seconds,
label domain (a new domid means they restarted from 0). v2 groups without the cpu
controller enabled have none.

Errors: every file error becomes a `BackendError` (kinds: not_found, permission, read,
write, parse, identity, unsupported); during sampling they are recorded for
`drain_errors()`, never raised. All I/O is plain file reads and writes (no subprocess). The
root group is never a domain: paths that name it are refused at construction.

Configuration: `CgroupConfig`, the `cgroup:` section (registered as backend "cgroup" at
the end of this module). Testbed helpers: `create_groups`, `remove_groups`,
`managed_groups` and `move_pid`.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import os
import stat
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from prometheus_client.core import CounterMetricFamily
from prometheus_client.registry import Collector

from viresad.backends import BackendSpec, register
from viresad.clock import Clock, RealClock
from viresad.config import Check, Config, Path_, declared_problems, field_names
from viresad.declare import setting

from .base import BackendError, DomainInfo, DomainRef, Frame, Poll, Throttling

__all__ = [
    "MIN_QUOTA_US",
    "CgroupBackend",
    "CgroupConfig",
    "CgroupLayout",
    "create_groups",
    "detect_layout",
    "managed_groups",
    "move_pid",
    "parse_cpu_list",
    "remove_groups",
]

MIN_QUOTA_US = 1000  # the kernel refuses a CFS quota below 1 ms
_MAX_ERRORS = 1000  # undrained errors kept (oldest dropped)
_GONE = frozenset({errno.ENOENT, errno.ENODEV, errno.ENOTDIR, errno.ESRCH})
_DENIED = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})


@dataclass(frozen=True)
class CgroupConfig:
    """`backend: cgroup`: each configured cgroup is a domain (KVM guests under
    machine.slice, containers); every key needs a restart."""

    root: str = setting(
        "/sys/fs/cgroup", "Where cgroups are mounted; v1 or v2 is detected there.", restart=True
    )
    period_us: int = setting(
        100_000,
        "CFS period written with a quota; at least 100000, so that a 1 % cap is the kernel's "
        "smallest quota (1000 us) and every cap is written as asked.",
        unit="us",
        minimum=100_000,
        maximum=1_000_000,
        restart=True,
    )
    domains: tuple[tuple[str, str], ...] = setting(
        (), "Domain name -> cgroup path below the root (a mapping in the YAML).", restart=True
    )


def _path_problem(rel: object) -> str | None:
    """Why `rel` is not a group path below a controller mount (the root group, outside)."""
    path = PurePosixPath(rel) if isinstance(rel, str) else None
    if path is None or path.is_absolute() or ".." in path.parts or not path.parts:
        return f"must be a cgroup path below the root, got {rel!r}"
    return None


def config_problems(section: CgroupConfig) -> list[tuple[Path_, str]]:
    """Every rule of a `cgroup:` section, as (key path, message)."""
    out = declared_problems(section)
    if isinstance(section.root, str) and not os.path.isabs(section.root):
        out.append((("root",), f"must be an absolute path, got {section.root!r}"))
    owner: dict[PurePosixPath, str] = {}
    for name, rel in section.domains:
        where = ("domains", str(name))
        problem = _path_problem(rel)
        if problem is None and name in owner.values():
            problem = "is configured twice"
        if problem is None and PurePosixPath(rel) in owner:
            problem = f"cgroup {rel!r} is already another domain's"
        if problem is None:
            owner[PurePosixPath(rel)] = name
        else:
            out.append((where, problem))
    return out


@dataclass(frozen=True)
class CgroupLayout:
    """Where the controllers are: v2 has one directory for all three."""

    version: int  # 1 or 2
    cpu: Path  # caps (v1 cpu controller mount, v2 the unified root)
    cpuacct: Path  # usage counter (v1 cpuacct mount, the cpu one when combined)
    cpuset: Path | None  # CPU count of a group (v1 cpuset mount if any)

    @property
    def mounts(self) -> tuple[Path, ...]:
        """The distinct hierarchies a group lives in (two for split v1, else one)."""
        return (self.cpu,) if self.cpu == self.cpuacct else (self.cpu, self.cpuacct)


@dataclass
class _Group:  # mutable bookkeeping of one configured domain, not a snapshot
    name: str
    rel: PurePosixPath
    key: tuple[tuple[int, int], ...] | None = None  # (st_dev, st_ino) of each directory
    ref: DomainRef | None = None
    missing: bool = False  # its disappearance has been reported
    counter_ns: int | None = None
    read_at: float | None = None
    throttling: Throttling | None = None


class _Gone(Exception):
    """A group's directory or file vanished (ENOENT and kin)."""


def _kind(exc: OSError, default: str) -> str:
    if exc.errno in _GONE:
        return "not_found"
    if exc.errno in _DENIED:
        return "permission"
    return default


def _error(operation: str, exc: OSError, default: str, what: str) -> BackendError:
    reason = exc.strerror or str(exc)
    return BackendError(operation, _kind(exc, default), f"{what}: {reason}")


def _relative(rel: str) -> PurePosixPath:
    """A group path relative to a controller mount; never the root group, never outside."""
    problem = _path_problem(rel)
    if problem is not None:
        raise ValueError(problem)
    return PurePosixPath(rel)


def _read(path: Path | str, dir_fd: int | None = None) -> str:
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC, dir_fd=dir_fd)
    try:
        chunks = []
        while chunk := os.read(fd, 65536):
            chunks.append(chunk)
    finally:
        os.close(fd)
    return b"".join(chunks).decode("ascii")


def _write(path: Path | str, text: str, dir_fd: int | None = None) -> None:
    """One write(2) of the whole value to an existing file (never created)."""
    data = text.encode("ascii")
    fd = os.open(path, os.O_WRONLY | os.O_TRUNC | os.O_CLOEXEC, dir_fd=dir_fd)
    try:
        written = os.write(fd, data)
    finally:
        os.close(fd)
    if written != len(data):
        raise OSError(errno.EIO, f"short write ({written} of {len(data)} bytes)")


def cpu_ranges(text: str) -> tuple[tuple[int, int], ...]:
    """The (first, last) ranges of a kernel cpu list ("0-3,6,8-9"); ValueError if malformed."""
    out = []
    for part in text.strip().split(","):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        first, last = int(lo), int(hi) if sep else int(lo)
        if first < 0 or last < first:
            raise ValueError(f"bad cpu range {part!r}")
        out.append((first, last))
    return tuple(out)


def count_cpus(ranges: Iterable[tuple[int, int]]) -> int:
    """CPUs in the union of cpu ranges (a CPU in several ranges counts once)."""
    total, end = 0, -1
    for first, last in sorted(ranges):
        if last > end:
            total += last - max(first, end + 1) + 1
            end = last
    return total


def parse_cpu_list(text: str) -> int:
    """Number of CPUs in a kernel cpu list ("0-3,6,8-9"); ValueError if malformed."""
    return count_cpus(cpu_ranges(text))


def _parse_stat(text: str) -> dict[str, int]:
    """`cpu.stat`: one "key value" pair per line."""
    out: dict[str, int] = {}
    for line in text.splitlines():
        if not line.strip():
            continue
        key, _, value = line.partition(" ")
        out[key] = int(value)
    return out


def _percent(quota_us: int, period_us: int) -> int:
    """quota / period in percent of one CPU, rounded half up, at least 1."""
    return max(1, (200 * quota_us + period_us) // (2 * period_us))


def detect_layout(root: str | Path, operation: str = "start") -> CgroupLayout:
    """v2 if `<root>/cgroup.controllers` exists, else v1 cpu + cpuacct (split or combined)."""
    base = Path(root)
    if (base / "cgroup.controllers").is_file():
        return CgroupLayout(2, base, base, base)
    cpuset = base / "cpuset"
    cpuset_mount = cpuset if (cpuset / "cpuset.cpus").is_file() else None
    for combined in ("cpu,cpuacct", "cpuacct,cpu"):
        both = base / combined
        if (both / "cpu.cfs_quota_us").is_file() and (both / "cpuacct.usage").is_file():
            return CgroupLayout(1, both, both, cpuset_mount)
    cpu, acct = base / "cpu", base / "cpuacct"
    if not (cpu / "cpu.cfs_quota_us").is_file():
        raise BackendError(
            operation,
            "not_found",
            f"no cgroup cpu controller at {base}: neither {base}/cgroup.controllers (v2) "
            f"nor {cpu}/cpu.cfs_quota_us (v1)",
        )
    if (cpu / "cpuacct.usage").is_file():
        return CgroupLayout(1, cpu, cpu, cpuset_mount)
    if not (acct / "cpuacct.usage").is_file():
        raise BackendError(
            operation, "not_found", f"no cgroup v1 cpuacct controller at {acct} (cpuacct.usage)"
        )
    return CgroupLayout(1, cpu, acct, cpuset_mount)


class CgroupBackend:
    """The `Backend` protocol over cgroup v1 (cpu + cpuacct) or v2 groups."""

    name = "cgroup"

    # A poll less than this fraction of sample_period_s after a group's previous read gives
    # no sample for it (and keeps that read as the baseline).
    MIN_ELAPSED_FRACTION = 0.25

    def __init__(
        self,
        config: CgroupConfig,
        sample_period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if isinstance(sample_period_s, bool) or not sample_period_s > 0:
            raise ValueError(f"sample_period_s must be > 0, got {sample_period_s!r}")
        problems = config_problems(config)
        if problems:
            key, message = problems[0]
            raise ValueError(f"cgroup.{'.'.join(key)}: {message}")
        groups = [_Group(name, PurePosixPath(rel)) for name, rel in config.domains]
        self.config = config
        self.sample_period_s = float(sample_period_s)
        self._clock = clock
        self._groups = tuple(groups)
        self._by_name = {g.name: g for g in groups}
        self._layout: CgroupLayout | None = None
        self._next_domid = 1
        self._lock = threading.RLock()
        self._errors: collections.deque[BackendError] = collections.deque(maxlen=_MAX_ERRORS)
        self._started = False
        self._closed = False
        self._collectors = (_ThrottlingCollector(self),)

    # ------------------------------------------------------------------ public API

    @property
    def layout(self) -> CgroupLayout | None:
        """The detected layout (None before `start()`)."""
        return self._layout

    def start(self) -> None:
        """Detect v1/v2 (BackendError if neither is there) and read every counter once."""
        with self._lock:
            if self._closed:
                raise RuntimeError("CgroupBackend is closed")
            if self._started:
                return
            self._layout = detect_layout(self.config.root)
            self._started = True
            now = self._clock()
            for g in self._groups:
                self._sample(g, now)

    def poll(self) -> Poll:
        with self._lock:
            if not self._started or self._closed:
                return Poll(domains=())
            now = self._clock()
            infos: list[DomainInfo] = []
            usage: list[tuple[DomainRef, float]] = []
            host: list[tuple[int, int]] = []
            everywhere = False  # a group without a cpuset may use every CPU
            for g in self._groups:
                pct = self._sample(g, now)
                if g.ref is None or g.missing:
                    continue
                ranges = self._cpu_ranges(g)
                infos.append(DomainInfo(g.ref, count_cpus(ranges) if ranges else _all_cpus()))
                everywhere |= ranges is None
                host.extend(ranges or ())
                if pct is not None:
                    usage.append((g.ref, pct))
            frames = (Frame(time_s=now, usage_pct=tuple(usage)),) if usage else ()
            # the CPUs the controlled groups may use: the union of their cpusets
            host_cpus = _all_cpus() if everywhere else count_cpus(host)
            return Poll(
                domains=tuple(infos),
                frames=frames,
                throttling=self._throttling(),
                host_cpus=float(host_cpus) if infos else None,
            )

    def _throttling(self) -> tuple[tuple[DomainRef, Throttling], ...]:
        """The CFS counters read by the last poll, per current domain (cumulative)."""
        with self._lock:
            return tuple(
                (g.ref, g.throttling)
                for g in self._groups
                if g.ref is not None and not g.missing and g.throttling is not None
            )

    def collectors(self) -> tuple[Collector, ...]:
        """The CFS throttling counters of the current domains, for /metrics."""
        return self._collectors

    def read_caps(self) -> dict[DomainRef, int]:
        """Caps of the domains seen by the last poll; a group whose files cannot be read is
        left out (its error goes to drain_errors())."""
        with self._lock:
            layout = self._require_layout("read_caps")
            caps: dict[DomainRef, int] = {}
            for g in self._groups:
                if g.ref is None or g.missing:
                    continue
                try:
                    with self._group_dir(g, g.ref, "read_caps") as fd:
                        caps[g.ref] = self._read_cap(layout, fd, g)
                except BackendError as exc:
                    self._record(exc)
            return caps

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        """Write a cap of `cap_pct` % of one CPU (1 .. 100 * CPUs of the group)."""
        self._write_cap(domain, cap_pct, "set_cap")

    def remove_cap(self, domain: DomainRef) -> None:
        """No cap: v1 quota -1, v2 "max PERIOD"."""
        self._write_cap(domain, 0, "remove_cap")

    def drain_errors(self) -> list[BackendError]:
        with self._lock:
            out = list(self._errors)
            self._errors.clear()
        return out

    def close(self) -> None:
        """Nothing to release (no children, no open files); later polls report nothing."""
        with self._lock:
            self._closed = True

    def __enter__(self) -> CgroupBackend:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ caps

    def _write_cap(self, domain: DomainRef, cap_pct: int, operation: str) -> None:
        if isinstance(cap_pct, bool) or not isinstance(cap_pct, int):
            raise ValueError(f"cap must be an int, got {cap_pct!r}")
        if not isinstance(domain, DomainRef):
            raise ValueError(f"not a DomainRef: {domain!r}")
        with self._lock:
            layout = self._require_layout(operation)
            g = self._by_name.get(domain.name)
            if g is None:
                raise BackendError(
                    operation, "not_found", f"{domain.name!r} is not a configured cgroup"
                )
            if g.ref != domain or g.missing:
                seen = "absent" if g.ref is None or g.missing else f"domid {g.ref.domid}"
                raise BackendError(
                    operation,
                    "identity",
                    f"cgroup {domain.name!r} is {seen} since the last poll, "
                    f"not domid {domain.domid}: not writing",
                )
            limit = 100 * self._cpus(g)
            if operation == "set_cap" and not 1 <= cap_pct <= limit:
                raise ValueError(f"cap {cap_pct} outside 1..{limit} for {domain.name!r}")
            period = self.config.period_us
            quota = max(MIN_QUOTA_US, (cap_pct * period + 50) // 100) if cap_pct else -1
            with self._group_dir(g, domain, operation) as fd:
                if layout.version == 2:
                    value = f"{quota if cap_pct else 'max'} {period}"
                    self._put(operation, fd, g, "cpu.max", value)
                    return
                current = self._get(operation, fd, g, "cpu.cfs_period_us")
                try:
                    current_period = int(current)
                except ValueError:
                    raise self._parse(operation, g, "cpu.cfs_period_us", current) from None
                if current_period != period:
                    self._put(operation, fd, g, "cpu.cfs_period_us", str(period))
                self._put(operation, fd, g, "cpu.cfs_quota_us", str(quota))

    def _read_cap(self, layout: CgroupLayout, fd: int, g: _Group) -> int:
        op = "read_caps"
        if layout.version == 2:
            text = self._get(op, fd, g, "cpu.max")
            fields = text.split()
            try:
                if len(fields) != 2:
                    raise ValueError(text)
                period = int(fields[1])
                quota = -1 if fields[0] == "max" else int(fields[0])
                if period <= 0:
                    raise ValueError(text)
            except ValueError:
                raise self._parse(op, g, "cpu.max", text) from None
        else:
            quota_text = self._get(op, fd, g, "cpu.cfs_quota_us")
            period_text = self._get(op, fd, g, "cpu.cfs_period_us")
            try:
                quota, period = int(quota_text), int(period_text)
                if period <= 0:
                    raise ValueError(period_text)
            except ValueError:
                text = f"{quota_text} / {period_text}"
                raise self._parse(op, g, "cpu.cfs_quota_us", text) from None
        return 0 if quota < 0 else _percent(quota, period)

    @contextlib.contextmanager
    def _group_dir(self, g: _Group, ref: DomainRef, operation: str) -> Iterator[int]:
        """A descriptor of the group's cpu directory, checked to be the instance `ref`."""
        assert self._layout is not None and g.key is not None
        path = self._layout.cpu / g.rel
        try:
            fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as exc:
            raise _error(operation, exc, "read", f"cannot open {path}") from None
        try:
            st = os.fstat(fd)
            if (st.st_dev, st.st_ino) != g.key[0]:
                raise BackendError(
                    operation,
                    "identity",
                    f"{path} was re-created since the last poll (domid {ref.domid} is gone): "
                    "not writing",
                )
            yield fd
        finally:
            os.close(fd)

    def _get(self, operation: str, fd: int, g: _Group, file: str) -> str:
        try:
            return _read(file, dir_fd=fd).strip()
        except OSError as exc:
            raise _error(operation, exc, "read", f"cannot read {self._where(g, file)}") from None
        except UnicodeDecodeError:
            raise self._parse(operation, g, file, "non-ASCII content") from None

    def _put(self, operation: str, fd: int, g: _Group, file: str, value: str) -> None:
        try:
            _write(file, value, dir_fd=fd)
        except OSError as exc:
            what = f"cannot write {value!r} to {self._where(g, file)}"
            raise _error(operation, exc, "write", what) from None

    def _where(self, g: _Group, file: str) -> Path:
        assert self._layout is not None
        mount = self._layout.cpuacct if file.startswith("cpuacct.") else self._layout.cpu
        return mount / g.rel / file

    def _parse(self, operation: str, g: _Group, file: str, text: str) -> BackendError:
        return BackendError(
            operation, "parse", f"unexpected content in {self._where(g, file)}: {text[:80]!r}"
        )

    # ------------------------------------------------------------------ sampling

    def _require_layout(self, operation: str) -> CgroupLayout:
        if self._layout is None:
            raise BackendError(operation, "not_found", "the cgroup backend is not started")
        return self._layout

    def _record(self, error: BackendError) -> None:
        self._errors.append(error)

    def _gone(self, g: _Group, message: str) -> None:
        """The group is not there: forget its instance, report the disappearance once."""
        if not g.missing:
            self._record(BackendError("sample", "not_found", message))
        g.missing = True
        g.ref = g.key = g.counter_ns = g.read_at = g.throttling = None

    def _identify(self, g: _Group) -> bool:
        """Stat the group's directories; a new (device, inode) is a new instance. False if
        the group cannot be seen now (a disappearance is recorded once)."""
        assert self._layout is not None
        key: list[tuple[int, int]] = []
        for mount in self._layout.mounts:
            path = mount / g.rel
            try:
                st = os.stat(path)
            except OSError as exc:
                if exc.errno in _GONE:
                    self._gone(g, f"cgroup {g.name!r} not found: {path}")
                else:
                    self._record(_error("sample", exc, "read", f"cannot stat {path}"))
                return False
            if not stat.S_ISDIR(st.st_mode):
                self._gone(g, f"cgroup {g.name!r} not found: {path} is not a directory")
                return False
            key.append((st.st_dev, st.st_ino))
        found = tuple(key)
        if g.missing or found != g.key:
            g.key = found
            g.ref = DomainRef(g.name, self._next_domid)
            self._next_domid += 1
            g.missing = False
            g.counter_ns = g.read_at = g.throttling = None
        return True

    def _sample(self, g: _Group, now: float) -> float | None:
        """Read one group's counters; its usage % since the previous read, or None."""
        assert self._layout is not None
        if not self._identify(g):
            return None
        layout = self._layout
        try:
            if layout.version == 2:
                stats = self._read_stat(layout.cpu / g.rel / "cpu.stat")
                if "usage_usec" not in stats:
                    raise BackendError(
                        "sample", "parse", f"no usage_usec in {layout.cpu / g.rel / 'cpu.stat'}"
                    )
                counter_ns = 1000 * stats["usage_usec"]
                throttled_ns = 1000 * stats["throttled_usec"] if "throttled_usec" in stats else 0
            else:
                usage_path = layout.cpuacct / g.rel / "cpuacct.usage"
                text = self._read_file(usage_path)
                try:
                    counter_ns = int(text)
                except ValueError:
                    raise BackendError(
                        "sample", "parse", f"unexpected content in {usage_path}: {text[:80]!r}"
                    ) from None
                try:  # throttling only: usage is still a sample without it
                    stats = self._read_stat(layout.cpu / g.rel / "cpu.stat")
                except BackendError as exc:
                    self._record(exc)
                    stats = {}
                throttled_ns = stats.get("throttled_time", 0)
        except _Gone as gone:
            self._gone(g, f"cgroup {g.name!r} not found: {gone}")
            return None
        except BackendError as exc:
            self._record(exc)
            return None
        if "nr_periods" in stats and "nr_throttled" in stats:
            g.throttling = Throttling(
                stats["nr_periods"], stats["nr_throttled"], throttled_ns / 1e9, now
            )
        previous, since = g.counter_ns, g.read_at
        if previous is not None and since is not None:
            elapsed = now - since
            if elapsed < self.MIN_ELAPSED_FRACTION * self.sample_period_s:
                return None  # too short to be a sample: keep the older baseline
        g.counter_ns, g.read_at = counter_ns, now
        if previous is None or since is None or counter_ns < previous:
            return None
        return 100.0 * (counter_ns - previous) / (1e9 * (now - since))

    def _read_file(self, path: Path) -> str:
        try:
            return _read(path).strip()
        except OSError as exc:
            if exc.errno in _GONE:
                raise _Gone(str(path)) from None
            raise _error("sample", exc, "read", f"cannot read {path}") from None
        except UnicodeDecodeError:
            raise BackendError("sample", "parse", f"non-ASCII content in {path}") from None

    def _read_stat(self, path: Path) -> dict[str, int]:
        text = self._read_file(path)
        try:
            return _parse_stat(text)
        except ValueError:
            raise BackendError(
                "sample", "parse", f"unexpected content in {path}: {text[:80]!r}"
            ) from None

    def _cpus(self, g: _Group) -> int:
        """CPUs the group may use: its nearest cpuset (self or ancestor), else cpu_count."""
        ranges = self._cpu_ranges(g)
        return count_cpus(ranges) if ranges else _all_cpus()

    def _cpu_ranges(self, g: _Group) -> tuple[tuple[int, int], ...] | None:
        """The CPUs of the group's nearest cpuset (self or ancestor); None when none is found."""
        assert self._layout is not None
        return _group_cpu_ranges(self._layout, g.rel)


class _ThrottlingCollector(Collector):
    """viresad_domain_cfs_*: the counters the backend's last poll read (the scrape reads
    no file)."""

    def __init__(self, backend: CgroupBackend) -> None:
        self._backend = backend

    def collect(self) -> Iterator[CounterMetricFamily]:
        families = (
            CounterMetricFamily(
                "viresad_domain_cfs_periods",
                "CFS enforcement periods (cgroup backend).",
                labels=["domain"],
            ),
            CounterMetricFamily(
                "viresad_domain_cfs_throttled_periods",
                "CFS periods in which the domain was throttled (cgroup backend).",
                labels=["domain"],
            ),
            CounterMetricFamily(
                "viresad_domain_cfs_throttled_seconds",
                "Time the domain's tasks spent throttled (cgroup backend).",
                labels=["domain"],
            ),
        )
        for ref, t in self._backend._throttling():
            for family, value in zip(
                families, (t.nr_periods, t.nr_throttled, t.throttled_s), strict=True
            ):
                family.add_metric([ref.name], value)
        yield from (f for f in families if f.samples)


def _all_cpus() -> int:
    return max(1, os.cpu_count() or 1)


def _group_cpu_ranges(
    layout: CgroupLayout, rel: PurePosixPath
) -> tuple[tuple[int, int], ...] | None:
    if layout.cpuset is None:
        return None
    files: tuple[str, ...] = ("cpuset.cpus.effective",)
    if layout.version == 1:
        files = ("cpuset.effective_cpus", "cpuset.cpus")
    parts = rel.parts
    for depth in range(len(parts), -1, -1):
        directory = layout.cpuset.joinpath(*parts[:depth])
        for file in files:
            try:
                ranges = cpu_ranges(_read(directory / file))
            except (OSError, ValueError):
                continue
            if ranges:
                return ranges
    return None


# ---------------------------------------------------------------------- testbed helpers


def _group_paths(config: CgroupConfig, operation: str) -> tuple[CgroupLayout, list[PurePosixPath]]:
    layout = detect_layout(config.root, operation)
    try:
        rels = [_relative(rel) for _, rel in config.domains]
    except ValueError as exc:
        raise BackendError(operation, "parse", str(exc)) from None
    return layout, rels


def _enable_cpu(directory: Path, operation: str) -> None:
    """v2: make the cpu controller available to the children of `directory`."""
    controllers = directory / "cgroup.controllers"
    subtree = directory / "cgroup.subtree_control"
    try:
        if "cpu" not in _read(controllers).split():
            raise BackendError(
                operation, "unsupported", f"the cpu controller is not available in {directory}"
            )
        if "cpu" not in _read(subtree).split():
            _write(subtree, "+cpu")
    except OSError as exc:
        raise _error(operation, exc, "write", f"cannot enable +cpu in {subtree}") from None


def create_groups(config: CgroupConfig) -> tuple[Path, ...]:
    """mkdir the configured groups (and missing parents) under both v1 controllers, or in v2
    with `+cpu` enabled in each parent's `cgroup.subtree_control` (the root's included)
    where it is not yet.

    Returns the directories created, in creation order. On failure the ones created so
    far are removed again and a BackendError(operation="create_groups") is raised.
    """
    op = "create_groups"
    layout, rels = _group_paths(config, op)
    created: list[Path] = []
    try:
        for rel in rels:
            for mount in layout.mounts:
                directory = mount
                for part in rel.parts:
                    if layout.version == 2:
                        _enable_cpu(directory, op)
                    directory = directory / part
                    if directory.is_dir():
                        continue
                    try:
                        os.mkdir(directory)
                    except OSError as exc:
                        raise _error(op, exc, "write", f"cannot mkdir {directory}") from None
                    created.append(directory)
    except BackendError:
        with contextlib.suppress(BackendError):
            _remove_dirs(layout, created, op)
        raise
    return tuple(created)


def remove_groups(config: CgroupConfig, created: Iterable[Path] | None = None) -> None:
    """Remove the configured groups (or exactly the `created` directories returned by
    `create_groups`), deepest first, after moving their processes to the parent group's
    `cgroup.procs` (or the nearest ancestor that takes them). Every directory is tried;
    then the first failure is raised as BackendError(operation="remove_groups")."""
    op = "remove_groups"
    layout, rels = _group_paths(config, op)
    if created is None:
        targets = [mount / rel for rel in rels for mount in layout.mounts]
    else:
        targets = [Path(d) for d in created]
    _remove_dirs(layout, targets, op)


@contextlib.contextmanager
def managed_groups(config: CgroupConfig) -> Iterator[tuple[Path, ...]]:
    """Create the configured groups for a `with` block; remove the ones it created after
    it, whatever happens (groups that already existed are left alone)."""
    created = create_groups(config)
    try:
        yield created
    finally:
        remove_groups(config, created)


def move_pid(config: CgroupConfig, name: str, pid: int) -> None:
    """Put process `pid` (its whole thread group) into domain `name`'s group: its
    `cgroup.procs` in both v1 controllers (capped AND measured), or the v2 group."""
    op = "move_pid"
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        raise ValueError(f"pid must be a positive int, got {pid!r}")
    layout = detect_layout(config.root, op)
    rel = dict(config.domains).get(name)
    if rel is None:
        raise BackendError(op, "not_found", f"{name!r} is not a configured cgroup")
    try:
        path = _relative(rel)
    except ValueError as exc:
        raise BackendError(op, "parse", str(exc)) from None
    for mount in layout.mounts:
        procs = mount / path / "cgroup.procs"
        try:
            _write(procs, str(pid))
        except OSError as exc:
            raise _error(op, exc, "write", f"cannot move pid {pid} to {procs}") from None


def _under_mount(layout: CgroupLayout, directory: Path) -> Path | None:
    """The mount `directory` is strictly below, or None (the root group or elsewhere)."""
    for mount in layout.mounts:
        if directory != mount and directory.is_relative_to(mount) and ".." not in directory.parts:
            return mount
    return None


def _evacuate(directory: Path, mount: Path, operation: str) -> None:
    """Move every process of `directory` to its parent, or the nearest ancestor taking it."""
    for _ in range(50):  # processes forked meanwhile land here too: repeat until empty
        try:
            pids = _read(directory / "cgroup.procs").split()
        except OSError as exc:
            if exc.errno in _GONE:
                return
            raise _error(operation, exc, "read", f"cannot read {directory}/cgroup.procs") from None
        if not pids:
            return
        for pid in pids:
            target = directory.parent
            while True:
                try:
                    _write(target / "cgroup.procs", pid)
                    break
                except OSError as exc:
                    if exc.errno == errno.ESRCH:
                        break  # exited meanwhile
                    if exc.errno in (errno.EBUSY, errno.EOPNOTSUPP) and target != mount:
                        target = target.parent  # v2: an inner group may not hold processes
                        continue
                    what = f"cannot move pid {pid} to {target}/cgroup.procs"
                    raise _error(operation, exc, "write", what) from None
    raise BackendError(operation, "write", f"{directory} keeps gaining processes")


def _remove_dirs(layout: CgroupLayout, directories: Iterable[Path], operation: str) -> None:
    first: BackendError | None = None
    ordered = sorted(set(directories), key=lambda d: len(d.parts), reverse=True)
    for directory in ordered:
        mount = _under_mount(layout, directory)
        if mount is None:
            first = first or BackendError(
                operation, "identity", f"{directory} is not a group below {layout.mounts}"
            )
            continue
        if not directory.is_dir():
            continue
        try:
            _evacuate(directory, mount, operation)
            _rmdir(directory, operation)
        except BackendError as exc:
            first = first or exc
    if first is not None:
        raise first


def _rmdir(directory: Path, operation: str) -> None:
    deadline = time.monotonic() + 2.0
    while True:
        try:
            os.rmdir(directory)
            return
        except FileNotFoundError:
            return
        except OSError as exc:
            # EBUSY: a task is still on its way out (exiting, being moved); wait a little.
            if exc.errno == errno.EBUSY and time.monotonic() < deadline:
                time.sleep(0.02)
                continue
            raise _error(operation, exc, "write", f"cannot rmdir {directory}") from None


# --- registration --------------------------------------------------------------------------


def _parse_domains(chk: Check, raw: Any, path: Path_) -> tuple[tuple[str, str], ...]:
    doms = chk.mapping(raw, path, tuple(raw) if isinstance(raw, dict) else ())
    return tuple(
        (name, rel)
        for name, rel in doms.items()
        if chk.typed(rel, (*path, name), "str") is not None
    )


def _parse(chk: Check, raw: Any, path: Path_) -> CgroupConfig:
    sec = chk.mapping(raw, path, field_names(CgroupConfig))
    values = chk.declared(CgroupConfig, sec, path)
    if "domains" in sec:
        values["domains"] = _parse_domains(chk, sec["domains"], (*path, "domains"))
    section = CgroupConfig(**values)
    chk.report(path, config_problems(section))
    return section


def _create(config: Config) -> tuple[CgroupBackend, Clock]:
    section: CgroupConfig = config.section("cgroup")
    return CgroupBackend(section, sample_period_s=config.sample_period), RealClock()


def _check(config: Config) -> list[str]:
    """The controllers are mounted at the root; the groups exist (else they are picked up
    when created)."""
    section: CgroupConfig = config.section("cgroup")
    try:
        layout = detect_layout(section.root, "check")
    except BackendError as exc:
        return [f"{config.source}: cgroup.root: {exc.message}"]
    return [
        f"{config.source}: cgroup.domains.{name}: no group {mount / rel} (yet)"
        for name, rel in section.domains
        for mount in layout.mounts
        if not (mount / rel).is_dir()
    ]


register(BackendSpec("cgroup", CgroupConfig, parse=_parse, create=_create, check=_check))
