"""A backend of fixed per-domain usage that records every cap call, and a loop driver."""

from viresad.backends.base import BackendError, DomainInfo, DomainRef, Frame, Poll
from viresad.clock import ManualClock
from viresad.loop import ControlLoop


class ScriptedBackend:
    """Domains with a fixed usage each; records every cap call."""

    name = "scripted"

    def __init__(self, clock: ManualClock) -> None:
        self.clock = clock
        self.usage: dict[DomainRef, float] = {}
        self.vcpus: dict[DomainRef, int] = {}
        self.caps: dict[DomainRef, int] = {}
        self.calls: list[tuple[str, DomainRef, int]] = []
        self.missing: set[str] = set()  # domains without samples this poll
        self.fail_set_cap = 0

    def add(self, name: str, domid: int, usage: float, vcpus: int = 1, cap: int = 0):
        ref = DomainRef(name, domid)
        self.usage[ref], self.vcpus[ref], self.caps[ref] = usage, vcpus, cap
        return ref

    def remove(self, ref: DomainRef) -> None:
        del self.usage[ref], self.vcpus[ref], self.caps[ref]

    def start(self) -> None:
        pass

    def poll(self) -> Poll:
        domains = tuple(DomainInfo(r, self.vcpus[r]) for r in self.usage)
        rows = tuple((r, u) for r, u in self.usage.items() if r.name not in self.missing)
        return Poll(domains, (Frame(self.clock.now(), rows),))

    def read_caps(self) -> dict[DomainRef, int]:
        return dict(self.caps)

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        if self.fail_set_cap:
            self.fail_set_cap -= 1
            raise BackendError("set_cap", "exit_status", "boom", ("xl",), 1, "stderr text")
        self.calls.append(("set", domain, cap_pct))
        self.caps[domain] = cap_pct

    def drain_errors(self) -> list[BackendError]:
        return []

    def remove_cap(self, domain: DomainRef) -> None:
        self.calls.append(("remove", domain, 0))
        self.caps[domain] = 0

    def close(self) -> None:
        pass


def interval(loop: ControlLoop, clock: ManualClock, n: int = 1):
    for _ in range(n):
        for _ in range(loop.config.samples_per_interval):
            clock.advance(loop.config.sample_period)
            loop.tick()
        snap = loop.control_step()
    return snap
