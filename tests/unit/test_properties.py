"""Hypothesis properties of the filter bank (see issue: controllers)."""

from dataclasses import replace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from viresad import filters
from viresad.filters.bank import MimoGroup, SisoBank, siso_update
from viresad.filters.reference import ScalarFilter
from viresad.params import FILTERS, PAPER_FILTERS, FilterParams

usage = st.floats(min_value=0.0, max_value=400.0, allow_nan=False)


@st.composite
def params(draw, filters=FILTERS):
    a_max = draw(st.floats(min_value=1.0, max_value=400.0))
    a_min = draw(st.floats(min_value=0.5, max_value=a_max))
    v = draw(st.floats(min_value=0.1, max_value=50.0))
    p = FilterParams(
        filter=draw(st.sampled_from(filters)),
        p0=draw(st.floats(min_value=0.01, max_value=1000.0)),
        w0=draw(st.floats(min_value=0.0, max_value=1000.0)),
        v=v,
        window=draw(st.integers(min_value=2, max_value=12)),
        theta=draw(st.floats(min_value=0.0, max_value=0.99 / v)),
        sigma=draw(st.floats(min_value=0.5, max_value=1e4)),
        c=draw(st.floats(min_value=0.05, max_value=1.0)),
        a_min=a_min,
        a_max=a_max,
        x0=draw(st.none() | st.floats(min_value=0.0, max_value=a_max)),
        clamp_state=draw(st.booleans()),
        floor_at_usage=draw(st.booleans()),
        guard="off",  # reference.py is Algorithm 1 (and adaptive); the guard: test_guard.py
    )
    if p.filter == "adaptive":
        c_min = draw(st.floats(min_value=0.05, max_value=1.0))
        p = replace(
            p,
            predictor=draw(st.sampled_from(PAPER_FILTERS)),
            estimate_v=draw(st.booleans()),
            v_window=draw(st.integers(min_value=3, max_value=30)),
            target_exceedance=draw(st.floats(min_value=0.001, max_value=0.5)),
            error_window=draw(st.integers(min_value=5, max_value=60)),
            c_min=c_min,
            c_max=draw(st.floats(min_value=c_min, max_value=1.0)),
            saturation_margin=draw(st.floats(min_value=0.0, max_value=0.4)),
            throttle_threshold=draw(st.floats(min_value=0.01, max_value=1.0)),
            saturation_growth=draw(st.floats(min_value=1.0, max_value=3.0)),
            max_drop=draw(st.floats(min_value=0.01, max_value=1.0)),
        )
    assert p.problems() == []
    return p


caps = st.none() | st.just(float("nan")) | st.floats(min_value=1.0, max_value=400.0)
shares = st.none() | st.floats(min_value=0.0, max_value=1.0)


@settings(max_examples=150, deadline=None)
@given(params(), st.lists(usage, min_size=1, max_size=40))
def test_allocation_always_within_bounds(p, ys):
    bank = SisoBank()
    slot = bank.add(p)
    for y in ys:
        a = bank.step(np.array([slot]), np.array([y])).allocation[0]
        assert p.a_min <= a <= p.a_max


