"""The control loop against a scripted backend: what is written, to whom, and when."""

import math
import threading

import pytest
from support.guard_off import guard_off
from support.scripted import ScriptedBackend, interval

from viresad.backends.base import BackendError
from viresad.clock import ManualClock
from viresad.config import Config, build
from viresad.loop import ControlLoop
from viresad.metrics import Metrics


def make(config: Config | None = None):
    clock = ManualClock()
    backend = ScriptedBackend(clock)
    cfg = guard_off(config or Config())  # the paper's arithmetic on flat scripted usage
    loop = ControlLoop(cfg, backend, clock, Metrics(process=False))
    return loop, backend, clock


def test_caps_follow_usage_and_dom0_is_never_touched():
    loop, be, clock = make()
    dom0 = be.add("Domain-0", 0, 50.0, vcpus=2)
    web = be.add("web", 3, 40.0)
    loop.start()
    interval(loop, clock, 6)
    assert all(ref != dom0 for _, ref, _ in be.calls)
    assert be.caps[web] == round(40 / 0.8)
    assert be.caps[dom0] == 0
    # written only when it changed: the last intervals at steady usage wrote nothing new
    n = len(be.calls)
    interval(loop, clock, 3)
    assert len(be.calls) == n


def test_nothing_is_controlled_before_samples():
    loop, be, clock = make()
    be.add("web", 3, 40.0)
    be.missing.add("web")
    loop.start()
    interval(loop, clock, 3)
    assert be.calls == []


def test_excluded_and_dry_run():
    cfg = build({"exclude": ["db"], "dry_run": True}, "t")
    loop, be, clock = make(cfg)
    be.add("web", 3, 40.0)
    be.add("db", 4, 40.0)
    loop.start()
    snap = interval(loop, clock, 4)
    assert be.calls == []
    assert [d.name for d in snap.domains] == ["web"]
    assert snap.domains[0].cap_pct == 50  # exported as if written
    assert (
        loop.metrics.registry.get_sample_value("viresad_cap_writes_total", {"result": "dry_run"})
        >= 1
    )


def test_reload_out_of_dry_run_writes_the_caps_it_had_only_computed():
    """The would-be caps of a dry run were never written: leaving it must write them."""
    loop, be, clock = make(build({"dry_run": True, "controller": {"filter": "last"}}, "t"))
    web = be.add("web", 3, 40.0)
    loop.start()
    assert interval(loop, clock, 4).domains[0].cap_pct == 50
    assert be.calls == []
    loop.apply_config(guard_off(build({"controller": {"filter": "last"}}, "t")))
    interval(loop, clock, 2)  # filters restart at a_max, then usage / c = 50 again
    assert be.caps[web] == 50
    assert ("set", web, 50) in be.calls


def test_missing_measurement_keeps_cap_and_filter_state():
    loop, be, clock = make()
    web = be.add("web", 3, 40.0)
    loop.start()
    snap = interval(loop, clock, 3)
    before = snap.domains[0]
    be.missing.add("web")
    be.usage[web] = 90.0  # not seen: must not move anything
    snap = interval(loop, clock, 2)
    assert snap.domains[0] == before
    assert be.caps[web] == before.cap_pct


def test_reboot_starts_over_and_vanished_domain_is_dropped():
    loop, be, clock = make()
    old = be.add("web", 3, 40.0)
    loop.start()
    interval(loop, clock, 3)
    be.remove(old)
    new = be.add("web", 9, 40.0)  # same name, new domid
    snap = interval(loop, clock, 1)
    assert snap.domains[0].domid == 9
    # fresh filter: prediction from x0 = a_max with the first gain, not the converged one
    big_l = math.exp(-((40 - 100) ** 2) / (2 * 100**2))  # mcckf's first step from x0 = 100
    assert snap.domains[0].gain == pytest.approx(big_l * 14 / (1 + big_l * 14))
    assert any(ref == new for _, ref, _ in be.calls)
    be.remove(new)
    snap = interval(loop, clock, 1)
    assert snap.domains == ()


def test_failed_write_keeps_old_cap_and_is_counted_and_retried():
    loop, be, clock = make()
    web = be.add("web", 3, 40.0)
    loop.start()
    be.fail_set_cap = 1
    interval(loop, clock, 1)
    m = loop.metrics.registry
    assert (
        m.get_sample_value(
            "viresad_backend_errors_total", {"operation": "set_cap", "kind": "exit_status"}
        )
        == 1
    )
    assert be.caps[web] == 0
    interval(loop, clock, 1)
    assert be.caps[web] > 0  # retried next interval


def test_cap_respects_vcpus_and_a_max():
    cfg = build({"controller": {"a_max": 400}}, "t")
    loop, be, clock = make(cfg)
    web = be.add("web", 3, 190.0, vcpus=2)
    loop.start()
    interval(loop, clock, 4)
    assert be.caps[web] == 200  # 190 / 0.8 > 100 x 2 vCPUs


def test_on_exit_restore_and_uncap():
    cfg = build({"on_exit": "restore"}, "t")
    loop, be, clock = make(cfg)
    web = be.add("web", 3, 40.0, cap=80)
    db = be.add("db", 4, 40.0, cap=0)
    loop.start()
    interval(loop, clock, 3)
    assert be.caps[web] != 80 and be.caps[db] != 0
    loop.on_exit()
    assert be.caps[web] == 80 and be.caps[db] == 0
    cfg = build({"on_exit": "uncap"}, "t")
    loop, be, clock = make(cfg)
    web = be.add("web", 3, 40.0, cap=80)
    loop.start()
    interval(loop, clock, 2)
    loop.on_exit()
    assert be.caps[web] == 0


