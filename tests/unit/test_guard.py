"""The saturation guard (filters/guard.py): no domain stays trapped below its demand.

Closed loop on the real ControlLoop with the fake backend, whose `pinned_ratio` makes a
domain at its cap read (and serve) that share of it, as a busy real Xen host does.
"""

import itertools

import numpy as np
import pytest
from support.scripted import interval

from viresad.backends.fake import DemandConfig, FakeBackend, FakeConfig, FakeDomainConfig
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.filters import guard as gd
from viresad.filters.bank import DomainBank, SisoBank
from viresad.loop import ControlLoop
from viresad.metrics import DomainStatus, Metrics
from viresad.params import FILTERS, FilterParams, GroupSpec

STEP_AT = 30  # intervals of 5 s before the demand step


def run_loop(
    filter_name: str,
    ratio: float,
    demand: DemandConfig,
    *,
    guard: str = "probe",
    intervals: int = 50,
    noise_pct: float = 2.0,
    seed: int = 1,
) -> tuple[list[DomainStatus], list[bool]]:
    """Each interval's status of one 1-vCPU domain, and whether its demand was then limited
    (the fake's backlog: work the cap left for later)."""
    clock = ManualClock()
    spec = FakeDomainConfig("g", vcpus=1, demand=demand, noise_pct=noise_pct, pinned_ratio=ratio)
    backend = FakeBackend(FakeConfig(domains=(spec,), seed=seed), clock)
    config = Config(controller=FilterParams(filter=filter_name, guard=guard))
    loop = ControlLoop(config, backend, clock, Metrics(process=False))
    loop.start()
    states, limited = [], []
    for _ in range(intervals):
        snap = interval(loop, clock)
        states.append(snap.domains[0])
        limited.append(backend.domain_stats("g").backlog_pct_s > 0)
    return states, limited


def closed_loop(
    filter_name: str,
    ratio: float,
    *,
    pct: float = 20.0,
    step_pct: float = 80.0,
    **kw,
) -> list[int]:
    """The cap in force after each interval, one 1-vCPU domain stepping pct -> step_pct."""
    demand = DemandConfig(model="step", pct=pct, step_pct=step_pct, at_s=STEP_AT * 5.0)
    return [d.cap_pct for d in run_loop(filter_name, ratio, demand, **kw)[0]]


# The printed H-infinity filter at a_max with demand 80 +- 2 has gains > 1: its cap dips to
# 40 now and then with the guard off too (measured: closed_loop("hinf", 1.0, guard="off",
# intervals=150) at seeds 1-5: 4 of 5 dip), a property of the filter, not a trap; the guard
# reaches the demand within 2 intervals. With the guard on it dips at seeds 3-5, not at
# seed 1 (the usage at the cap of a dip now probes at once): so not strict.
HINF_DIPS = pytest.mark.xfail(strict=False, reason="hinf's own overshoot at a_max, guard or not")


@pytest.mark.parametrize("filter_name", FILTERS)
@pytest.mark.parametrize("ratio", [0.7, 0.8, 0.9, 1.0], ids=["r0.7", "r0.8", "r0.9", "r1.0"])
def test_a_step_is_served_within_8_intervals_at_any_pinned_ratio(filter_name, ratio, request):
    if filter_name == "hinf" and ratio == 1.0:
        request.applymarker(HINF_DIPS)
    caps = closed_loop(filter_name, ratio)
    assert max(caps[STEP_AT : STEP_AT + 8]) >= 0.9 * 80, caps[STEP_AT:]  # reached in 8
    after = caps[STEP_AT + 7 :]  # from the 8th interval after the step on
    assert min(after) >= 0.9 * 80, caps[STEP_AT:]  # and stays there


def test_hinf_reaches_the_step_within_8_intervals_at_ratio_1():
    caps = closed_loop("hinf", 1.0)
    assert max(caps[STEP_AT : STEP_AT + 8]) >= 0.9 * 80, caps[STEP_AT:]


@pytest.mark.parametrize("filter_name", FILTERS)
@pytest.mark.parametrize("ratio", [0.7, 0.8, 0.9, 1.0])
def test_a_steady_demand_does_not_drift_up(filter_name, ratio):
    """Probes are single intervals; the cap held stays low and has no upward trend."""
    caps = np.array(closed_loop(filter_name, ratio, step_pct=20.0, intervals=120))
    steady = caps[20:]
    assert np.median(steady) <= 45, steady
    assert steady[-30:].mean() <= steady[:30].mean() + 5, steady
    assert np.mean(steady > 45) <= 0.05, steady  # an occasional one-interval probe only