@settings(max_examples=100, deadline=None)
@given(params(("kalman",)), st.lists(usage, min_size=1, max_size=30))
def test_hinf_with_tiny_theta_equals_kalman(p, ys):
    k = ScalarFilter(p)
    h = ScalarFilter(FilterParams(**{**vars(p), "filter": "hinf", "theta": 1e-12}))
    for y in ys:
        assert np.allclose(k.step(y), h.step(y), rtol=1e-6, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(params(("kalman",)), st.lists(usage, min_size=1, max_size=30))
def test_mcckf_with_huge_sigma_equals_kalman(p, ys):
    k = ScalarFilter(p)
    m = ScalarFilter(FilterParams(**{**vars(p), "filter": "mcckf", "sigma": 1e12}))
    for y in ys:
        assert np.allclose(k.step(y), m.step(y), rtol=1e-6, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(params(), min_size=1, max_size=8),
    st.data(),
)
def test_bank_equals_loop_of_single_filters(ps, data):
    n_steps = data.draw(st.integers(min_value=1, max_value=25))
    bank = SisoBank(capacity=1)
    slots = [bank.add(p) for p in ps]
    refs = [ScalarFilter(p) for p in ps]
    reset_at = data.draw(st.integers(min_value=0, max_value=n_steps))
    for k in range(n_steps):
        if k == reset_at:  # a reboot of domain 0 only
            bank.reset(slots[0])
            refs[0] = ScalarFilter(ps[0])
        # Each interval, a random subset of domains has a measurement.
        present = data.draw(st.lists(st.booleans(), min_size=len(ps), max_size=len(ps)))
        idx = [i for i, on in enumerate(present) if on]
        ys = [data.draw(usage) for _ in idx]
        if not idx:
            continue
        # What the loop passes: the cap in force (NaN: unknown) and the throttled share.
        cap = [data.draw(caps) for _ in idx] if data.draw(st.booleans()) else None
        thr = [data.draw(shares) for _ in idx] if data.draw(st.booleans()) else None
        cap_pct = None if cap is None else np.array([np.nan if c is None else c for c in cap])
        share = None if thr is None else np.array([np.nan if t is None else t for t in thr])
        r = bank.step(np.array([slots[i] for i in idx]), np.array(ys), cap_pct, share)
        for j, i in enumerate(idx):
            before = refs[i].allocation
            pred, alloc = refs[i].step(
                ys[j], None if cap is None else cap[j], None if thr is None else thr[j]
            )
            assert r.saturated[j] == refs[i].saturated
            assert np.isclose(r.c[j], refs[i].c, rtol=1e-9, atol=1e-9)
            assert np.isclose(r.allocation_in_force[j], before, rtol=1e-9, atol=1e-9)
            assert np.isclose(r.prediction[j], pred, rtol=1e-9, atol=1e-9)
            assert np.isclose(r.allocation[j], alloc, rtol=1e-9, atol=1e-9)
            assert np.isclose(r.gain[j], refs[i].gain, rtol=1e-9, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(params(PAPER_FILTERS), st.lists(usage, min_size=1, max_size=30))
def test_mimo_with_one_domain_and_fixed_w_equals_siso(p, ys):
    # A window longer than the run keeps W = W0 (a fixed W) in both forms.
    p = FilterParams(**{**vars(p), "window": 1000})
    siso, mimo = ScalarFilter(p), MimoGroup(p, 1)
    for y in ys:
        pred, alloc = siso.step(y)
        r = mimo.step(np.array([y]))
        assert np.isclose(r.prediction[0], pred, rtol=1e-7, atol=1e-7)
        assert np.isclose(r.allocation[0], alloc, rtol=1e-7, atol=1e-7)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(PAPER_FILTERS),
    st.floats(min_value=0.01, max_value=1000),
    st.floats(min_value=-500, max_value=500),
    st.floats(min_value=0.1, max_value=10),
)
def test_each_filters_mimo_gain_with_one_domain_equals_its_siso_gain(name, p_prior, e, v):
    f = filters.get(name)
    theta = 0.5 / v
    ks, ps = f.siso_gain(
        np.array([p_prior]),
        np.array([3.0]),
        np.array([e]),
        np.array([v]),
        np.array([theta]),
        np.array([50.0]),
    )
    km, pm = f.mimo_gain(np.array([[p_prior]]), np.array([[3.0]]), np.array([e]), v, theta, 50.0)
    assert np.allclose([ks[0], ps[0]], [km[0, 0], pm[0, 0]], rtol=1e-9, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(PAPER_FILTERS),
            st.floats(min_value=-100, max_value=400),
            st.floats(min_value=0.01, max_value=1000),
            usage,
        ),
        min_size=1,
        max_size=12,
    )
)
def test_a_mixed_bank_updates_each_domain_with_its_own_filter(domains):
    names, x_prior, p_prior, y = (np.array(column) for column in zip(*domains, strict=True))
    n = len(names)
    v, theta, sigma, p_old = np.full(n, 2.0), np.full(n, 0.2), np.full(n, 50.0), np.full(n, 3.0)
    index = np.array([PAPER_FILTERS.index(name) for name in names], dtype=np.int8)
    x, p, k = siso_update(index, x_prior, p_prior, p_old, y, v, theta, sigma)
    for i, name in enumerate(names):
        one = slice(i, i + 1)
        k1, p1 = filters.get(name).siso_gain(
            p_prior[one], p_old[one], y[one] - x_prior[one], v[one], theta[one], sigma[one]
        )
        # equal up to rounding: numpy's vectorised exp may differ from its scalar path by an ulp
        assert np.allclose([k[i], p[i]], [k1[0], p1[0]], rtol=1e-12, atol=1e-12)
        assert np.isclose(x[i], x_prior[i] + k1[0] * (y[i] - x_prior[i]), rtol=1e-12, atol=1e-9)
