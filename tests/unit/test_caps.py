"""Cap validation and the cap writer (caps.py) against a scripted backend."""

import logging
import threading
import time

import pytest
from support.scripted import ScriptedBackend

from viresad.backends.base import BackendError, DomainInfo
from viresad.caps import CapWriter, cap_problem, to_cap
from viresad.clock import ManualClock
from viresad.config import Config, build
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FilterParams
from viresad.state import Entry, Identity, StateStore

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
    # then the falls, the largest first (the most over-allocated: a budget of one write
    # spent on a fall of 2 left one of 7 in force, on an emulated Dom0)
    be.calls.clear()
    assert w.apply(Config(), infos, [38.0, 60.0, 70.0], [P] * 3)
    assert be.calls == [("set", r["same"], 70), ("set", r["high"], 60), ("set", r["low"], 38)]


def test_a_deferred_write_goes_first_next_interval(monkeypatch):
    """One write per interval fits (xl slower than the budget): the fall of `fall`, behind
    rises that come back every interval, lands within 3 intervals instead of never."""
    w, be, r = writer(fall=90, a=30, b=30)
    cfg = build({"interval": 1}, "t")  # a budget of 0.5 s
    written = be.set_cap

    def slow_xl(domain, cap_pct):  # the first write of a step always starts; 0.6 s > budget
        time.sleep(0.6)
        written(domain, cap_pct)

    monkeypatch.setattr(be, "set_cap", slow_xl)
    infos = [DomainInfo(r[n], 1) for n in ("fall", "a", "b")]
    for step in range(1, 4):
        w.apply(cfg, infos, [50.0, 30.0 + 10 * step, 31.0 + 10 * step], [P] * 3)
    # by rise alone: b, a, b (and `fall` never)
    assert [ref.name for _, ref, _ in be.calls] == ["b", "a", "fall"]
    assert be.caps[r["fall"]] == 50 and writes(w, "deferred") == 2 * 3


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


# --- the state file: what viresad found survives a crash ------------------------------------


def store_at(path) -> StateStore:
    return StateStore.open(path, Identity.here("scripted"))


def writer_on(be: ScriptedBackend, state: StateStore) -> CapWriter:
    metrics = Metrics(process=False)
    w = CapWriter(be, metrics, ErrorLog(metrics), state)
    w.readback_every_s = 0.0  # every verify() reads back
    w.read_initial()
    return w


def test_a_second_instance_after_a_crash_restores_the_original_caps(tmp_path):
    be = ScriptedBackend(ManualClock())
    web, db = be.add("web", 3, 0.0, cap=70), be.add("db", 4, 0.0, cap=0)
    infos = [DomainInfo(web, 1), DomainInfo(db, 1)]
    first = writer_on(be, store_at(tmp_path / "state.json"))
    first.apply(Config(), infos, [50.0, 50.0], [P, P])
    assert be.caps == {web: 50, db: 50}
    # kill -9: no on_exit. The next instance finds viresad's own caps in force...
    second = writer_on(be, store_at(tmp_path / "state.json"))
    assert second.in_force == {web: 50, db: 50}
    second.apply(Config(), infos, [40.0, 40.0], [P, P])
    be.calls.clear()
    result = second.on_exit(build({"on_exit": "restore"}, "t"), {web, db})
    # ...and gives back the operator's, not the first instance's writes.
    assert sorted(be.calls) == [("remove", db, 0), ("set", web, 70)]
    assert result is not None and result.complete
    assert store_at(tmp_path / "state.json").entries() == {}  # a complete restore clears it


def test_the_original_is_on_disk_before_the_first_write(tmp_path):
    path = tmp_path / "state.json"
    be = ScriptedBackend(ManualClock())
    web = be.add("web", 3, 0.0, cap=70)
    seen = []
    set_cap = be.set_cap
    be.set_cap = lambda ref, cap: (seen.append(store_at(path).entries()), set_cap(ref, cap))
    w = writer_on(be, StateStore(path, Identity.here("scripted")))
    w.apply(Config(), [DomainInfo(web, 1)], [40.0], [P])
    w.apply(Config(), [DomainInfo(web, 1)], [60.0], [P])
    assert seen[0] == {web: Entry("web", 3, 70, True)}  # saved, then written
    assert seen[1] == seen[0]  # later writes keep the original


