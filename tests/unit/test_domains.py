"""Domain identity and per-interval accumulation (domains.py), without a loop."""

import numpy as np
import pytest

from viresad.backends.base import DomainInfo, DomainRef, Frame, Poll, Throttling
from viresad.domains import DomainTracker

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
