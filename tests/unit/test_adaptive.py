"""viresad's adaptive controller (adaptive.py): saturation, censoring, headroom, move limits."""

from dataclasses import fields, replace

import numpy as np
import pytest
from support.scripted import ScriptedBackend, interval

from viresad.backends.base import Throttling
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.declare import declaration
from viresad.filters import adaptive as ad
from viresad.filters.bank import SisoBank
from viresad.loop import ControlLoop
from viresad.metrics import Metrics
from viresad.params import FilterParams

ADAPTIVE = FilterParams(filter="adaptive")


def one(params: FilterParams) -> tuple[SisoBank, np.ndarray]:
    bank = SisoBank()
    return bank, np.array([bank.add(params)])


def test_row_quantile_matches_numpy_with_missing_values():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(50, 30))
    values[rng.random(values.shape) < 0.3] = np.nan
    values[7] = np.nan  # a row with nothing
    q = rng.uniform(0, 1, size=50)
    got, count = ad.row_quantile(values, q)
    for i in range(50):
        row = values[i][~np.isnan(values[i])]
        assert count[i] == len(row)
        if len(row):
            assert got[i] == pytest.approx(np.quantile(row, q[i]))
        else:
            assert np.isnan(got[i])


def tracked_v(y: np.ndarray, v_window: int = 24, v: float = 1.0) -> np.ndarray:
    """Step 3's V after each difference of `y`, tracked from the start as the bank does."""
    center, mad = np.zeros(1), ad.mad_floor(np.array([v]))
    eta = np.array([ad.SPREAD_RATE / v_window])
    out = []
    for z in np.diff(y):
        center, mad = ad.track_deviation(center, mad, np.array([z]), eta, ad.mad_floor(v))
        out.append(ad.noise_from_deviation(mad, np.array([v]), np.array([np.inf]))[0])
    return np.array(out)


def test_tracked_noise_variance_sees_noise_not_a_step():
    rng = np.random.default_rng(5)
    y = 40 + rng.normal(0, 3.0, size=400)
    y[300:] += 40  # one step
    v = tracked_v(y)
    assert 9.0 * 0.5 < np.median(v[100:298]) < 9.0 * 2.0  # about sigma^2 = 9
    # the step's difference (40) moves V by at most e^(2 eta), not to 40^2
    assert v[299] <= v[298] * np.exp(2 * 2 * ad.SPREAD_RATE / 24) * 1.000001
    assert v[-1] < 9.0 * 2.0


def test_tracked_noise_variance_learns_more_noise_within_two_windows():
    rng = np.random.default_rng(8)
    sigma = np.where(np.arange(300) < 100, 1.0, 6.0)
    v = tracked_v(40 + sigma * rng.normal(size=300))
    later = v[100 + 2 * 24 :]
    assert 36.0 * 0.5 < np.median(later) < 36.0 * 2.0


def test_tracked_noise_variance_follows_a_trend_not_its_slope():
    """A steady climb of 3 % per interval is a moving level: V stays near the noise's."""
    rng = np.random.default_rng(9)
    v = tracked_v(20 + 3.0 * np.arange(300) + rng.normal(0, 1.0, size=300))
    assert np.median(v[100:]) < 3.0  # sigma^2 = 1; the slope's 3^2 = 9 would be above


def test_tracked_noise_variance_starts_and_stays_at_v_without_noise():
    for v in (1.0, 4.0):  # the MAD at its floor gives V = v (to rounding)
        assert tracked_v(np.full(50, 30.0), v=v) == pytest.approx(np.full(49, v), rel=1e-12)


def test_saturated_domain_is_not_believed_and_grows_fast():
    """At the cap, the paper's filters take usage = demand; adaptive takes it as a bound."""
    results = {}
    paper = FilterParams(filter="kalman", guard="off")  # the paper's filter as specified
    for name, params in (("kalman", paper), ("adaptive", ADAPTIVE)):
        bank, slot = one(params)
        for _ in range(10):
            bank.step(slot, np.array([60.0]), np.array([np.nan]))
        r = bank.step(slot, np.array([40.0]), np.array([40.0]))  # pinned at a cap of 40
        results[name] = r
    k, a = results["kalman"], results["adaptive"]
    assert not k.saturated[0] and a.saturated[0]
    assert k.prediction[0] < 59.0  # took the censored value for a fall in demand
    assert a.prediction[0] == pytest.approx(60.0, abs=0.01)  # kept what it knew: demand >= 40
    assert a.gain[0] == 0.0
    assert a.allocation[0] >= 1.5 * 40.0