def test_entries_of_instances_gone_are_dropped_at_start(tmp_path):
    path = tmp_path / "state.json"
    be = ScriptedBackend(ManualClock())
    web = be.add("web", 3, 0.0, cap=70)
    w = writer_on(be, store_at(path))
    w.apply(Config(), [DomainInfo(web, 1)], [40.0], [P])
    be.remove(web)
    be.add("web", 7, 0.0, cap=70)  # rebooted while viresad was down: a new instance
    assert writer_on(be, store_at(path)).state.entries() == {}


def test_a_cap_xl_did_not_apply_is_counted_and_written_again():
    w, be, r = writer(web=70)
    w.readback_every_s = 0.0
    info = [DomainInfo(r["web"], 1)]
    real_set = be.set_cap
    be.set_cap = lambda ref, cap: be.calls.append(("set", ref, cap))  # exit 0, no change
    w.apply(Config(), info, [40.0], [P])
    w.verify(Config())
    assert w.metrics.registry.get_sample_value("viresad_cap_mismatches_total") == 1
    assert w.in_force[r["web"]] == 70  # believed what was read, not what was written
    be.set_cap = real_set
    w.apply(Config(), info, [40.0], [P])
    assert be.caps[r["web"]] == 40 and len(be.calls) == 2
    w.verify(Config())
    assert w.metrics.registry.get_sample_value("viresad_cap_mismatches_total") == 1


def test_without_respect_manual_caps_an_operators_change_is_undone():
    w, be, r = writer(web=70)
    w.readback_every_s = 0.0
    info = [DomainInfo(r["web"], 1)]
    w.apply(Config(), info, [40.0], [P])
    w.verify(Config())  # read back as written: confirmed
    be.caps[r["web"]] = 0  # uncapped by hand
    w.verify(Config())
    w.apply(Config(), info, [40.0], [P])
    assert be.caps[r["web"]] == 40 and r["web"].name not in w.hands_off


def test_with_respect_manual_caps_an_operators_change_wins_until_restart(caplog):
    cfg = build({"respect_manual_caps": True, "on_exit": "restore"}, "t")
    w, be, r = writer(web=70, db=60)
    w.readback_every_s = 0.0
    infos = [DomainInfo(r["web"], 1), DomainInfo(r["db"], 1)]
    w.apply(cfg, infos, [40.0, 40.0], [P, P])
    w.verify(cfg)
    be.caps[r["web"]] = 0  # uncapped by hand
    with caplog.at_level(logging.WARNING, "viresad.caps"):
        w.verify(cfg)
    assert "web: cap changed to 0 by someone else" in caplog.text
    be.calls.clear()
    w.apply(cfg, infos, [55.0, 55.0], [P, P])
    assert be.calls == [("set", r["db"], 55)]  # web is left alone
    be.calls.clear()
    w.on_exit(cfg, {r["web"], r["db"]})
    assert be.calls == [("set", r["db"], 60)]  # web keeps the operator's cap


def test_on_exit_stops_at_its_deadline_and_keeps_what_is_left(tmp_path):
    path = tmp_path / "state.json"
    be = ScriptedBackend(ManualClock())
    refs = [be.add(f"d{i}", i + 1, 0.0, cap=70) for i in range(6)]
    w = writer_on(be, store_at(path))
    w.apply(Config(), [DomainInfo(r, 1) for r in refs], [40.0] * 6, [P] * 6)
    release = threading.Event()
    hung = refs[0]
    set_cap = be.set_cap

    def hanging(ref, cap):
        if ref == hung:
            release.wait(30)  # xl hangs on this domain
        set_cap(ref, cap)

    be.set_cap = hanging
    result = w.on_exit(build({"on_exit": "restore"}, "t"), set(refs), time.monotonic() + 0.5)
    release.set()
    assert result is not None and result.left == (hung,)
    assert set(result.done) == set(refs) - {hung}
    assert set(store_at(path).entries()) == {hung}  # the next start or `viresad restore`


def test_on_exit_writes_in_parallel_and_reports_failures():
    w, be, r = writer(**{f"d{i}": 70 for i in range(8)})
    infos = [DomainInfo(ref, 1) for ref in r.values()]
    w.apply(Config(), infos, [40.0] * 8, [P] * 8)
    running, peak = [0], [0]
    lock = threading.Lock()
    set_cap = be.set_cap

    def slow(ref, cap):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        if ref == r["d3"]:
            raise BackendError("set_cap", "exit_status", "boom")
        set_cap(ref, cap)

    be.set_cap = slow
    result = w.on_exit(build({"on_exit": "restore"}, "t"), set(r.values()))
    assert peak[0] > 1  # not one xl after the other
    assert list(result.failed) == [r["d3"]] and len(result.done) == 7
    assert set(w.state.entries()) == {r["d3"]}  # what failed stays