@pytest.mark.parametrize("filter_name", FILTERS)
def test_a_domain_pinned_at_a_min_is_found(filter_name):
    """At a_min the cap cannot fall, so a pin there never tracks: 10 -> 30 % at r = 0.7
    reads 14 of a cap of 20, whose paper cap 14 / 0.8 is a_min again, for good."""
    off = closed_loop(filter_name, 0.7, pct=10.0, step_pct=30.0, guard="off")
    assert max(off[STEP_AT + 2 :]) < 0.9 * 30, off[STEP_AT:]  # the trap at the floor
    caps = closed_loop(filter_name, 0.7, pct=10.0, step_pct=30.0)
    assert max(caps[STEP_AT : STEP_AT + 8]) >= 0.9 * 30, caps[STEP_AT:]
    if filter_name != "hinf":  # hinf swings 20-80 at 30 % by itself (r = 1, guard off too)
        assert min(caps[STEP_AT + 7 :]) >= 0.9 * 30, caps[STEP_AT:]
    assert max(caps[10:STEP_AT]) == 20, caps[:STEP_AT]  # idle at the floor: never probed


def test_guard_off_reproduces_the_trap():
    caps = closed_loop("mcckf", 0.8, guard="off")
    assert max(caps[STEP_AT + 5 :]) < 0.5 * 80  # stays far below the demand, for good
    assert closed_loop("mcckf", 0.8)[-1] >= 0.9 * 80


def test_perfectly_flat_usage_is_probed_with_a_doubling_back_off():
    """Usage without any noise at c x cap is what a pin at r = c reads, to the last digit:
    it is probed, each failed probe doubles the wait, and between probes the cap is the
    paper's."""
    demand = DemandConfig(model="constant", pct=20.0)
    states, _ = run_loop("last", 1.0, demand, intervals=130, noise_pct=0.0)
    starts = [k for k, d in enumerate(states) if d.probing]
    waits = np.diff(starts)
    assert len(starts) <= 6 and list(waits) == sorted(waits), starts
    assert all(b >= 2 * a - 1 for a, b in itertools.pairwise(waits)), starts
    between = [d.cap_pct for k, d in enumerate(states[2:], 2) if k not in starts]
    assert set(between) == {25}, between  # 20 / 0.8


# --- a steady guest on a host whose pinned guests read 0.85 of their cap (the real Xen) ------
# A guest at usage = c x cap reads 0.8, a pinned one 0.85: a steady guest tells nothing, and
# is never probed (the guard on the real Xen probed them; docs/operating.md).
XEN_RATIO = 0.85
STEADY_FILTERS = ("kalman", "mcckf", "last")  # hinf and adaptive: below


@pytest.mark.parametrize("filter_name", STEADY_FILTERS)
@pytest.mark.parametrize("pct", [20.0, 40.0, 60.0])
@pytest.mark.parametrize("seed", [1, 2])
def test_a_steady_flat_guest_is_never_probed(filter_name, pct, seed):
    demand = DemandConfig(model="constant", pct=pct)
    states, _ = run_loop(filter_name, XEN_RATIO, demand, intervals=200, noise_pct=1.0, seed=seed)
    assert not any(d.probing for d in states), [k for k, d in enumerate(states) if d.probing]
    assert not any(d.saturated for d in states)
    usage = np.array([d.usage_pct for d in states])
    caps = np.array([d.cap_pct for d in states])
    paper = np.clip(usage[10:-1] / FilterParams().c, 20, 100)  # the caps of the paper
    assert np.abs(caps[11:] - paper).max() <= 3, np.abs(caps[11:] - paper).max()


@pytest.mark.parametrize("filter_name", FILTERS)
@pytest.mark.parametrize(("pct", "noise_pct"), [(40.0, 1.0), (40.0, 3.0), (60.0, 4.0)])
def test_a_steady_guest_is_probed_only_when_its_cap_limited_it(filter_name, pct, noise_pct):
    """A noisy guest (1-s std-dev 3-4 points, beyond guard_flat x cap at 60 %) is probed only
    where its own cap left work for later (the fake's backlog, at the end of one of the
    HISTORY intervals the guard looked at: usage draining a backlog follows the cap up): the cap
    following the noise down to below the demand (the headroom to a pin is only 0.85 / 0.8
    here), hinf's gains > 1, adaptive's tighter headroom. Never where the cap left it alone."""
    demand = DemandConfig(model="constant", pct=pct)
    states, limited = run_loop(filter_name, XEN_RATIO, demand, intervals=200, noise_pct=noise_pct)
    starts = [k for k, d in enumerate(states) if d.probing and not (k and states[k - 1].probing)]
    seen = [any(limited[max(k - gd.HISTORY + 1, 0) : k + 1]) for k in starts]
    assert all(seen), list(zip(starts, seen, strict=True))


