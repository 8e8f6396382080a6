"""The guard's reflex (reflex.py): caps of pinned domains raised within the interval."""

from dataclasses import replace

import numpy as np
import pytest

from viresad.backends.base import DomainInfo, DomainRef
from viresad.backends.fake import DemandConfig, FakeBackend, FakeConfig, FakeDomainConfig
from viresad.caps import CapWriter
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.loop import ControlLoop
from viresad.metrics import ErrorLog, Metrics
from viresad.params import FILTERS, FilterParams
from viresad.reflex import MIN_LEVEL, Reflex, in_use

REF = DomainRef("g", 3)
GUARDED = FilterParams(guard_reflex_polls=1)  # guard: probe (the default)


def raises(reflex, usage, cap, params=GUARDED, ratio=None):
    return reflex.raises({REF: usage}, lambda ref: cap, lambda name: params, lambda name: ratio)


def test_a_domain_at_its_cap_is_raised_by_the_growth_at_once():
    got = raises(Reflex(), 50.0, 50)
    assert [(r.ref, r.allocation_pct) for r in got] == [(REF, GUARDED.guard_growth * 50)]


def test_polls_running_are_counted_and_start_over_below_the_cap():
    p = replace(GUARDED, guard_reflex_polls=3)
    reflex = Reflex()
    seen = [len(raises(reflex, u, 50, p)) for u in (49.0, 49.0, 40.0, 49.0, 49.0, 49.0, 49.0)]
    assert seen == [0, 0, 0, 0, 0, 1, 0]  # the 40 broke the run; after a raise it restarts


def test_never_above_a_max():
    p = replace(GUARDED, a_max=60.0)
    assert raises(Reflex(), 50.0, 50, p)[0].allocation_pct == 60.0
    assert raises(Reflex(), 60.0, 60, p) == []  # at a_max already: nothing to raise


@pytest.mark.parametrize(
    "params, cap",
    [
        (replace(GUARDED, guard="off"), 50),  # the paper's filters exactly
        (replace(GUARDED, guard_reflex_polls=0), 50),  # switched off
        (GUARDED, 0),  # no cap viresad wrote
    ],
)
def test_nothing_without_the_guard_the_polls_or_a_cap(params, cap):
    assert raises(Reflex(), 50.0, cap, params) == []


def test_a_learned_ratio_moves_the_level_and_below_min_level_the_reflex_stays_out():
    """r = 0.98: at the cap means >= 0.93 x cap. r = 0.87 (the real Xen's): a pinned 1-s
    reading is not told from a steady one at c = 0.8, so nothing, even at the cap."""
    assert len(raises(Reflex(), 46.6, 50, ratio=0.98)) == 1
    assert raises(Reflex(), 46.4, 50, ratio=0.98) == []
    assert 0.87 - GUARDED.guard_margin < MIN_LEVEL
    assert raises(Reflex(), 50.0, 50, ratio=0.87) == []


def test_below_the_cap_nothing():
    assert raises(Reflex(), 0.94 * 50, 50) == []  # level 1 - 0.05


# --- caps.raise_now -------------------------------------------------------------------


class Recorder:
    name = "recorder"

    def __init__(self):
        self.writes = []

    def set_cap(self, ref, cap):
        self.writes.append((ref, cap))


def writer_with(cap: int) -> tuple[CapWriter, Recorder]:
    backend = Recorder()
    metrics = Metrics(process=False)
    writer = CapWriter(backend, metrics, ErrorLog(metrics))
    writer.in_force[REF] = cap
    return writer, backend


INFO = DomainInfo(REF, max_vcpus=1)


def test_raise_now_writes_a_rise_and_never_a_fall():
    writer, backend = writer_with(50)
    assert writer.raise_now(Config(), [INFO], [75.0], [GUARDED], 0.5)
    assert backend.writes == [(REF, 75)] and writer.in_force[REF] == 75
    assert writer.raise_now(Config(), [INFO], [40.0], [GUARDED], 0.5)
    assert backend.writes == [(REF, 75)]  # a fall waits for the interval's end


def test_raise_now_keeps_to_the_vcpus_and_leaves_deferrals_alone():
    writer, backend = writer_with(80)
    writer._deferred[DomainRef("other", 4)] = 2
    writer.raise_now(Config(), [INFO], [150.0], [replace(GUARDED, a_max=200.0)], 0.5)
    assert backend.writes == [(REF, 100)]  # 1 vCPU: 100 %
    assert writer._deferred == {DomainRef("other", 4): 2}


def test_raise_now_out_of_time_drops_its_writes_and_says_so(caplog):
    writer, backend = writer_with(50)
    with caplog.at_level("WARNING"):
        assert not writer.raise_now(Config(), [INFO], [75.0], [GUARDED], -1.0)  # no time left
    assert backend.writes == [] and writer._deferred == {}  # dropped, not deferred
    assert "cap write(s) of the reflex dropped" in caplog.text


