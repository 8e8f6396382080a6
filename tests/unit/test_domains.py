"""Domain identity and per-interval accumulation (domains.py), without a loop."""

import numpy as np
import pytest
from support.guard_off import guard_off
from support.scripted import ScriptedBackend, interval

from viresad.backends.base import DomainInfo, DomainRef, Frame, Poll, Throttling
from viresad.caps import CapWriter, cap_problem, to_cap
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.domains import USAGE_TOLERANCE, DomainTracker, sample_problem
from viresad.filters.bank import DomainBank
from viresad.loop import ControlLoop
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FilterParams

WEB, DB = DomainRef("web", 3), DomainRef("db", 4)


def poll(*usage: tuple[DomainRef, float], throttling=(), rt=()) -> Poll:
    domains = tuple(DomainInfo(ref, 1) for ref, _ in usage)
    return Poll(domains, (Frame(0.0, usage, rt),), throttling)


def test_only_guests_outside_exclude_and_migration_are_controllable():
    t = DomainTracker(exclude={"backup"})
    assert t.controllable("web", 3)
    assert not t.controllable("Domain-0", 0)
    assert not t.controllable("backup", 5)
    assert not t.controllable("web--incoming", 6)
    assert not t.controllable("web--migratedaway", 3)


def test_samples_are_averaged_per_interval_and_cleared():
    t = DomainTracker()
    p = poll((WEB, 40.0), (DomainRef("Domain-0", 0), 90.0), rt=((WEB, 0.5),))
    assert t.observe(p).samples == 1  # Domain-0's sample is not taken
    t.observe(poll((WEB, 60.0), rt=((WEB, 1.5),)))
    m = t.measured()
    assert m.names == ["web"] and m.usage_pct.tolist() == [50.0]
    assert t.response_time_s("web") == pytest.approx(1.0)
    t.end_interval()
    assert t.measured().names == [] and t.response_time_s("web") is None
    assert t.refs() == {WEB}  # identity outlives the interval


def test_restart_and_vanish_forget_the_old_instance():
    t = DomainTracker()
    t.observe(poll((WEB, 40.0), (DB, 20.0)))
    new_web = DomainRef("web", 9)
    observed = t.observe(poll((new_web, 30.0)))
    assert {i.ref for i in observed.forgotten} == {WEB, DB}
    m = t.measured()
    assert m.refs == [new_web] and m.usage_pct.tolist() == [30.0]  # old samples dropped


def test_a_sample_of_a_stale_instance_is_not_counted():
    t = DomainTracker()
    t.observe(poll((WEB, 40.0)))
    stale = Poll((DomainInfo(WEB, 1),), (Frame(0.0, ((DomainRef("web", 2), 99.0),)),))
    assert t.observe(stale).samples == 0


def test_a_new_exclude_list_forgets_the_domains_it_names():
    t = DomainTracker()
    t.observe(poll((WEB, 40.0), (DB, 20.0)))
    assert [i.ref for i in t.set_exclude({"db"})] == [DB]
    assert t.refs() == {WEB}


def test_throttled_share_is_per_interval_from_cumulative_counters():
    t = DomainTracker()
    t.observe(poll((WEB, 40.0), throttling=((WEB, Throttling(100, 10, 0.5, 0.0)),)))
    assert np.isnan(t.throttled_share([WEB])[0])  # no earlier reading: unknown, not zero
    t.observe(poll((WEB, 40.0), throttling=((WEB, Throttling(150, 30, 1.0, 4.0)),)))
    t.observe(poll((WEB, 40.0), throttling=((WEB, Throttling(200, 60, 1.5, 5.0)),)))
    assert t.throttled_share([WEB])[0] == pytest.approx(0.5)  # the latest counters count
    assert np.isnan(DomainTracker().throttled_share([WEB])[0])  # a backend without counters


def test_throttling_of_uncontrolled_domains_is_not_kept():
    t = DomainTracker(exclude={"db"})
    counters = Throttling(100, 10, 0.5, 0.0)
    t.observe(poll((WEB, 40.0), (DB, 20.0), throttling=((WEB, counters), (DB, counters))))
    t.throttled_share([WEB, DB])
    t.observe(poll((DB, 20.0), throttling=((DB, Throttling(200, 60, 1.0, 5.0)),)))
    assert np.isnan(t.throttled_share([WEB, DB])).all()


# --- one domain's absurd sample never touches another (issue 12) ---------------------------