# --- the bank, one interval at a time ------------------------------------------------------


def bank_of(params: FilterParams) -> tuple[SisoBank, np.ndarray]:
    bank = SisoBank()
    return bank, np.array([bank.add(params)])


def step(bank, slots, y, cap, std=0.0):
    n = len(slots)
    return bank.step(
        slots,
        np.full(n, float(y)),
        np.full(n, float(cap)),
        usage_std=np.full(n, float(std)),
    )


def test_probe_raises_the_cap_geometrically_and_learns_the_ratio():
    bank, s = bank_of(FilterParams(filter="kalman", guard="probe"))
    for _ in range(10):
        step(bank, s, 40.0, 50.0, std=3.0)  # noisy: not pinned
    r = step(bank, s, 35.0, 50.0)  # flat at 0.7 x cap, once: tells nothing yet
    assert not r.probing[0]
    r = step(bank, s, 35.0, 50.0)  # flat twice running: may be pinned
    assert r.saturated[0] == np.False_  # suspected, not sure: r unknown, below the cap
    assert r.probing[0]
    assert r.allocation[0] >= 1.5 * 50.0
    r = step(bank, s, 52.5, 75.0)  # usage followed the cap up: it was pinned at 0.7
    assert r.saturated[0]
    assert np.isnan(r.pinned_ratio[0])  # one follow is not yet a fact (gd.CONFIRM)
    assert r.probing[0] and r.allocation[0] == 100.0  # still pinned: on, up to a_max
    r = step(bank, s, 70.0, 100.0)  # followed again, at 0.7 again: r is confirmed
    assert r.pinned_ratio[0] == pytest.approx(0.7)
    assert not r.probing[0] and r.allocation[0] == 100.0  # at a_max: no room to probe
    r = step(bank, s, 60.0, 100.0, std=3.0)  # not pinned any more: handed back
    assert not r.probing[0]
    assert r.prediction[0] >= 60.0  # the censored update: demand >= what was seen
    assert r.allocation[0] == pytest.approx(100.0)  # 60 / (0.7 - 2 x 0.05) = a_max


def test_a_demand_rise_that_meets_a_floor_probe_teaches_no_ratio():
    """A steady domain at a_min reads 0.65 of it: probed as a suspicion. A client step in the
    probe's interval follows it once; that is not a pin, so its caps go back to x / c."""
    bank, s = bank_of(FilterParams(filter="last", guard="probe"))
    r = step(bank, s, 13.0, 20.0, std=1.0)  # at the floor, reading 0.65: a suspicion
    assert r.probing[0] and r.allocation[0] == pytest.approx(30.0)
    r = step(bank, s, 22.5, 30.0, std=1.0)  # demand rose on its own: looks followed
    assert r.probing[0]  # still reads like a pin (0.75): probed again
    r = step(bank, s, 21.0, r.allocation[0], std=1.0)  # did not follow: the demand is 21
    assert not r.probing[0]
    for _ in range(10):
        r = step(bank, s, 21.0, r.allocation[0], std=1.0)
        assert np.isnan(r.pinned_ratio[0])
        assert r.allocation[0] == pytest.approx(21.0 / 0.8, abs=1.0)  # not 21 / (0.65 - 0.1)


def test_coincidences_among_failed_floor_probes_teach_no_ratio():
    """Over a long run a floor domain's probes mostly fail; two that met demand rises do not
    outweigh them (gd.CONFIRM and the failed probes)."""
    bank, s = bank_of(FilterParams(filter="last", guard="probe"))
    cap, rises, rise_next = 20.0, 0, None
    for _ in range(400):
        usage = 13.0
        if rise_next is not None:  # the interval after a floor probe started
            usage, rise_next = rise_next, None
        r = step(bank, s, usage, cap, std=1.0)
        if r.probing[0] and cap == 20.0 and bank.guard.fails[s[0]] >= 3 and rises < 2:
            rises += 1
            rise_next = 22.5  # a client step meets this probe: it reads as followed
        cap = r.allocation[0]
    assert rises == 2 and bank.guard.follows[s[0]] == 2
    assert bank.guard.fails[s[0]] > 2
    assert np.isnan(r.pinned_ratio[0])  # not 13 / 20 = 0.65
    assert cap == pytest.approx(20.0)  # 13 / 0.8 at the floor, not 13 / (0.65 - 0.1)