def test_raise_now_leaves_hands_off_and_dry_run_domains_unwritten():
    writer, backend = writer_with(50)
    writer.hands_off.add(REF.name)
    writer.raise_now(Config(), [INFO], [75.0], [GUARDED], 0.5)
    writer.hands_off.clear()
    writer.raise_now(Config(dry_run=True), [INFO], [75.0], [GUARDED], 0.5)
    assert backend.writes == []


# --- in the loop, on the fake backend --------------------------------------------------


def run(ratio: float, params: FilterParams, demand: DemandConfig, intervals: int):
    """The cap after each 1-s poll, and the polls at which a cap was written between
    interval ends (the reflex's writes), for one 1-vCPU domain."""
    clock = ManualClock()
    spec = FakeDomainConfig("g", vcpus=1, demand=demand, noise_pct=2.0, pinned_ratio=ratio)
    backend = FakeBackend(FakeConfig(domains=(spec,), seed=1), clock)
    loop = ControlLoop(Config(controller=params), backend, clock, Metrics(process=False))
    loop.start()
    caps, reflex_writes = [], []
    set_cap = backend.set_cap

    def recording(ref, cap):
        reflex_writes.append(len(caps))
        set_cap(ref, cap)

    for _ in range(intervals):
        for _ in range(loop.config.samples_per_interval):
            clock.advance(loop.config.sample_period)
            backend.set_cap = recording
            loop.tick()
            backend.set_cap = set_cap
            caps.append(backend.domain_stats("g").cap_pct)
        loop.control_step()
    return np.array(caps), reflex_writes


STEP_S = 150  # the demand steps 20 -> 80 % at the start of interval 30


def step(pct: float = 80.0) -> DemandConfig:
    return DemandConfig(model="step", pct=20.0, step_pct=pct, at_s=float(STEP_S))


def test_off_by_default():
    assert FilterParams().guard_reflex_polls == 0
    assert raises(Reflex(), 50.0, 50, FilterParams()) == []
    assert not in_use(Config())


def test_in_use_where_any_domain_turns_it_on():
    assert in_use(Config(domains={"web": GUARDED}))
    assert in_use(Config(controller=GUARDED))
    assert not in_use(Config(controller=replace(GUARDED, guard="off")))


@pytest.mark.parametrize("filter_name", FILTERS)
def test_a_step_raises_the_cap_within_its_first_interval(filter_name):
    p = FilterParams(filter=filter_name, guard_reflex_polls=1)
    caps, writes = run(1.0, p, step(), 40)
    assert caps[STEP_S + 3] > caps[STEP_S], caps[STEP_S - 2 : STEP_S + 6]  # within 4 s of the step
    assert any(STEP_S <= w < STEP_S + 5 for w in writes)
    off, off_writes = run(1.0, replace(p, guard_reflex_polls=0), step(), 40)
    assert off_writes == [] and off[STEP_S + 3] == off[STEP_S]  # the interval's end only


@pytest.mark.parametrize("filter_name", FILTERS)
def test_a_steady_noisy_demand_does_not_drift_up(filter_name):
    """20 % +- 2 (1-s noise) under a cap of about 25: a second now and then reads at the cap.
    Two polls running are rare (at most 2 % of them raise), and the interval's end takes the
    cap back, so the cap held is the one without the reflex, on average within 5 %."""
    p = FilterParams(filter=filter_name)
    without, _ = run(1.0, p, step(20.0), 60)
    caps, writes = run(1.0, replace(p, guard_reflex_polls=2), step(20.0), 60)
    assert len(writes) <= 0.02 * len(caps), writes
    assert caps[50:].mean() <= 1.05 * without[50:].mean(), (caps[50:].mean(), without[50:].mean())
    assert caps[50:].mean() <= 45


def test_where_a_pinned_domain_reads_below_its_cap_the_reflex_stays_out():
    """pinned_ratio 0.85 (a real Xen host's): the guard alone serves the step."""
    caps, writes = run(0.85, GUARDED, step(), 60)
    assert writes == []
    assert caps[-25:].min() >= 0.9 * 80  # the guard's probe at the interval's end did it


def test_the_guard_off_writes_nothing_within_the_interval():
    _, writes = run(1.0, replace(GUARDED, filter="kalman", guard="off"), step(), 40)
    assert writes == []


def test_a_fault_in_the_reflex_costs_no_sample_and_no_interval(monkeypatch):
    def broken(self, *args):
        raise RuntimeError("boom")

    monkeypatch.setattr(Reflex, "raises", broken)
    caps, writes = run(1.0, GUARDED, step(), 40)
    assert writes == []  # nothing raised within the intervals
    assert caps[-25:].min() >= 0.9 * 80  # the intervals went on: the guard served the step
