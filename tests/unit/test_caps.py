"""Cap validation and the cap writer (caps.py) against a scripted backend."""

import pytest
from support.scripted import ScriptedBackend

from viresad.backends.base import DomainInfo
from viresad.caps import CapWriter, cap_problem, to_cap
from viresad.clock import ManualClock
from viresad.config import Config, build
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FilterParams

P = FilterParams(a_min=20, a_max=100)


def writer(**caps: int) -> tuple[CapWriter, ScriptedBackend, dict]:
    be = ScriptedBackend(ManualClock())
    refs = {name: be.add(name, i + 1, 0.0, cap=cap) for i, (name, cap) in enumerate(caps.items())}
    metrics = Metrics(process=False)
    w = CapWriter(be, metrics, ErrorLog(metrics))
    w.read_initial()
    return w, be, refs


def writes(w: CapWriter, result: str) -> float | None:
    return w.metrics.registry.get_sample_value("viresad_cap_writes_total", {"result": result})


@pytest.mark.parametrize(
    ("alloc", "a_min", "cap"),
    [(49.5, 20, 50), (50.4, 20, 50), (3.0, 20, 20), (250.0, 20, 100), (3.0, 20.2, 21)],
)
def test_to_cap_rounds_into_the_integer_bounds(alloc, a_min, cap):
    assert to_cap(alloc, a_min, 100) == cap


@pytest.mark.parametrize(
    ("cap", "why"),
    [
        (50.0, "not an integer"),
        (True, "not an integer"),
        (0, "remove the cap"),
        (-5, "ignored"),
        (150, "exceeds 100 x 1"),
        (10, "outside [a_min, a_max]"),
    ],
)
def test_cap_problem_refuses_what_xl_would_misread(cap, why):
    assert why in cap_problem(cap, 20, 200, 1)
    assert cap_problem(50, 20, 200, 1) is None


def test_largest_rise_first_and_only_what_changed():
    w, be, r = writer(low=30, high=30, same=50)
    infos = [DomainInfo(r[n], 1) for n in ("low", "high", "same")]
    assert w.apply(Config(), infos, [40.0, 90.0, 50.0], [P] * 3)
    assert be.calls == [("set", r["high"], 90), ("set", r["low"], 40)]
    assert w.written == {r["high"], r["low"]}


def test_a_cap_outside_the_bounds_is_rewritten_within_the_deadband():
    w, be, r = writer(web=150)  # set by someone else, above a_max
    cfg = build({"min_cap_change": 5}, "t")
    w.apply(cfg, [DomainInfo(r["web"], 2)], [98.0], [P])
    assert be.calls == [("set", r["web"], 98)]
    w.apply(cfg, [DomainInfo(r["web"], 2)], [96.0], [P])  # in bounds, moved 2 < 5
    assert len(be.calls) == 1


def test_a_cap_the_domain_cannot_use_is_refused_not_written():
    w, be, r = writer(web=0)
    ok = w.apply(Config(), [DomainInfo(r["web"], 1)], [180.0], [FilterParams(a_min=150)])
    assert not ok and be.calls == [] and writes(w, "refused") == 1


def test_dry_run_only_records_what_would_be_in_force():
    w, be, r = writer(web=0)
    w.apply(build({"dry_run": True}, "t"), [DomainInfo(r["web"], 1)], [60.0], [P])
    assert be.calls == [] and w.cap_pct(r["web"]) == 60 and writes(w, "dry_run") == 1
    w.reread()
    assert w.cap_pct(r["web"]) == 0


def test_on_exit_restore_puts_back_what_it_found_and_uncaps_domains_that_came_later():
    w, be, r = writer(web=80, db=0, gone=70)
    late = be.add("late", 9, 0.0)  # appeared after start: no cap to restore
    infos = [DomainInfo(ref, 1) for ref in (r["web"], r["db"], r["gone"], late)]
    w.apply(Config(), infos, [40.0] * 4, [P] * 4)
    be.calls.clear()
    w.on_exit(build({"on_exit": "restore"}, "t"), {r["web"], r["db"], late})
    assert sorted(be.calls) == [
        ("remove", r["db"], 0),
        ("remove", late, 0),
        ("set", r["web"], 80),
    ]  # "gone" is no longer there: its instance's cap is not restored


def test_on_exit_uncap_and_leave():
    w, be, r = writer(web=80, other=60)
    w.apply(Config(), [DomainInfo(r["web"], 1)], [40.0], [P])
    be.calls.clear()
    w.on_exit(build({"on_exit": "leave"}, "t"), {r["web"]})
    assert be.calls == []
    w.on_exit(build({"on_exit": "uncap"}, "t"), {r["web"]})
    assert be.calls == [("remove", r["web"], 0)]  # only what viresad capped