def test_a_failed_probe_backs_off_and_each_failure_doubles_the_wait():
    bank, s = bank_of(FilterParams(filter="last", guard="probe"))
    step(bank, s, 40.0, 50.0)
    r = step(bank, s, 40.0, 50.0)  # flat twice running at 0.8 x cap: may be pinned
    assert r.probing[0] and r.allocation[0] == pytest.approx(75.0)
    r = step(bank, s, 40.0, 75.0)  # usage did not follow: it was not pinned
    assert not r.probing[0] and np.isnan(r.pinned_ratio[0])
    assert r.allocation[0] == pytest.approx(40.0 / 0.8)  # the paper's cap, nothing held
    probes, cap = [], 50.0
    for k in range(4, 40):  # the same flat usage, every interval
        r = step(bank, s, 40.0, cap)
        cap = r.allocation[0]
        if r.probing[0]:
            probes.append(k)
    assert probes == [3 + 4, 8 + 8, 17 + 16], probes  # failed at 3, 8, 17


def test_throttling_is_saturation_below_the_ratio():
    bank, s = bank_of(FilterParams(filter="mcckf", guard="probe"))
    r = bank.step(s, np.array([20.0]), np.array([50.0]), np.array([0.8]))
    assert r.saturated[0] and r.probing[0]
    assert r.allocation[0] >= 75.0


def test_the_host_prior_serves_domains_that_never_probed():
    bank = SisoBank()
    slots = np.array([bank.add(FilterParams(filter="last", guard="probe")) for _ in range(3)])
    y = np.array([35.0, 35.0, 30.0])
    caps = np.array([50.0, 50.0, 60.0])
    std = np.array([0.0, 0.0, 3.0])
    for _ in range(2):  # flat twice running: the first two may be pinned
        bank.step(slots, y, caps, usage_std=std)
    r = bank.step(slots, np.array([52.5, 52.5, 30.0]), np.array([75.0, 75.0, 60.0]), usage_std=std)
    assert np.isnan(r.pinned_ratio).all()  # followed once: not yet a fact (gd.CONFIRM)
    r = bank.step(
        slots, np.array([70.0, 70.0, 30.0]), np.array([100.0, 100.0, 60.0]), usage_std=std
    )
    assert r.pinned_ratio[:2] == pytest.approx([0.7, 0.7])  # followed again
    assert bank.guard.host_ratio() == pytest.approx(0.7)
    # the third domain learnt nothing itself, yet it is kept apart by the host's r
    assert r.allocation[2] == pytest.approx(r.prediction[2] / (0.7 - 0.1))  # not x / 0.8


def test_no_cap_known_is_the_paper_exactly():
    """Replay passes no cap: the guard does nothing, bit for bit."""
    rng = np.random.default_rng(7)
    ys = rng.uniform(0, 100, size=60)
    on, s_on = bank_of(FilterParams(filter="mcckf", guard="probe"))
    off, s_off = bank_of(FilterParams(filter="mcckf", guard="off"))
    for y in ys:
        a = on.step(s_on, np.array([y]), usage_std=np.array([0.0]))
        b = off.step(s_off, np.array([y]))
        assert a.allocation[0] == b.allocation[0]
        assert a.prediction[0] == b.prediction[0]


def test_guard_off_ignores_caps_and_samples():
    rng = np.random.default_rng(8)
    ys = rng.uniform(0, 100, size=60)
    a, sa = bank_of(FilterParams(filter="hinf", guard="off"))
    b, sb = bank_of(FilterParams(filter="hinf", guard="off"))
    for y in ys:
        ra = a.step(sa, np.array([y]))
        rb = step(b, sb, y, 0.8 * y + 1, std=0.0)
        assert ra.allocation[0] == rb.allocation[0]
        assert not rb.saturated[0]


def test_rows_are_independent_and_a_removed_slot_starts_clean():
    bank = SisoBank()
    a, b = bank.add(FilterParams(guard="probe")), bank.add(FilterParams(guard="probe"))
    slots = np.array([a, b])
    for _ in range(2):
        y, caps, std = np.array([35.0, 10.0]), np.array([50.0, 40.0]), np.array([0, 3.0])
        bank.step(slots, y, caps, usage_std=std)
    bank.step(slots, np.array([52.5, 10.0]), np.array([75.0, 40.0]))
    r = bank.step(slots, np.array([70.0, 10.0]), np.array([100.0, 40.0]))  # followed twice
    assert r.pinned_ratio[0] == pytest.approx(0.7) and np.isnan(r.pinned_ratio[1])
    bank.remove(a)
    c = bank.add(FilterParams(guard="probe"))
    assert c == a
    assert np.isnan(bank.guard.ratio[c]) and np.isnan(bank.guard.probe_cap[c])