def test_run_sleeps_to_deadlines_and_stops():
    loop, be, clock = make()
    be.add("web", 3, 40.0)
    loop.start()
    stop = threading.Event()
    seen = []
    loop.run(stop, seen.append, max_intervals=3)
    assert [s.interval for s in seen] == [1, 2, 3]
    assert clock.now() == pytest.approx(15.0)  # 3 intervals of 5 s, no drift


def test_mimo_group_is_stepped_jointly():
    cfg = build({"groups": {"app": {"domains": ["web", "db"], "filter": "kalman"}}}, "t")
    loop, be, clock = make(cfg)
    be.add("web", 3, 40.0)
    be.add("db", 4, 20.0)
    loop.start()
    snap = interval(loop, clock, 5)
    caps = {d.name: d.cap_pct for d in snap.domains}
    assert caps == {"web": 50, "db": 25}
    be.missing.add("db")  # a group with a member missing is not stepped
    before = interval(loop, clock, 1)
    assert before.domains == snap.domains


def test_min_cap_change_deadband():
    cfg = build({"min_cap_change": 5, "controller": {"filter": "last"}}, "t")
    loop, be, clock = make(cfg)
    web = be.add("web", 3, 40.0)
    loop.start()
    interval(loop, clock, 1)
    assert be.caps[web] == 50
    be.usage[web] = 42.0  # 52.5 -> 52: a move of 2 < 5, not written
    interval(loop, clock, 1)
    assert be.caps[web] == 50
    be.usage[web] = 48.0  # 60: written
    interval(loop, clock, 1)
    assert be.caps[web] == 60


def test_hanging_tool_defers_writes_and_raises_first():
    loop, be, clock = make()
    refs = [be.add(f"g{i}", i + 1, 40.0 + i) for i in range(5)]
    loop.start()
    timeouts = []

    def hanging(domain, cap_pct):
        timeouts.append(domain)
        raise BackendError("set_cap", "timeout", "xl timed out", ("xl",))

    be.set_cap = hanging
    interval(loop, clock, 1)
    assert len(timeouts) == 1  # after one timeout the rest of the interval is deferred
    assert (
        loop.metrics.registry.get_sample_value("viresad_cap_writes_total", {"result": "deferred"})
        == 4
    )
    del be.set_cap  # the tool recovers: everything is written in the next interval
    interval(loop, clock, 1)
    assert all(be.caps[r] > 0 for r in refs)


def test_largest_rise_is_written_first():
    loop, be, clock = make(build({"controller": {"filter": "last"}}, "t"))
    low = be.add("low", 1, 20.0, cap=30)
    high = be.add("high", 2, 70.0, cap=30)
    loop.start()
    interval(loop, clock, 1)
    assert [ref for _, ref, _ in be.calls] == [high, low]


def test_migrating_domains_are_not_capped():
    loop, be, clock = make()
    be.add("web--incoming", 4, 40.0)
    be.add("web--migratedaway", 3, 40.0)
    loop.start()
    interval(loop, clock, 2)
    assert be.calls == []


def test_backend_refusal_and_internal_errors_do_not_stop_the_loop():
    loop, be, clock = make()
    web = be.add("web", 3, 40.0)
    loop.start()

    def refuse(domain, cap_pct):
        raise ValueError("refusing")

    be.set_cap = refuse
    interval(loop, clock, 1)
    m = loop.metrics.registry
    assert m.get_sample_value("viresad_cap_writes_total", {"result": "refused"}) == 1
    del be.set_cap
    polls = {"n": 0}
    real_poll = be.poll

    def broken_poll():
        polls["n"] += 1
        if polls["n"] <= 3:
            raise RuntimeError("a bug")
        return real_poll()

    be.poll = broken_poll
    stop = threading.Event()
    loop.run(stop, max_intervals=loop.interval_index + 2)
    assert (
        m.get_sample_value(
            "viresad_backend_errors_total", {"operation": "loop", "kind": "internal"}
        )
        == 3
    )
    assert be.caps[web] == 50


def test_an_interval_longer_than_the_interval_is_counted_not_skipped_silently(caplog):
    loop, be, clock = make()
    be.add("web", 3, 40.0)
    loop.start()
    real_poll = be.poll
    calls = {"n": 0}

    def slow_poll():
        calls["n"] += 1
        if calls["n"] == 7:
            clock.advance(12.0)  # this poll took 12 s: more than two intervals
        return real_poll()

    be.poll = slow_poll
    seen = []
    with caplog.at_level("WARNING", logger="viresad.loop"):
        loop.run(threading.Event(), seen.append, max_intervals=6)
    late = loop.metrics.registry.get_sample_value("viresad_late_ticks_total")
    assert late == 12  # every missed 1-s deadline is counted
    assert any("late" in r.message for r in caplog.records)
    assert [s.interval for s in seen] == [1, 2, 3, 4, 5, 6]
    # back on the original grid: deadlines stay whole seconds from the start
    assert clock.now() == pytest.approx(round(clock.now()))


def test_backend_that_cannot_start_is_retried_not_fatal():
    loop, be, clock = make()
    web = be.add("web", 3, 40.0)
    attempts = {"n": 0}

    def failing_start():
        attempts["n"] += 1
        if attempts["n"] < 4:
            raise BackendError("list", "exit_status", "cannot init xl context", ("xl",), 1)

    be.start = failing_start
    assert loop.start() is False
    interval(loop, clock, 3)
    assert attempts["n"] == 4
    assert be.caps[web] == 50
    assert (
        loop.metrics.registry.get_sample_value(
            "viresad_backend_errors_total", {"operation": "list", "kind": "exit_status"}
        )
        == 3
    )