def test_no_control_write_starts_once_on_exit_began():
    w, be, r = writer(web=70)
    w.on_exit(build({"on_exit": "leave"}, "t"), {r["web"]})
    assert not w.apply(Config(), [DomainInfo(r["web"], 1)], [40.0], [P])
    assert be.calls == []


def test_an_entry_not_listed_goes_only_after_three_read_backs(tmp_path):
    be = ScriptedBackend(ManualClock())
    web = be.add("web", 3, 0.0, cap=70)
    w = writer_on(be, store_at(tmp_path / "state.json"))
    w.apply(Config(), [DomainInfo(web, 1)], [40.0], [P])
    listed = be.read_caps
    be.read_caps = lambda: {r: c for r, c in listed().items() if r != web}  # a row skipped
    w.verify(Config())
    w.verify(Config())
    assert set(w.state.entries()) == {web}  # not listed twice: kept
    w.verify(Config())
    assert w.state.entries() == {}


def test_a_stop_racing_the_control_step_keeps_the_operators_original(tmp_path):
    """The read-back is slow, SIGTERM's on_exit restores meanwhile: the control step that
    then resumes must neither write nor record viresad's own cap (read before the restore)
    as the original."""
    path = tmp_path / "state.json"
    cfg = build({"on_exit": "restore"}, "t")
    be = ScriptedBackend(ManualClock())
    web = be.add("web", 5, 0.0, cap=70)
    w = writer_on(be, store_at(path))
    info = [DomainInfo(web, 2)]
    w.verify(cfg)
    w.apply(cfg, info, [50.0], [P])
    assert be.caps[web] == 50
    gate, reading = threading.Event(), threading.Event()
    listed = be.read_caps

    def slow_listing():
        caps = listed()  # read before on_exit: viresad's own 50
        reading.set()
        gate.wait(10)
        return caps

    be.read_caps = slow_listing

    def step():
        w.verify(cfg)
        w.apply(cfg, info, [60.0], [P])

    control = threading.Thread(target=step)
    control.start()
    assert reading.wait(10)
    result = w.on_exit(cfg, {web}, time.monotonic() + 5)
    assert result is not None and result.done == (web,) and be.caps[web] == 70
    gate.set()
    control.join(10)
    assert be.caps[web] == 70  # no control write after on_exit
    assert store_at(path).entries() == {}  # and no entry recording 50 as the original


def test_on_exit_waits_for_a_control_write_in_flight_then_gives_its_domain_back():
    """SIGTERM while a slow xl writes a control cap (seen on Xen under QEMU TCG): on_exit
    waits for that write, then restores the domain like the others, instead of leaving it
    at viresad's cap."""
    cfg = build({"on_exit": "restore"}, "t")
    w, be, r = writer(web=90)
    info = [DomainInfo(r["web"], 1)]
    w.apply(cfg, info, [50.0], [P])
    gate, writing = threading.Event(), threading.Event()
    set_cap = be.set_cap

    def slow_set_cap(ref, cap):
        writing.set()
        gate.wait(10)
        set_cap(ref, cap)

    be.set_cap = slow_set_cap
    control = threading.Thread(target=w.apply, args=(cfg, info, [40.0], [P]))
    control.start()
    assert writing.wait(10)
    threading.Timer(0.2, gate.set).start()  # the write ends while on_exit waits
    result = w.on_exit(cfg, {r["web"]}, time.monotonic() + 10)
    control.join(10)
    assert result is not None and result.done == (r["web"],) and result.left == ()
    assert be.caps[r["web"]] == 90


def test_a_domain_created_since_the_last_read_back_has_its_cap_read_before_the_first_write():
    w, be, r = writer(web=70)
    new = be.add("new", 9, 0.0, cap=40)  # `xl create` with cap=40 in its config, mid-interval
    infos = [DomainInfo(r["web"], 2), DomainInfo(new, 2)]
    w.apply(Config(), infos, [50.0, 30.0], [P, P])
    assert w.state.get(new) == Entry("new", 9, 40, True)
    w.on_exit(build({"on_exit": "restore"}, "t"), {r["web"], new})
    assert be.caps == {r["web"]: 70, new: 40}


def test_a_domain_whose_cap_cannot_be_read_is_not_written():
    w, be, r = writer(web=70)
    new = be.add("new", 9, 0.0, cap=40)

    def failing():
        raise BackendError("read_caps", "timeout", "xl sched-credit2 timed out")

    be.read_caps = failing
    ok = w.apply(Config(), [DomainInfo(r["web"], 2), DomainInfo(new, 2)], [50.0, 30.0], [P, P])
    assert not ok and be.calls == [("set", r["web"], 50)]  # web's original is known
    assert w.state.get(new) is None and writes(w, "deferred") == 1


