"""A churn-and-faults soak of the control loop on the fake backend, with invariant checks.

Shared by tests/integration/test_soak.py (a short run) and benchmarks/reliability.py (the
long run whose figures docs/operating.md records). Time is a ManualClock: nothing here sleeps.
"""

from __future__ import annotations

import random
from collections import Counter
from dataclasses import dataclass, field

import psutil

from viresad.backends.base import DomainRef
from viresad.backends.fake import DemandConfig, FakeBackend, FakeConfig, FakeDomainConfig
from viresad.clock import ManualClock
from viresad.config import Config, build
from viresad.loop import ControlLoop
from viresad.metrics import Metrics

WEIRD_NAMES = (
    "web 1",
    "db;rm -rf /",
    "$(reboot)",
    "`id`",
    'quote\'d "x"',
    "домен-κ-名前",
    "n" * 64,
    "tab\tname",
    "--help",
    "-c",
    "x--migratedaway",
    "y--incoming",
)
MODELS = (
    DemandConfig(model="constant", pct=35.0),
    DemandConfig(model="sine", pct=50.0, amplitude_pct=30.0, period_s=90.0),
    DemandConfig(model="wl1"),
    DemandConfig(model="wl2"),
    DemandConfig(model="step", pct=15.0, step_pct=80.0, at_s=200.0),
)
# No read_caps fault: it runs once, at start, so one injected later would never fire.
FAULTS = (
    ("poll", "exit_status"),
    ("poll", "timeout"),
    ("poll", "parse"),
    ("set_cap", "exit_status"),
    ("set_cap", "timeout"),
    ("set_cap", "not_found"),
)


@dataclass
class SoakReport:
    domain_intervals: int = 0
    intervals: int = 0
    faults: Counter = field(default_factory=Counter)
    churn: Counter = field(default_factory=Counter)
    writes_checked: int = 0
    violations: list[str] = field(default_factory=list)
    crashes: int = 0
    recoveries: int = 0
    recoveries_within_one_interval: int = 0
    rss_mb: list[float] = field(default_factory=list)


def _spec(rng: random.Random, name: str) -> FakeDomainConfig:
    vcpus = rng.choice((1, 1, 2, 4))
    return FakeDomainConfig(name=name, vcpus=vcpus, demand=rng.choice(MODELS), noise_pct=3.0)


def run_soak(
    domains: int = 1000, intervals: int = 100, seed: int = 1, fault_every: int = 7
) -> SoakReport:
    rng = random.Random(seed)
    names = [f"guest-{i:05d}" for i in range(domains - len(WEIRD_NAMES))] + list(WEIRD_NAMES)
    fake = FakeConfig(speedup=1.0, seed=seed, domains=tuple(_spec(rng, n) for n in names))
    excluded = names[:3]
    config: Config = build(
        {
            "exclude": excluded,
            "controller": {"a_max": 400, "a_min": 10},
            "domains": {names[5]: {"filter": "hinf", "a_max": 150}},
            "groups": {"app": {"domains": names[6:8], "filter": "kalman"}},
        },
        "soak",
    )
    config = config.with_sections(fake=fake)
    clock = ManualClock()
    backend = FakeBackend(fake, clock, sample_period_s=config.sample_period)
    report = SoakReport()
    real_set_cap = backend.set_cap

    def checked_set_cap(domain: DomainRef, cap_pct: int) -> None:
        report.writes_checked += 1
        p = config.effective_params(domain.name)
        problems = []
        if domain.domid == 0 or domain.name == "Domain-0":
            problems.append("Domain-0")
        if domain.name in config.exclude:
            problems.append("excluded")
        if domain.name.endswith(("--incoming", "--migratedaway")):
            problems.append("migrating")
        if isinstance(cap_pct, bool) or not isinstance(cap_pct, int):
            problems.append("not an int")
        elif not (p.a_min <= cap_pct <= p.a_max):
            problems.append(f"outside [{p.a_min}, {p.a_max}]")
        try:
            current = backend.domain_ref(domain.name)
        except KeyError:
            current = None
        if current is not None and current != domain:
            problems.append(f"stale identity (now {current.domid})")
        elif current is not None:
            vcpus = backend.domain_stats(domain.name).vcpus
            if isinstance(cap_pct, int) and cap_pct > 100 * vcpus:
                problems.append(f"above 100 x {vcpus} vCPUs")
        if problems:
            report.violations.append(f"{domain} cap {cap_pct!r}: {', '.join(problems)}")
        real_set_cap(domain, cap_pct)

    backend.set_cap = checked_set_cap  # type: ignore[method-assign]
    loop = ControlLoop(config, backend, clock, Metrics(process=False))
    loop.start()
    live = list(names)
    next_id = 0
    faulted_at: int | None = None
    for k in range(intervals):
        # Churn: a few domains come, go, reboot or migrate in each interval.
        for _ in range(rng.randint(0, 3)):
            action = rng.choice(("add", "remove", "reboot", "migrate"))
            if action == "add":
                next_id += 1
                name = f"new-{next_id}"
                backend.add_domain(_spec(rng, name))
                live.append(name)
            elif action == "remove" and len(live) > 20:
                name = live.pop(rng.randrange(8, len(live)))
                backend.remove_domain(name)
            elif action == "reboot":
                backend.reboot_domain(rng.choice(live[8:]))
            elif action == "migrate":  # NAME--incoming appears, NAME goes, then renamed
                name = live.pop(rng.randrange(8, len(live)))
                backend.add_domain(_spec(rng, f"{name}--incoming"))
                backend.remove_domain(name)
                backend.remove_domain(f"{name}--incoming")
                backend.add_domain(_spec(rng, name))
                live.append(name)
            report.churn[action] += 1
        if fault_every and k % fault_every == fault_every - 1:
            op, kind = rng.choice(FAULTS)
            backend.inject_fault(op, kind, count=rng.randint(1, 3))
            report.faults[f"{op}/{kind}"] += 1
            faulted_at = k
        try:
            for _ in range(config.samples_per_interval):
                clock.advance(config.sample_period)
                loop.tick()
            snap = loop.control_step()
        except Exception as exc:  # the loop must never let one through
            report.crashes += 1
            report.violations.append(f"interval {k}: {exc!r}")
            continue
        report.intervals += 1
        report.domain_intervals += len(snap.domains)
        if faulted_at == k - 1:  # the interval after the one a fault was injected in
            report.recoveries += 1
            controllable = [n for n in live if n not in config.exclude]
            if snap.stepped >= 0.95 * len(controllable):
                report.recoveries_within_one_interval += 1
        for d in snap.domains:
            if d.name in config.exclude or d.domid == 0:
                report.violations.append(f"interval {k}: {d.name} reported as controlled")
        if k % max(1, intervals // 20) == 0:
            report.rss_mb.append(psutil.Process().memory_info().rss / 2**20)
    loop.on_exit()
    backend.close()
    return report