@pytest.mark.parametrize("alpha", [-2.0, 0.0, 1.0, 2.0])
def test_censored_moments_are_those_of_x_given_the_bound(alpha):
    """Step 2's Tobit moments against sampling: x ~ N(m, P), z = x + N(0, V), kept z >= b."""
    m, p_prior, v = 40.0, 9.0, 4.0
    bound = m + alpha * np.sqrt(p_prior + v)
    rng = np.random.default_rng(5)
    x = rng.normal(m, np.sqrt(p_prior), size=2_000_000)
    kept = x[x + rng.normal(0.0, np.sqrt(v), size=x.size) >= bound]
    mean, var = ad.censored_moments(
        np.array([m]), np.array([p_prior]), np.array([v]), np.array([bound])
    )
    assert mean[0] == pytest.approx(kept.mean(), abs=0.02)
    assert var[0] == pytest.approx(kept.var(), rel=0.02)


def test_inverse_mills_ratio_is_exact_at_zero_and_continuous_into_its_series():
    assert ad.inverse_mills(np.array([0.0]))[0] == pytest.approx(np.sqrt(2 / np.pi), rel=1e-12)
    edge = ad.MILLS_ASYMPTOTIC
    below, above = ad.inverse_mills(np.array([edge - 1e-9, edge + 1e-9]))
    assert above == pytest.approx(below, rel=1e-9)
    far = ad.inverse_mills(np.array([-40.0, 1e3]))
    assert far[0] == pytest.approx(0.0, abs=1e-300) and far[1] == pytest.approx(1e3, rel=1e-6)


def test_a_pin_at_the_estimate_raises_it_above_the_usage():
    """The Tobit update: demand at a cap that sits at the estimate is probably above it (the
    update skipped, as before 2026-12-25, kept the estimate at the usage)."""
    bank, slot = one(ADAPTIVE)
    for _ in range(10):
        before = bank.step(slot, np.array([50.0]), np.array([np.nan]))
    p_prior = bank.p_prior[slot][0]  # about 0.2 %^2 after a flat usage
    r = bank.step(slot, np.array([50.0]), np.array([50.0]))  # pinned at a cap of 50
    assert r.saturated[0]
    assert before.prediction[0] == pytest.approx(50.0, abs=0.01)
    assert r.prediction[0] > max(50.0, before.prediction[0]) + 0.05  # 0.8 P / sqrt(P + V)
    assert bank.p_post[slot][0] < p_prior  # it learnt something: demand >= 50


def test_throttling_counts_as_saturation_below_the_cap():
    bank, slot = one(ADAPTIVE)
    r = bank.step(slot, np.array([30.0]), np.array([50.0]), np.array([0.0]))
    assert not r.saturated[0]
    r = bank.step(slot, np.array([30.0]), np.array([50.0]), np.array([0.5]))
    assert r.saturated[0]
    assert r.allocation[0] >= 1.5 * 50.0


def exceedance(params: FilterParams, demand: np.ndarray) -> tuple[float, float]:
    """Open loop: share of intervals whose demand exceeded the allocation, and final c."""
    bank, slot = one(params)
    over = []
    for y in demand:
        r = bank.step(slot, np.array([y]))
        over.append(y > r.allocation_in_force[0])
    return float(np.mean(over[100:])), float(r.c[0])


def test_headroom_follows_the_target_exceedance():
    rng = np.random.default_rng(11)
    demand = 50 * rng.lognormal(0, 0.15, size=3000)
    wide = replace(ADAPTIVE, c_min=0.3, c_max=1.0)
    loose, c_loose = exceedance(replace(wide, target_exceedance=0.2), demand)
    tight, c_tight = exceedance(replace(wide, target_exceedance=0.02), demand)
    paper, _ = exceedance(FilterParams(filter="kalman"), demand)
    assert c_tight < c_loose
    assert tight < paper < loose
    assert 0.1 < loose < 0.35
    assert tight < 0.06


def test_smooth_demand_gets_little_headroom_noisy_demand_more():
    rng = np.random.default_rng(2)
    _, c_smooth = exceedance(ADAPTIVE, 50 + rng.normal(0, 0.2, size=300))
    _, c_noisy = exceedance(ADAPTIVE, 50 * rng.lognormal(0, 0.3, size=300))
    assert c_smooth > 0.97  # an additive headroom of a few tenths of a point, not 1/c - 1
    assert ADAPTIVE.c_min <= c_noisy < 0.8


@pytest.mark.parametrize("target", [0.01, 0.05, 0.1])
def test_realised_exceedance_tracks_the_target(target):
    """The debt's feedback holds the share of intervals over the allocation near the target,
    on noise and on a demand with steps the window's quantile alone does not foresee."""
    rng = np.random.default_rng(7)
    level = np.repeat(rng.uniform(30, 70, size=20), 100)  # a new level every 100 intervals
    demand = level * rng.lognormal(0, 0.1, size=2000)
    realised, _ = exceedance(replace(ADAPTIVE, target_exceedance=target), demand)
    assert abs(realised - target) < 0.01
    without, _ = exceedance(
        replace(ADAPTIVE, target_exceedance=target, calibration_gain=0.0), demand
    )
    assert abs(realised - target) < abs(without - target)


def test_debt_is_bounded():
    debt = np.zeros(3)
    for _ in range(100):
        debt = ad.next_debt(debt, np.array([1.0, 0.0, 0.0]), np.array([0.05, 0.05, 0.0]))
    assert debt.tolist() == [ad.DEBT, -ad.CREDIT, 0.0]


