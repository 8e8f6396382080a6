"""The one small interface every hypervisor backend implements.

Data flows one way: a backend is polled for CPU samples and told caps; it never
sees the filters. Units: usage and caps are percent of ONE physical CPU
(100 = one pCPU), as Xen caps and xentop's CPU(%) are.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from prometheus_client.registry import Collector


@dataclass(frozen=True, order=True)
class DomainRef:
    """Identity of one running domain instance: a reboot keeps the name, not the domid."""

    name: str
    domid: int


@dataclass(frozen=True)
class DomainInfo:
    ref: DomainRef
    max_vcpus: int  # the cap may not exceed 100 * max_vcpus


@dataclass(frozen=True)
class Frame:
    """One sampling period's CPU usage of every domain that has a valid sample."""

    time_s: float  # backend clock (monotonic seconds) at the end of the period
    usage_pct: tuple[tuple[DomainRef, float], ...]
    # Optional per-domain mean response time (the fake backend's model), seconds.
    response_time_s: tuple[tuple[DomainRef, float], ...] = ()


@dataclass(frozen=True)
class Throttling:
    """CFS bandwidth counters of one domain, cumulative since its group was created."""

    nr_periods: int  # enforcement periods that elapsed with runnable tasks
    nr_throttled: int  # of those, periods in which the domain was throttled
    throttled_s: float  # total time its tasks spent throttled
    time_s: float  # backend clock when read


@dataclass(frozen=True)
class Poll:
    """What a backend learned since the previous poll."""

    domains: tuple[DomainInfo, ...]  # every domain known to exist now (Domain-0 included)
    frames: tuple[Frame, ...] = ()  # valid frames since the previous poll, oldest first
    # Latest throttling counters per domain, for backends that count it (cgroup); empty
    # for those that do not (Xen, fake): the loop then treats throttling as unknown.
    throttling: tuple[tuple[DomainRef, Throttling], ...] = ()
    # Physical CPUs the guests share (xl info's nr_cpus, libvirt's node CPUs, the groups'
    # cpusets); None where the backend does not know it, or its last read failed.
    host_cpus: float | None = None


@dataclass
class BackendError(Exception):
    """A hypervisor tool failed. `operation` and `kind` label the error metric.

    kind: spawn, timeout, exit_status, parse, bad_row (one row of a listing skipped, the
    others used), identity (the domain is not certainly the one meant), not_found,
    unsupported (a scheduler without caps), read, write, permission.
    """

    operation: str  # e.g. "list", "sample", "poll", "set_cap", "read_caps"
    kind: str
    message: str
    command: tuple[str, ...] = ()
    exit_code: int | None = None
    stderr: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        super().__init__(self.message)

    def __str__(self) -> str:
        where = f" ({' '.join(self.command)})" if self.command else ""
        code = f" exit {self.exit_code}" if self.exit_code is not None else ""
        err = f": {self.stderr.strip()[:300]}" if self.stderr.strip() else ""
        return f"{self.operation}/{self.kind}{where}{code}: {self.message}{err}"


class Backend(Protocol):
    """A hypervisor (or cgroup tree, or simulation) seen as domains with CPU caps."""

    name: str

    def start(self) -> None:
        """Start sampling (spawn long-running children, read the first state)."""

    def poll(self) -> Poll:
        """Return what arrived since the previous poll; never blocks for long."""

    def read_caps(self) -> dict[DomainRef, int]:
        """Current cap of every domain, percent of one pCPU (0 = uncapped)."""

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        """Write one cap. Raises BackendError; the caller has validated cap_pct."""

    def drain_errors(self) -> list[BackendError]:
        """Errors the backend handled itself since the last call (restarts, bad rows)."""

    def remove_cap(self, domain: DomainRef) -> None:
        """Remove a domain's cap (Xen cap 0). Only for on_exit: restore/uncap."""

    def collectors(self) -> tuple[Collector, ...]:
        """The backend's own /metrics series (the daemon registers them); often none."""

    def close(self) -> None:
        """Stop children and release resources; safe to call twice."""


class HostCpus:
    """The host's CPU count as a backend that must ask a tool for it keeps it: read at the
    first `poll`, again every `EVERY_POLLS` polls (CPUs are seldom hot-plugged, and each
    read is one more tool call), and `RETRY_POLLS` polls after a failed read, which leaves
    the count unknown (None) until a read succeeds."""

    EVERY_POLLS = 60
    RETRY_POLLS = 5

    def __init__(self, read: Callable[[], float]) -> None:
        self._read = read
        self.value: float | None = None
        self._wait = 0  # polls left before the next read

    def poll(self, record: Callable[[BackendError], None]) -> float | None:
        """The count now, read first when due; a failed read goes to `record`."""
        if self._wait > 0:
            self._wait -= 1
            return self.value
        try:
            self.value = float(self._read())
        except BackendError as exc:
            self.value = None
            self._wait = self.RETRY_POLLS
            record(exc)
        else:
            self._wait = self.EVERY_POLLS
        return self.value
