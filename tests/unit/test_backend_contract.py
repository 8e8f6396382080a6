"""The Backend protocol (viresad/backends/base.py), promise by promise, for every backend.

Each test runs against xen (the mock xl/xentop of tests/support/mock_xen), fake, cgroup
(v1 and v2 trees under tmp_path) and libvirt (the stand-in tests/support/fake_libvirt.py),
each built as the daemon builds it: a configuration through `config.build`, then the
registered factory. A backend's own behaviour (exact xl argv, the simulation, kernel file
formats) is tested in its own module; what every backend owes the loop is tested here, once.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.metrics_core import Metric
from support import fake_libvirt
from support.cgroup_tree import Tree
from support.paths import MOCK_XEN
from support.xen_host import EVIL, EXCLUDED, LONG, WEB, MockXenHost

from viresad import backends
from viresad.backends.base import Backend, BackendError, DomainInfo, DomainRef, Poll, Throttling
from viresad.config import build

POLL_DEADLINE_S = 30.0  # a generous bound for real-time backends: only a hang reaches it
CAP_PCT = 50  # within every target's limit (one vCPU at least)


@dataclass
class Harness:
    """One backend and what the contract needs to know of its host."""

    backend: Backend
    names: frozenset[str]  # every domain the backend must list
    target: str  # a domain the tests may cap
    advance: Callable[[], None]  # let at least one sampling period pass on the host
    host_cpus: float  # what Poll.host_cpus must say on this host once started
    counts_throttling: bool = False  # Poll.throttling non-empty once counters exist


def create(settings: dict[str, Any], period_s: float) -> tuple[Backend, Callable[[], None]]:
    """The backend of `settings` from its registered factory, and a step of `period_s` on
    the clock it runs on."""
    config = build(settings, "contract")
    backend, clock = backends.get(config.backend).create(config)
    assert backend.name == config.backend

    def advance() -> None:
        clock.sleep_until(clock.now() + period_s, threading.Event())

    return backend, advance


def xen_harness(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Harness:
    host = MockXenHost(tmp_path)
    for key, value in host.env.items():  # xl and xentop inherit it
        monkeypatch.setenv(key, value)
    xen = {"xl": str(MOCK_XEN / "xl"), "xentop": str(MOCK_XEN / "xentop")}
    # the mock xentop's frames come every 0.25 s whatever its -d
    backend, advance = create({"backend": "xen", "xen": xen}, period_s=0.3)
    names = frozenset({"Domain-0", WEB, EVIL, EXCLUDED, LONG})  # not the nameless domain
    cpus = sum(pool["cpus"] for pool in host.state["pools"].values())  # xl info's nr_cpus
    return Harness(backend, names, WEB, advance, host_cpus=cpus)


def fake_harness(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Harness:
    domains = {
        name: {"vcpus": 1, "demand": {"model": "constant", "pct": pct}}
        for name, pct in (("web", 40), ("db", 20))
    }
    fake = {"speedup": 100, "seed": 3, "domains": domains}  # a virtual second: 10 ms
    backend, advance = create({"backend": "fake", "fake": fake}, period_s=1.0)
    # one pCPU per vCPU: Domain-0's and the two guests'
    return Harness(backend, frozenset({"Domain-0", "web", "db"}), "web", advance, host_cpus=3)


def cgroup_harness(version: int) -> Callable[[Path, pytest.MonkeyPatch], Harness]:
    groups = {"web": "machine.slice/web", "db": "machine.slice/db"}

    def make(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Harness:
        tree = Tree(tmp_path / "cg", version)
        for rel in groups.values():
            tree.add(rel)
        cgroup = {"root": str(tree.root), "domains": groups}
        settings = {"backend": "cgroup", "cgroup": cgroup, "sample_period": 0.25, "interval": 1}
        backend, sleep = create(settings, period_s=0.3)
        ticks = [0]

        def advance() -> None:  # 0.3 CPU-s per tick, throttled in one period of ten
            ticks[0] += 1
            k = ticks[0]
            for rel in groups.values():
                tree.usage(rel, k * 300_000_000, periods=10 * k, throttled=k, t_ns=k * 1_000_000)
            sleep()

        cpus = os.cpu_count() or 1  # the tree has no cpuset: the groups may use every CPU
        return Harness(
            backend, frozenset(groups), "web", advance, host_cpus=cpus, counts_throttling=True
        )

    return make


def libvirt_harness(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Harness:
    host = fake_libvirt.FakeHost()  # libvirt-python's calls, on the real clock
    host.run("web", 40)
    host.run("db", 150, vcpus=2)
    monkeypatch.setitem(sys.modules, "libvirt", fake_libvirt.module(host))
    settings = {"backend": "libvirt", "sample_period": 0.25, "interval": 1}
    backend, advance = create(settings, period_s=0.3)
    return Harness(backend, frozenset({"web", "db"}), "web", advance, host_cpus=host.cpus)


HARNESSES = {
    "xen": xen_harness,
    "fake": fake_harness,
    "cgroup-v1": cgroup_harness(1),
    "cgroup-v2": cgroup_harness(2),
    "libvirt": libvirt_harness,
}


def test_every_registered_backend_is_covered() -> None:
    assert {name.partition("-")[0] for name in HARNESSES} == set(backends.names())


@pytest.fixture(params=list(HARNESSES))
def harness(request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    h = HARNESSES[request.param](tmp_path, monkeypatch)
    yield h
    h.backend.close()


@pytest.fixture
def started(harness: Harness) -> Iterator[Harness]:
    harness.backend.start()
    yield harness


def polls_until(h: Harness, done: Callable[[list[Poll]], bool]) -> list[Poll]:
    """Advance and poll until `done(polls)`; a virtual clock needs a few rounds, xen real time."""
    polls: list[Poll] = []
    deadline = time.monotonic() + POLL_DEADLINE_S
    while not done(polls):
        assert time.monotonic() < deadline, f"no such poll within {POLL_DEADLINE_S} s: {polls}"
        h.advance()
        polls.append(h.backend.poll())
    return polls


def sampled(name: str) -> Callable[[list[Poll]], bool]:
    return lambda polls: any(
        r.name == name for p in polls for f in p.frames for r, _ in f.usage_pct
    )


def ref_of(h: Harness) -> DomainRef:
    return next(d.ref for d in h.backend.poll().domains if d.ref.name == h.target)


def test_poll_before_start_has_no_frames(harness: Harness) -> None:
    poll = harness.backend.poll()
    assert isinstance(poll, Poll) and poll.frames == ()


def test_poll_lists_every_domain_and_samples_known_domains_only(started: Harness) -> None:
    polls = polls_until(started, lambda ps: len(ps) >= 3 and sampled(started.target)(ps))
    last_time_s = -math.inf
    first = {d.ref for d in polls[0].domains}
    for poll in polls:
        assert isinstance(poll, Poll) and isinstance(poll.domains, tuple)
        assert all(isinstance(d, DomainInfo) for d in poll.domains)
        refs = [d.ref for d in poll.domains]
        assert len(set(refs)) == len(refs)
        assert {r.name for r in refs} == started.names
        assert set(refs) == first  # nothing changed on the host: the same instances
        assert all(isinstance(d.max_vcpus, int) and d.max_vcpus >= 1 for d in poll.domains)
        for frame in poll.frames:
            assert frame.time_s >= last_time_s
            last_time_s = frame.time_s
            assert {r for r, _ in frame.usage_pct} <= set(refs)
            assert all(math.isfinite(pct) and pct >= 0 for _, pct in frame.usage_pct)


def test_set_cap_is_read_back_and_remove_cap_reads_zero(started: Harness) -> None:
    backend = started.backend
    ref = ref_of(started)
    caps = backend.read_caps()
    assert set(caps) <= {d.ref for d in backend.poll().domains} and ref in caps
    assert all(isinstance(c, int) and c >= 0 for c in caps.values())
    backend.set_cap(ref, CAP_PCT)
    assert backend.read_caps()[ref] == CAP_PCT
    backend.remove_cap(ref)
    assert backend.read_caps()[ref] == 0


def test_set_cap_on_an_unknown_or_stale_ref_raises_and_writes_nothing(started: Harness) -> None:
    backend = started.backend
    ref = ref_of(started)
    before = backend.read_caps()
    for bad in (DomainRef("no-such-domain", 4242), DomainRef(ref.name, ref.domid + 1000)):
        with pytest.raises(BackendError) as info:
            backend.set_cap(bad, CAP_PCT)
        assert (info.value.operation, info.value.kind) in {
            ("set_cap", "not_found"),
            ("set_cap", "identity"),
        }
    assert backend.read_caps() == before


def test_drain_errors_is_a_list_and_empty_on_a_healthy_host(started: Harness) -> None:
    polls_until(started, sampled(started.target))
    errors = started.backend.drain_errors()
    assert isinstance(errors, list) and errors == []


def test_throttling_is_a_tuple_of_known_domains(started: Harness) -> None:
    polls = polls_until(started, lambda ps: len(ps) >= 2 and sampled(started.target)(ps))
    for poll in polls:
        assert isinstance(poll.throttling, tuple)
        known = {d.ref for d in poll.domains}
        for ref, counters in poll.throttling:
            assert ref in known and isinstance(counters, Throttling)
    counted = {r.name for r, _ in polls[-1].throttling}
    assert counted == (started.names if started.counts_throttling else set())


def test_host_cpus_are_reported_as_a_positive_count(started: Harness) -> None:
    polls = polls_until(started, lambda ps: len(ps) >= 2 and sampled(started.target)(ps))
    for poll in polls:
        cpus = poll.host_cpus
        assert cpus is None or (isinstance(cpus, float) and math.isfinite(cpus) and cpus >= 1)
    assert polls[-1].host_cpus == started.host_cpus


def test_collectors_export_in_a_registry(started: Harness) -> None:
    polls_until(started, lambda ps: len(ps) >= 2)
    collectors = started.backend.collectors()
    assert isinstance(collectors, tuple)
    registry = CollectorRegistry()
    for collector in collectors:
        registry.register(collector)
        assert all(isinstance(m, Metric) for m in collector.collect())
    text = generate_latest(registry).decode()
    if started.counts_throttling:  # its series carry the domain names
        assert all(f'domain="{name}"' in text for name in started.names)


def test_close_twice_is_safe_and_ends_sampling_for_good(started: Harness) -> None:
    polls_until(started, sampled(started.target))
    started.backend.close()
    started.backend.close()
    started.advance()
    assert started.backend.poll().frames == ()
    with pytest.raises(RuntimeError):
        started.backend.start()