def test_without_a_cap_usage_near_the_allocation_is_not_saturation():
    """Replay of an uncapped trace: the usage is the demand, nothing is censored."""
    bank, slot = one(ADAPTIVE)
    for _ in range(10):
        r = bank.step(slot, np.array([50.0]))
    r = bank.step(slot, np.array([r.allocation[0]]))
    assert not r.saturated[0]
    r = bank.step(slot, np.array([r.allocation[0]]), np.array([r.allocation[0]]))
    assert r.saturated[0]  # the same usage at a cap in force is


def test_caps_fall_by_at_most_max_drop_per_interval():
    bank, slot = one(ADAPTIVE)
    for _ in range(30):
        r = bank.step(slot, np.array([80.0]))
    allocs = [r.allocation[0]]
    for _ in range(6):
        r = bank.step(slot, np.array([10.0]))
        allocs.append(r.allocation[0])
    steps = np.array(allocs[1:]) / np.array(allocs[:-1])
    assert np.all(steps >= 1 - ADAPTIVE.max_drop - 1e-9)
    assert allocs[-1] == ADAPTIVE.a_min  # it does get there


def test_the_first_caps_fall_to_the_paper_allocation_at_once():
    """Before MIN_ERRORS errors the cap in force is none of adaptive's choosing (a_max, or
    what the host had): the first allocations are its predictor's x / c, as the paper's."""
    bank, slot = one(ADAPTIVE)
    paper, paper_slot = one(replace(ADAPTIVE, filter="kalman"))
    cap = paper_cap = ADAPTIVE.a_max
    for k in range(1, ad.MIN_ERRORS):
        r = bank.step(slot, np.array([12.0]), np.array([cap]))
        p = paper.step(paper_slot, np.array([12.0]), np.array([paper_cap]))
        assert r.allocation[0] == pytest.approx(p.allocation[0]), k  # not 100 -> 50 -> 25
        cap, paper_cap = r.allocation[0], p.allocation[0]
    assert cap == ADAPTIVE.a_min


def test_max_drop_help_states_the_errors_the_slow_fall_waits_for():
    """params.py cannot import adaptive (a cycle): its help repeats MIN_ERRORS, checked here."""
    (max_drop,) = (f for f in fields(FilterParams) if f.name == "max_drop")
    assert f"once {ad.MIN_ERRORS} errors exist" in declaration(max_drop)["help"]


def test_paper_filters_are_unchanged_by_the_adaptive_inputs():
    """cap and throttled are adaptive's (and the guard's) inputs only: kalman with guard off
    gives the same either way."""
    rng = np.random.default_rng(4)
    ys = rng.uniform(0, 100, size=40)
    a, sa = one(FilterParams(filter="kalman", guard="off"))
    b, sb = one(FilterParams(filter="kalman", guard="off"))
    for y in ys:
        ra = a.step(sa, np.array([y]))
        rb = b.step(sb, np.array([y]), np.array([20.0]), np.array([0.9]))
        assert ra.allocation[0] == rb.allocation[0]
        assert not rb.saturated[0]


class CensoringBackend(ScriptedBackend):
    """Usage cannot exceed the cap in force (what Xen and CFS do), with throttle counters."""

    def __init__(self, clock: ManualClock) -> None:
        super().__init__(clock)
        self.demand: dict = {}
        self.periods = 0
        self.throttled = 0

    def poll(self):
        for ref, d in self.demand.items():
            cap = self.caps[ref] or 100 * self.vcpus[ref]
            self.usage[ref] = min(d, cap)
            self.periods += 10
            self.throttled += 10 if d > cap else 0
        counters = Throttling(self.periods, self.throttled, 0.0, self.clock.now())
        return replace(super().poll(), throttling=tuple((r, counters) for r in self.demand))


def intervals_to_cover(filter_name: str, guard: str = "off") -> tuple[int, list]:
    clock = ManualClock()
    backend = CensoringBackend(clock)
    ref = backend.add("web", 3, 30.0)
    backend.demand[ref] = 30.0
    config = Config(controller=FilterParams(filter=filter_name, guard=guard))
    loop = ControlLoop(config, backend, clock, Metrics(process=False))
    loop.start()
    interval(loop, clock, 30)
    backend.demand[ref] = 90.0
    snaps = []
    for n in range(1, 30):
        snaps.append(interval(loop, clock).domains[0])
        if backend.caps[ref] >= 90:
            return n, snaps
    return 99, snaps


def test_closed_loop_a_censored_step_is_caught_faster():
    n_kalman, _ = intervals_to_cover("kalman")  # the paper's kalman: guard off
    n_adaptive, snaps = intervals_to_cover("adaptive")
    assert n_adaptive < n_kalman
    assert snaps[0].saturated is True  # the loop passed the cap in force and the throttling
    assert snaps[0].c is not None