def test_mimo_group_members_are_guarded_each():
    group = GroupSpec("app", ("web", "db"), FilterParams(filter="kalman", theta=0.1, guard="probe"))
    bank = DomainBank(lambda name: FilterParams(guard="probe"), [group])
    names = ["web", "db"]
    usage = np.array([35.0, 10.0])
    for _ in range(2):
        r = bank.step(names, usage, np.array([50.0, 40.0]), usage_std=np.array([0.0, 3.0]))
    assert list(r.probing) == [True, False]
    assert r.allocation[0] >= 75.0
    bank.step(names, np.array([52.5, 10.0]), np.array([75.0, 40.0]))
    r = bank.step(names, np.array([70.0, 10.0]), np.array([100.0, 40.0]))  # followed twice
    assert r.pinned_ratio[0] == pytest.approx(0.7)


def test_one_vectorised_step_probes_10000_domains():
    """Vectorised: one step over 10,000 domains with every one probing gives one row each."""
    bank = SisoBank()
    n = 10_000
    slots = np.array([bank.add(FilterParams(guard="probe")) for _ in range(n)])
    y = np.full(n, 35.0)
    for _ in range(2):
        r = bank.step(slots, y, np.full(n, 50.0), usage_std=np.zeros(n))
    assert r.probing.shape == (n,) and r.probing.all()
    assert (r.allocation >= FilterParams().guard_growth * 50.0 - 1e-9).all()


def test_fake_pinned_ratio_serves_and_reads_that_share_of_the_cap():
    clock = ManualClock()
    demand = DemandConfig(model="constant", pct=80.0)
    spec = FakeDomainConfig("g", demand=demand, noise_pct=0.0, cap_pct=50, pinned_ratio=0.8)
    backend = FakeBackend(FakeConfig(domains=(spec,)), clock)
    backend.start()
    clock.advance(10.0)
    frames = backend.poll().frames
    usage = [u for f in frames for ref, u in f.usage_pct if ref.name == "g"]
    assert usage and all(u == pytest.approx(40.0) for u in usage)  # 0.8 x the cap of 50
    stats = backend.domain_stats("g")
    assert stats.limit_pct == 50.0  # the cap itself is what was written
    assert stats.backlog_pct_s == pytest.approx(40.0 * 10)  # the rest joined the backlog
    ref = backend.domain_ref("g")
    backend.remove_cap(ref)
    clock.advance(1.0)
    assert backend.poll().frames[-1].usage_pct[-1][1] == pytest.approx(100.0)  # uncapped: all


def test_fake_pinned_ratio_is_declared_and_checked():
    with pytest.raises(ValueError, match="pinned_ratio"):
        FakeBackend(FakeConfig(domains=(FakeDomainConfig("g", pinned_ratio=0.0),)), ManualClock())


def test_unquoted_yaml_off_turns_the_guard_off(tmp_path):
    from viresad.config import load

    path = tmp_path / "host.yaml"
    path.write_text("backend: fake\ncontroller:\n  guard: off\ndomains:\n  web: {guard: probe}\n")
    config = load(path)  # YAML 1.1 reads off as false: taken as the word
    assert config.controller.guard == "off"
    assert config.params_for("web").guard == "probe"


def test_loop_exports_the_guard_state():
    clock = ManualClock()
    demand = DemandConfig(model="step", pct=20.0, step_pct=80.0, at_s=50.0)
    spec = FakeDomainConfig("g", demand=demand, noise_pct=2.0, pinned_ratio=0.8)
    backend = FakeBackend(FakeConfig(domains=(spec,)), clock)
    metrics = Metrics(process=False)
    config = Config(controller=FilterParams(guard="probe"))
    loop = ControlLoop(config, backend, clock, metrics)
    loop.start()
    seen = [interval(loop, clock).domains for _ in range(20)]
    states = [d[0] for d in seen if d]
    assert any(s.probing for s in states) and any(s.saturated for s in states)
    assert states[-1].pinned_ratio == pytest.approx(0.8, abs=0.03)
    from prometheus_client import generate_latest

    text = generate_latest(metrics.registry).decode()
    assert 'viresad_domain_pinned_ratio{domain="g"}' in text
    assert 'viresad_domain_guard_probing{domain="g"}' in text
