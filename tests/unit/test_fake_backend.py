"""The fake backend: a deterministic simulated Xen host (viresad/backends/fake.py)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from support.scripted import interval

from viresad.backends.base import BackendError, DomainRef, Frame
from viresad.backends.fake import (
    DOM0_REF,
    DOM0_USAGE_PCT,
    DemandConfig,
    FakeBackend,
    FakeConfig,
    FakeDomainConfig,
    response_time_s,
)
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.loop import ControlLoop
from viresad.metrics import Metrics
from viresad.workloads import WL1, WL2


def dom(name: str, model: str = "constant", noise: float = 0.0, **kw) -> FakeDomainConfig:
    vcpus = kw.pop("vcpus", 1)
    cap = kw.pop("cap_pct", 0)
    return FakeDomainConfig(
        name, vcpus=vcpus, demand=DemandConfig(model=model, **kw), noise_pct=noise, cap_pct=cap
    )


def make(*domains: FakeDomainConfig, seed: int = 1, start_s: float = 0.0, sp: float = 1.0):
    clock = ManualClock(start_s)
    backend = FakeBackend(FakeConfig(seed=seed, domains=domains), clock, sample_period_s=sp)
    backend.start()
    return backend, clock


def run(backend: FakeBackend, clock: ManualClock, seconds: int) -> list[Frame]:
    frames: list[Frame] = []
    for _ in range(seconds):
        clock.advance(1.0)
        frames.extend(backend.poll().frames)
    return frames


def series(frames: list[Frame], name: str) -> list[float]:
    return [u for f in frames for ref, u in f.usage_pct if ref.name == name]


def usage_of(frame: Frame, name: str) -> float | None:
    return next((u for ref, u in frame.usage_pct if ref.name == name), None)


MIXED = (
    dom("web", "wl1", noise=2.0),
    dom("burst", "wl2", noise=2.0, vcpus=2),
    dom("wave", "sine", noise=1.0),
    dom("jump", "step", noise=3.0, at_s=20.0),
)


# --- determinism and sampling --------------------------------------------------------------


def test_same_seed_same_frames_different_seed_different():
    a = run(*make(*MIXED, seed=7), 60)
    b = run(*make(*MIXED, seed=7), 60)
    c = run(*make(*MIXED, seed=8), 60)
    assert a == b
    assert len(a) == len(c) == 59
    assert series(a, "web") != series(c, "web")
    assert series(a, "burst") != series(c, "burst")


def test_polling_pattern_does_not_change_the_frames():
    backend, clock = make(*MIXED, seed=3)
    clock.advance(60.0)
    batch = list(backend.poll().frames)
    assert batch == run(*make(*MIXED, seed=3), 60)
    # more than one random block (256 periods) in one poll equals period-by-period polling
    b1, c1 = make(*MIXED, seed=3)
    c1.advance(600.0)
    long = b1.poll().frames
    assert list(long) == run(*make(*MIXED, seed=3), 600)


def test_adding_a_domain_does_not_change_the_others_noise():
    alone = run(*make(dom("web", "wl1", noise=5.0)), 30)
    shared = run(*make(dom("other", "wl2", noise=5.0), dom("web", "wl1", noise=5.0)), 30)
    assert series(alone, "web") == series(shared, "web")


def test_first_period_after_start_is_discarded():
    backend, clock = make(dom("a", pct=30.0), dom("b", pct=10.0), start_s=1000.0)
    clock.advance(1.0)
    p = backend.poll()
    assert p.frames == ()
    assert [d.ref for d in p.domains] == [DOM0_REF, DomainRef("a", 1), DomainRef("b", 2)]
    clock.advance(2.5)
    frames = backend.poll().frames
    assert [f.time_s for f in frames] == [1002.0, 1003.0]
    f = frames[0]
    assert f.usage_pct == (
        (DOM0_REF, DOM0_USAGE_PCT),
        (DomainRef("a", 1), 30.0),
        (DomainRef("b", 2), 10.0),
    )
    assert [ref for ref, _ in f.response_time_s] == [DomainRef("a", 1), DomainRef("b", 2)]
    clock.advance(0.5)  # completes the period [1003, 1004)
    assert [f.time_s for f in backend.poll().frames] == [1004.0]
    assert backend.poll().frames == ()


def test_sample_period_other_than_one_second():
    backend, clock = make(dom("a", "step", pct=10.0, step_pct=50.0, at_s=10.0), sp=5.0)
    clock.advance(30.0)
    frames = backend.poll().frames
    assert [f.time_s for f in frames] == [10.0, 15.0, 20.0, 25.0, 30.0]
    # demand is evaluated mid-period: [5, 10) is before the step, [10, 15) after it
    assert series(list(frames), "a") == [10.0, 50.0, 50.0, 50.0, 50.0]
    assert backend.domain_stats("a").demand_pct_s == pytest.approx(5 * (2 * 10.0 + 4 * 50.0))


def test_poll_before_start_and_after_close():
    clock = ManualClock()
    backend = FakeBackend(FakeConfig(domains=(dom("a"),)), clock)
    clock.advance(5.0)
    p = backend.poll()
    assert p.frames == () and [d.ref.name for d in p.domains] == ["Domain-0", "a"]
    backend.start()
    clock.advance(3.0)
    assert len(backend.poll().frames) == 2
    backend.close()
    backend.close()
    assert backend.closed
    clock.advance(3.0)
    assert backend.poll().frames == ()
    with pytest.raises(RuntimeError):
        backend.start()


def test_host_cpus_one_per_configured_vcpu():
    backend, clock = make(dom("a"), dom("b", vcpus=3))
    assert backend.poll().host_cpus == 5.0  # Domain-0's 1 + 1 + 3
    backend.add_domain(dom("late", vcpus=2))
    clock.advance(1.0)
    assert backend.poll().host_cpus == 5.0  # the host's CPUs, not its guests'


def test_host_cpus_and_interval_reach_metrics_through_the_loop():
    clock = ManualClock()
    config = Config(interval=3.0)
    backend = FakeBackend(FakeConfig(domains=(dom("a", vcpus=2),)), clock)
    metrics = Metrics(process=False)
    loop = ControlLoop(config, backend, clock, metrics)
    assert metrics.registry.get_sample_value("viresad_interval_seconds") == 3.0
    assert metrics.registry.get_sample_value("viresad_host_cpus") is None  # no interval yet
    loop.start()
    assert interval(loop, clock).host_cpus == 3.0
    assert metrics.registry.get_sample_value("viresad_host_cpus") == 3.0


# --- caps, backlog and response time -------------------------------------------------------


def test_cap_limits_usage_and_backlog_is_served_after_uncapping():
    backend, clock = make(dom("a", pct=60.0), dom("free", pct=60.0))
    ref = backend.domain_ref("a")
    backend.set_cap(ref, 30)
    capped = run(backend, clock, 20)
    assert series(capped, "a") == [30.0] * 19
    assert series(capped, "free") == [60.0] * 19
    stats = backend.domain_stats("a")
    assert stats.backlog_pct_s == pytest.approx(20 * 30.0)
    assert stats.limit_pct == 30.0
    backend.set_cap(ref, 100)
    after = run(backend, clock, 30)
    # 600 %·s of backlog drains at 40 %/s: 15 periods at 100 %, then the demand again
    assert series(after, "a") == [100.0] * 15 + [60.0] * 15
    stats = backend.domain_stats("a")
    assert stats.backlog_pct_s == 0.0 and stats.dropped_pct_s == 0.0
    assert stats.served_pct_s == pytest.approx(stats.demand_pct_s) == pytest.approx(50 * 60.0)


def test_backlog_is_bounded_and_the_excess_dropped():
    backend, clock = make(dom("a", pct=50.0, noise=4.0, cap_pct=10))
    run(backend, clock, 200)
    s = backend.domain_stats("a")
    assert s.cap_pct == 10
    assert s.backlog_bound_pct_s == pytest.approx(60 * 50.0)
    assert s.backlog_pct_s == pytest.approx(s.backlog_bound_pct_s)
    assert s.dropped_pct_s > 0
    assert s.demand_pct_s == pytest.approx(s.served_pct_s + s.backlog_pct_s + s.dropped_pct_s)
    assert s.served_pct_s == pytest.approx(200 * 10.0)


def test_cap_written_mid_period_counts_time_weighted():
    backend, clock = make(dom("a", pct=80.0))
    clock.advance(1.5)
    backend.poll()
    backend.set_cap(backend.domain_ref("a"), 40)  # half of [1, 2) at 100, half at 40
    clock.advance(1.5)
    frames = backend.poll().frames
    assert series(list(frames), "a") == [pytest.approx(70.0), 40.0]


def test_response_time_rises_when_the_cap_is_tight():
    backend, clock = make(dom("loose", "wl1", noise=2.0), dom("tight", "wl1", noise=2.0))
    backend.set_cap(backend.domain_ref("tight"), 45)
    frames = run(backend, clock, 250)

    def mean_rt(name: str) -> float:
        return float(np.mean([rt for f in frames for r, rt in f.response_time_s if r.name == name]))

    assert mean_rt("loose") < 0.15  # uncapped on one pCPU: g <= 0.6, mRT <= exp(-2)
    assert mean_rt("tight") > 1.0  # 60 % demand against a 45 % cap during the steps
    assert all(ref != DOM0_REF for f in frames for ref, _ in f.response_time_s)


def test_response_time_plant():
    rt = response_time_s(np.array([0.0, 40.0, 80.0, 100.0, 150.0]), np.array(100.0))
    assert rt == pytest.approx([math.exp(-8), math.exp(-4), 1.0, 3.0, 8.0])


# --- demand models -------------------------------------------------------------------------


def test_wl1_schedule_levels():
    backend, clock = make(dom("web", "wl1"))  # 700 clients, +500, 0.05 % each
    frames = run(backend, clock, 520)
    by_mid = {f.time_s - 0.5: usage_of(f, "web") for f in frames}
    for t, u in by_mid.items():
        phase = t % 250
        high = 50 <= phase < 125 or 150 <= phase < 225
        assert u == pytest.approx(60.0 if high else 35.0), t
    assert by_mid[49.5] == pytest.approx(35.0) and by_mid[50.5] == pytest.approx(60.0)
    assert by_mid[124.5] == pytest.approx(60.0) and by_mid[125.5] == pytest.approx(35.0)
    assert by_mid[300.5] == pytest.approx(60.0)  # repeats every 250 s
    assert list(WL1.clients(np.array([10.0, 60.0, 130.0, 160.0, 230.0]), 700, 500)) == [
        700,
        1200,
        700,
        1200,
        700,
    ]


def test_wl2_same_schedule_more_requests_per_client():
    # WL2's clients think 3.95 s on average (the RUBiS transition table), WL1's 7 s
    backend, clock = make(dom("wl1", "wl1", noise=2.0), dom("wl2", "wl2", noise=2.0, vcpus=2))
    frames = run(backend, clock, 500)
    mids = np.array([f.time_s - 0.5 for f in frames])
    base = (mids % 250 < 50) | ((mids % 250 >= 125) & (mids % 250 < 150)) | (mids % 250 >= 225)
    w1, w2 = np.array(series(frames, "wl1")), np.array(series(frames, "wl2"))
    factor = 7.0 / WL2.think_s
    assert w1[base].mean() == pytest.approx(35.0, abs=1.0)
    assert w2[base].mean() == pytest.approx(35.0 * factor, abs=1.0)
    assert w2[~base].mean() == pytest.approx(60.0 * factor, abs=1.0)
    assert np.std(w2[base]) == pytest.approx(np.std(w1[base]), rel=0.3)  # no burstiness


def test_sine_and_step_models():
    backend, clock = make(
        dom("s", "sine", pct=50.0, amplitude_pct=20.0, period_s=40.0),
        dom("j", "step", pct=10.0, step_pct=70.0, at_s=10.0),
    )
    frames = run(backend, clock, 40)
    for f in frames:
        t = f.time_s - 0.5
        assert usage_of(f, "s") == pytest.approx(50 + 20 * math.sin(2 * math.pi * t / 40))
        assert usage_of(f, "j") == (10.0 if t < 10 else 70.0)


def test_demand_is_clipped_to_the_vcpus():
    backend, clock = make(dom("big", pct=150.0, noise=30.0), dom("low", pct=1.0, noise=30.0))
    frames = run(backend, clock, 100)
    assert max(series(frames, "big")) == 100.0
    assert min(series(frames, "low")) == 0.0
    assert all(0.0 <= u <= 100.0 for u in series(frames, "big") + series(frames, "low"))


def test_trace_model_holds_rows_and_wraps(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("time,domain,usage\n100,a,10\n100,b,5\n105,a,20\n105,b,6\n110,a,30\n110,b,7\n")
    backend, clock = make(
        dom("first", "trace", path=str(path)),
        dom("second", "trace", path=str(path), trace_domain="b", vcpus=2),
    )
    frames = run(backend, clock, 40)
    expect_a = {0: 10.0, 1: 20.0, 2: 30.0}  # each row holds 5 s; the trace lasts 15 s
    expect_b = {0: 5.0, 1: 6.0, 2: 7.0}
    for f in frames:
        seg = int((f.time_s - 0.5) % 15 // 5)
        assert usage_of(f, "first") == expect_a[seg]
        assert usage_of(f, "second") == expect_b[seg]
    with pytest.raises(ValueError, match="no rows for domain 'c'"):
        make(dom("x", "trace", path=str(path), trace_domain="c"))


# --- cap writes ----------------------------------------------------------------------------


def test_set_cap_refusals_and_record():
    backend, clock = make(dom("a", vcpus=2), dom("b"))
    a, b = backend.domain_ref("a"), backend.domain_ref("b")
    for bad in (50.0, True, "50", None, 0, -5, 201):
        with pytest.raises(ValueError):
            backend.set_cap(a, bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        backend.set_cap(b, 101)
    with pytest.raises(ValueError):
        backend.set_cap(DOM0_REF, 50)
    with pytest.raises(BackendError) as err:
        backend.set_cap(DomainRef("a", 99), 50)
    assert (err.value.operation, err.value.kind) == ("set_cap", "not_found")
    with pytest.raises(BackendError) as err:
        backend.set_cap(DomainRef("b", a.domid), 50)
    assert err.value.kind == "identity"
    assert list(backend.cap_writes) == []
    clock.advance(2.5)
    backend.set_cap(a, 200)
    backend.set_cap(b, np.int64(20))  # type: ignore[arg-type]
    backend.set_cap(b, 20)
    backend.remove_cap(a)
    assert list(backend.cap_writes) == [(2.5, a, 200), (2.5, b, 20), (2.5, b, 20), (2.5, a, 0)]
    assert backend.read_caps() == {DOM0_REF: 0, a: 0, b: 20}
    with pytest.raises(ValueError):
        backend.remove_cap(DOM0_REF)


def test_initial_caps_come_from_the_config():
    backend, clock = make(dom("a", pct=80.0, cap_pct=50), dom("b"))
    assert backend.read_caps()[backend.domain_ref("a")] == 50
    assert series(run(backend, clock, 5), "a") == [50.0] * 4
    with pytest.raises(ValueError):
        make(dom("bad", cap_pct=150))


# --- lifecycle -----------------------------------------------------------------------------


def test_add_remove_reboot():
    backend, clock = make(dom("a", pct=30.0), dom("b", pct=40.0))
    run(backend, clock, 3)
    c = backend.add_domain(dom("c", pct=50.0))
    assert c == DomainRef("c", 3)
    with pytest.raises(ValueError):
        backend.add_domain(dom("c"))
    frames = run(backend, clock, 2)
    assert usage_of(frames[0], "c") is None  # its first period is not reported
    assert usage_of(frames[1], "c") == 50.0

    a_old = backend.domain_ref("a")
    backend.set_cap(a_old, 20)
    a_new = backend.reboot_domain("a")
    assert a_new == DomainRef("a", 4)
    assert backend.read_caps()[a_new] == 0
    assert backend.domain_stats("a").backlog_pct_s == 0.0
    with pytest.raises(BackendError) as err:
        backend.set_cap(a_old, 30)
    assert err.value.kind == "not_found"
    frames = run(backend, clock, 2)
    assert usage_of(frames[0], "a") is None and usage_of(frames[1], "a") == 30.0
    assert all(ref != a_old for f in frames for ref, _ in f.usage_pct)

    backend.remove_domain("b")
    p = backend.poll()
    assert [d.ref.name for d in p.domains] == ["Domain-0", "c", "a"]
    assert "b" not in {r.name for f in run(backend, clock, 2) for r, _ in f.usage_pct}
    assert backend.add_domain(dom("b")) == DomainRef("b", 5)  # domids are never reused
    with pytest.raises(KeyError):
        backend.remove_domain("nope")
    with pytest.raises(ValueError):
        backend.add_domain(dom("Domain-0"))


def test_reboot_keeps_the_workload():
    plain = run(*make(dom("w", "wl2", noise=3.0)), 20)
    backend, clock = make(dom("w", "wl2", noise=3.0))
    first = run(backend, clock, 10)
    backend.reboot_domain("w")
    second = run(backend, clock, 10)
    assert series(first + second, "w") == series(plain, "w")[:9] + series(plain, "w")[10:]


# --- faults --------------------------------------------------------------------------------


def test_fault_injection_count_and_every():
    backend, clock = make(dom("a", pct=30.0))
    ref = backend.domain_ref("a")
    run(backend, clock, 2)
    backend.inject_fault("poll", kind="timeout", count=2)
    for _ in range(2):
        clock.advance(1.0)
        with pytest.raises(BackendError) as err:
            backend.poll()
        assert (err.value.operation, err.value.kind) == ("poll", "timeout")
    clock.advance(1.0)
    frames = backend.poll().frames
    assert [f.time_s for f in frames] == [5.0]  # the failed polls' frames are lost

    backend.inject_fault("set_cap", every=3)
    results = []
    for cap in range(10, 80, 10):
        try:
            backend.set_cap(ref, cap)
            results.append(cap)
        except BackendError as exc:
            assert exc.kind == "exit_status"
    assert results == [10, 20, 40, 50, 70]
    assert [c for _, _, c in backend.cap_writes] == results
    assert backend.read_caps()[ref] == 70
    backend.clear_faults()
    backend.set_cap(ref, 30)

    backend.inject_fault("read_caps", kind="parse")
    with pytest.raises(BackendError):
        backend.read_caps()
    assert backend.read_caps()[ref] == 30
    with pytest.raises(ValueError):
        backend.inject_fault("explode")


# --- oracle --------------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["wl1", "wl2", "sine", "step"])
def test_true_demand_matches_served_usage_when_uncapped(model):
    spec = dom("d", model, noise=0.0 if model == "wl1" else 3.0, vcpus=2)
    backend, clock = make(spec, seed=5)
    clock.advance(1.0)
    backend.poll()
    future = backend.true_demand_pct("d", 10.0, 15.0)  # asked before it is simulated
    frames = run(backend, clock, 300)
    u = {f.time_s - 1.0: usage_of(f, "d") for f in frames}
    assert future == pytest.approx(np.mean([u[t] for t in range(10, 15)]))
    for t0 in (1, 47, 120, 200):
        want = np.mean([u[t] for t in range(t0, t0 + 5)])
        assert backend.true_demand_pct("d", t0, t0 + 5) == pytest.approx(want)
    # a window that does not align with the periods is weighted by overlap
    assert backend.true_demand_pct("d", 10.5, 11.5) == pytest.approx((u[10] + u[11]) / 2)
    # asking did not disturb the simulation
    assert frames == run(*make(spec, seed=5), 301)


def test_true_demand_errors():
    backend, _ = make(dom("d"))
    with pytest.raises(KeyError):
        backend.true_demand_pct("nope", 0, 5)
    with pytest.raises(ValueError):
        backend.true_demand_pct("d", 5, 5)
    with pytest.raises(ValueError):
        backend.true_demand_pct("d", -10, 5)


# --- cost ----------------------------------------------------------------------------------


def test_a_thousand_domains_are_cheap():
    models = ("wl1", "wl2", "sine", "step", "constant")
    specs = tuple(dom(f"vm{i}", models[i % 5], noise=2.0, vcpus=2) for i in range(1000))
    backend, clock = make(*specs)
    run(backend, clock, 5)
    t = time.process_time()
    frames = run(backend, clock, 60)
    per_domain_second = (time.process_time() - t) / (60 * 1000)
    assert len(frames) == 60 and len(frames[-1].usage_pct) == 1001
    assert per_domain_second < 50e-6  # the budget is "well under 1 ms"