@pytest.mark.parametrize(
    ("usage", "vcpus", "reason"),
    [
        (float("1" * 400 + ".0"), 1, "not_finite"),  # xentop's 400-digit CPU%: inf
        (float("nan"), 1, "not_finite"),
        (-0.5, 1, "negative"),
        (110.1, 1, "above_vcpus"),
        (221.0, 2, "above_vcpus"),
    ],
)
def test_an_implausible_sample_is_dropped_and_reported(usage, vcpus, reason):
    t = DomainTracker()
    p = Poll(
        (DomainInfo(WEB, vcpus), DomainInfo(DB, 1)),
        (Frame(0.0, ((WEB, usage), (DB, 20.0))),),
    )
    observed = t.observe(p)
    assert observed.samples == 1
    assert [(r.ref, r.reason) for r in observed.rejected] == [(WEB, reason)]
    m = t.measured()
    assert m.names == ["db"] and m.usage_pct.tolist() == [20.0]


@pytest.mark.parametrize(("usage", "vcpus"), [(0.0, 1), (100.0, 1), (109.9, 1), (219.0, 2)])
def test_plausible_samples_within_the_tolerance_are_kept(usage, vcpus):
    assert sample_problem(usage, vcpus) is None
    assert USAGE_TOLERANCE == 0.10


def _loop(usage_web: float):
    clock = ManualClock()
    be = ScriptedBackend(clock)
    loop = ControlLoop(guard_off(Config()), be, clock, Metrics(process=False))
    web = be.add("web", 3, 40.0)
    db = be.add("db", 4, 20.0, cap=50)
    loop.start()
    interval(loop, clock, 3)
    return loop, be, clock, web, db


def test_an_absurd_sample_of_one_guest_leaves_the_others_controlled():
    loop, be, clock, web, db = _loop(40.0)
    web_cap = be.caps[web]
    be.usage[web] = float("1" * 400 + ".0")
    be.usage[db] = 60.0
    snap = interval(loop, clock, 4)
    assert be.caps[db] == round(60 / 0.8)  # db followed its new usage
    assert be.caps[web] == web_cap  # web's cap stayed in force
    rejected = loop.metrics.registry.get_sample_value(
        "viresad_samples_rejected_total", {"reason": "not_finite"}
    )
    assert rejected == 4 * loop.config.samples_per_interval
    assert [d.name for d in snap.domains] == ["db", "web"]


def test_a_non_finite_usage_reaching_the_bank_is_not_stepped():
    bank = DomainBank(lambda _name: FilterParams())
    bank.step(["web", "db"], np.array([40.0, 20.0]))
    step = bank.step(["web", "db"], np.array([np.nan, 30.0]))
    assert step.names == ("db",) and np.isfinite(step.allocation).all()
    again = bank.step(["web", "db"], np.array([40.0, 30.0]))
    assert np.isfinite(again.allocation).all()


def test_an_overflowing_domain_starts_over_and_its_allocation_is_refused():
    params = FilterParams(filter="kalman", window=2, clamp_state=False, x0=0.0, a_max=1e308)
    bank = DomainBank(lambda _name: params)
    bank.step(["web", "db"], np.array([40.0, 20.0]))
    bank.step(["web", "db"], np.array([50.0, 25.0]))
    with np.errstate(all="ignore"):  # W = z^2 overflows for web only
        step = bank.step(["web", "db"], np.array([1.7e308, 30.0]))
    alloc = dict(zip(step.names, step.allocation, strict=True))
    assert np.isnan(alloc["web"]) and np.isfinite(alloc["db"])
    assert "not finite" in cap_problem(min(to_cap(alloc["web"], 20, 100), 100), 20, 100, 1)
    with np.errstate(all="raise"):  # web started over: its next step is clean
        nxt = bank.step(["web", "db"], np.array([40.0, 30.0]))
    assert np.isfinite(nxt.allocation).all()


@pytest.mark.parametrize("alloc", [float("nan"), float("inf"), float("-inf")])
def test_to_cap_never_raises_on_a_non_finite_allocation(alloc):
    cap = min(to_cap(alloc, 20, 100), 100)
    assert "not finite" in cap_problem(cap, 20, 100, 1)


def test_a_non_finite_allocation_keeps_the_cap_in_force_and_is_counted():
    metrics = Metrics(process=False)
    be = ScriptedBackend(ManualClock())
    web, db = be.add("web", 3, 0.0, cap=40), be.add("db", 4, 0.0, cap=40)
    w = CapWriter(be, metrics, ErrorLog(metrics))
    w.read_initial()
    infos = [DomainInfo(web, 1), DomainInfo(db, 1)]
    w.apply(Config(), infos, np.array([np.nan, 60.0]), [FilterParams()] * 2)
    assert be.caps == {web: 40, db: 60}
    refused = metrics.registry.get_sample_value("viresad_cap_writes_total", {"result": "refused"})
    assert refused == 1