def test_the_read_back_period_tolerates_the_jitter_of_the_interval_grid(monkeypatch):
    import viresad.caps as caps

    now = [1000.05]
    monkeypatch.setattr(caps, "time", type("T", (), {"monotonic": staticmethod(lambda: now[0])}))
    w, _be, _r = writer(web=70)
    w.verify(Config())  # interval 5 s, read-back every 5 s
    read = w._read_back_at
    now[0] = 1005.01  # the next step, 4.96 s later (its poll was quicker)
    w.verify(Config())
    assert w._read_back_at == 1005.01 != read
    now[0] = 1007.0  # within the same interval: not read again
    w.verify(Config())
    assert w._read_back_at == 1005.01


def test_a_domain_name_with_a_non_utf8_byte_stops_no_cap_write(tmp_path):
    be = ScriptedBackend(ManualClock())
    web, odd = be.add("web", 5, 0.0, cap=70), be.add("caf\udce9", 7, 0.0, cap=40)
    w = writer_on(be, store_at(tmp_path / "state.json"))
    assert w.apply(Config(), [DomainInfo(web, 2), DomainInfo(odd, 2)], [50.0, 30.0], [P, P])
    assert be.caps == {web: 50, odd: 30}
    assert store_at(tmp_path / "state.json").get(odd) == Entry("caf\udce9", 7, 40, True)


@pytest.mark.parametrize("allocs", [[50] * 6, [50, 55, 60, 58, 62, 57]], ids=["steady", "moving"])
def test_respect_manual_caps_holds_while_the_caps_keep_moving(allocs):
    """With min_cap_change 1 a moving load changes the cap nearly every interval, so a
    write is seldom read back unchanged: the operator's change must still win."""
    cfg = build({"respect_manual_caps": True, "on_exit": "restore", "min_cap_change": 1}, "t")
    w, be, r = writer(web=70)
    w.readback_every_s = 0.0
    for i, alloc in enumerate(allocs):
        w.verify(cfg)
        w.apply(cfg, [DomainInfo(r["web"], 2)], [float(alloc)], [P])
        if i == 3:
            be.caps[r["web"]] = 90  # xl sched-credit2 -d 1 -c 90, by hand
    assert r["web"].name in w.hands_off and be.caps[r["web"]] == 90
    be.calls.clear()
    w.on_exit(cfg, {r["web"]})
    assert be.calls == []  # on_exit keeps the operator's cap


def test_with_respect_manual_caps_a_write_that_did_not_apply_is_written_again():
    cfg = build({"respect_manual_caps": True, "min_cap_change": 1}, "t")
    w, be, r = writer(web=70)
    w.readback_every_s = 0.0
    info = [DomainInfo(r["web"], 2)]
    w.apply(cfg, info, [50.0], [P])
    w.verify(cfg)  # confirmed
    real_set = be.set_cap
    be.set_cap = lambda ref, cap: be.calls.append(("set", ref, cap))  # exit 0, no change
    w.apply(cfg, info, [55.0], [P])
    w.verify(cfg)  # 50 read: the cap before viresad's write, so that write did not apply
    assert not w.hands_off
    be.set_cap = real_set
    w.apply(cfg, info, [55.0], [P])
    assert be.caps[r["web"]] == 55


def test_on_exit_restores_while_the_control_thread_changes_the_domains():
    """on_exit runs on the main thread while the control thread may still track domains: a
    change during its look at them must not raise (nothing would be restored)."""
    from support.scripted import interval

    from viresad.backends.base import DomainRef
    from viresad.loop import ControlLoop

    clock = ManualClock()
    be = ScriptedBackend(clock)
    web = be.add("web", 3, 40.0, cap=80)
    loop = ControlLoop(build({"on_exit": "restore"}, "t"), be, clock, Metrics(process=False))
    loop.start()
    interval(loop, clock, 3)
    assert be.caps[web] != 80
    tracked = loop._domains._identity
    real = tracked["web"]

    class Racing:  # reading it is when the control thread changes the tracker
        @property
        def ref(self) -> DomainRef:
            tracked["late"] = DomainInfo(DomainRef("late", 9), 1)
            return real.ref

        max_vcpus = real.max_vcpus

    tracked["web"] = Racing()
    result = loop.on_exit()
    assert result is not None and result.done == (web,) and be.caps[web] == 80
