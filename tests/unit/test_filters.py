"""Hand-computed steps of each filter (defaults: P0=10, W0=4, V=1, theta=0.7, sigma=100), and
the registry of filters."""

import inspect
import math
import subprocess
import sys

import numpy as np
import pytest

from viresad import filters
from viresad.filters.bank import MimoGroup, SisoBank
from viresad.params import FilterParams


def run(params: FilterParams, ys):
    bank = SisoBank()
    slot = bank.add(params)
    out = []
    for y in ys:
        r = bank.step(np.array([slot]), np.array([y]))
        out.append((float(r.prediction[0]), float(r.allocation[0]), float(r.gain[0])))
    return bank, slot, out


def test_initial_allocation_is_a_max():
    bank = SisoBank()
    slot = bank.add(FilterParams())
    assert bank.alloc[slot] == 100.0
    assert bank.p_prior[slot] == 14.0  # P(1|0) = P0 + W0


def test_kalman_two_steps():
    _, _, out = run(FilterParams(filter="kalman"), [30.0, 40.0])
    k1 = 14 / 15
    x1 = 100 + k1 * (30 - 100)
    assert out[0][0] == pytest.approx(x1)
    assert out[0][1] == pytest.approx(x1 / 0.8)
    assert out[0][2] == pytest.approx(k1)
    p1 = (1 - k1) * 14
    pp2 = p1 + 4  # fewer than T differences: W = W0
    k2 = pp2 / (pp2 + 1)
    x2 = x1 + k2 * (40 - x1)
    assert out[1][0] == pytest.approx(x2)
    assert out[1][2] == pytest.approx(k2)


def test_hinf_printed_equation_gain_above_one_and_clamp():
    _, _, out = run(FilterParams(filter="hinf"), [30.0, 40.0])
    d1 = 1 - 0.7 * 14 + 14 / 1
    k1 = 14 / d1
    assert k1 > 1
    assert out[0][2] == pytest.approx(k1)
    assert out[0][0] == 0.0  # 100 + 2.69 * (30 - 100) < 0, clamped to 0
    assert out[0][1] == 20.0  # a_min
    pp2 = 14 / d1 + 4
    d2 = 1 - 0.7 * pp2 + pp2
    k2 = pp2 / d2
    assert out[1][0] == pytest.approx(0 + k2 * 40)
    assert out[1][1] == 100.0  # 89 / 0.8 > a_max


def test_hinf_without_clamp_overshoots():
    _, _, out = run(FilterParams(filter="hinf", clamp_state=False), [30.0])
    assert out[0][0] == pytest.approx(100 + (14 / 5.2) * (30 - 100))
    assert out[0][0] < 0
    assert out[0][1] == 20.0


def test_mcckf_one_step():
    _, _, out = run(FilterParams(filter="mcckf"), [30.0])
    big_l = math.exp(-((30 - 100) ** 2 / 1) / (2 * 100**2))
    k = big_l * 14 / (1 + big_l * 14)
    assert out[0][2] == pytest.approx(k)
    assert out[0][0] == pytest.approx(100 + k * (30 - 100))


def test_mcckf_small_sigma_keeps_initial_allocation():
    # The paper: sigma = 1 or 10 make the gain near 0 and keep the initial allocation (100 %).
    _, _, out = run(FilterParams(filter="mcckf", sigma=1.0), [30.0, 35.0, 25.0])
    assert all(a == 100.0 for _, a, _ in out)


def test_last_and_process_noise_window():
    ys = [10.0, 20.0, 40.0, 30.0, 50.0, 60.0]
    bank, slot, out = run(FilterParams(filter="last"), ys)
    assert [p for p, _, _ in out] == ys
    assert out[0][1] == 20.0  # 10 / 0.8 = 12.5 < a_min
    z = [10, 20, -10, 20, 10]  # the last T = 5 differences
    w = (sum(v * v for v in z) / 5 - (sum(z) / 5) ** 2) / 5  # eq. (variance), with the 1/T
    assert w == pytest.approx(24.0)
    assert bank.p_prior[slot] == pytest.approx(10 + w)  # last keeps P = P0


def test_process_noise_uses_w0_until_window_is_full():
    bank, slot, _ = run(FilterParams(filter="last"), [10.0, 20.0, 40.0, 30.0, 50.0])
    assert bank.p_prior[slot] == pytest.approx(14.0)  # only 4 differences so far


def test_floor_at_usage():
    params = FilterParams(filter="kalman", floor_at_usage=True, c=1.0)
    _, _, out = run(params, [30.0, 90.0])
    assert out[1][1] >= 90.0
    _, _, plain = run(FilterParams(filter="kalman", c=1.0), [30.0, 90.0])
    assert plain[1][1] < 90.0


def test_reset_one_domain_leaves_others():
    bank = SisoBank()
    a, b = bank.add(FilterParams()), bank.add(FilterParams(filter="hinf"))
    for y in (30.0, 35.0, 40.0):
        bank.step(np.array([a, b]), np.array([y, y]))
    before = (bank.x_prior[b], bank.p_prior[b], bank.alloc[b])
    bank.reset(a)
    assert bank.alloc[a] == 100.0 and bank.x_prior[a] == 100.0 and bank.p_prior[a] == 14.0
    assert (bank.x_prior[b], bank.p_prior[b], bank.alloc[b]) == before


def test_slots_are_reused_and_bank_grows():
    bank = SisoBank(capacity=1)
    slots = [bank.add(FilterParams(window=w)) for w in (2, 7, 3)]
    assert len(set(slots)) == 3 and bank.capacity >= 3
    bank.remove(slots[1])
    assert bank.add(FilterParams()) == slots[1]
    bank.remove(slots[0])
    with pytest.raises(KeyError):
        bank.remove(slots[0])


def test_mimo_kalman_two_domains_hand_computed():
    g = MimoGroup(FilterParams(filter="kalman", window=100), 2)
    r = g.step(np.array([30.0, 60.0]))
    k = 14 / 15
    assert np.allclose(r.gain, [k, k])
    assert np.allclose(r.prediction, [100 + k * (30 - 100), 100 + k * (60 - 100)])


def test_mimo_covariance_window():
    g = MimoGroup(FilterParams(filter="last", window=2), 2)
    for y in ([10, 10], [20, 15], [40, 35]):
        g.step(np.array(y, dtype=float))
    z = np.array([[10, 5], [20, 20]], dtype=float)
    centred = z - z.mean(axis=0)
    w = centred.T @ centred / 2  # eq. (covariance): population covariance, no extra 1/T
    assert np.allclose(g.p_prior, 10 * np.eye(2) + w)


def test_mimo_hinf_and_mcckf_gains():
    p = FilterParams(filter="hinf", theta=0.1, window=100)
    g = MimoGroup(p, 2)
    r = g.step(np.array([30.0, 60.0]))
    d = 1 - 0.1 * 14 + 14
    assert np.allclose(r.gain, [14 / d, 14 / d])
    g = MimoGroup(FilterParams(filter="mcckf", window=100), 2)
    r = g.step(np.array([30.0, 60.0]))
    big_l = math.exp(-((70**2 + 40**2) / 1) / (2 * 100**2))  # e' V^-1 e over both domains
    assert np.allclose(r.gain, [big_l * 14 / (1 + big_l * 14)] * 2)


GAIN_ARGS = ["p_prior", "p_post_old", "innovation", "v", "theta", "sigma"]


@pytest.mark.parametrize("name", filters.PAPER_FILTERS)
def test_each_registered_name_loads_a_module_with_the_filter_interface(name):
    module = filters.get(name)
    assert module.__name__ == f"viresad.filters.{name}"
    assert filters.get(name) is module
    for function in ("siso_gain", "mimo_gain"):
        assert list(inspect.signature(getattr(module, function)).parameters) == GAIN_ARGS
    # Vectorised over domains: one (K, P) per domain, each that domain's own.
    args = {
        "p_prior": np.array([14.0, 3.0]),
        "p_post_old": np.array([10.0, 1.0]),
        "innovation": np.array([-70.0, 5.0]),
        "v": np.array([1.0, 2.0]),
        "theta": np.array([0.7, 0.1]),
        "sigma": np.array([100.0, 10.0]),
    }
    k, p = module.siso_gain(**args)
    k1, p1 = module.siso_gain(**{a: x[1:] for a, x in args.items()})
    assert k.shape == p.shape == (2,)
    assert np.allclose([k[1], p[1]], [k1[0], p1[0]])


def test_an_unknown_filter_name_is_refused():
    with pytest.raises(KeyError, match="unknown filter 'adaptive'"):
        filters.get("adaptive")
    with pytest.raises(KeyError):
        MimoGroup(FilterParams(filter="adaptive"), 2)


def test_the_configuration_layer_imports_no_filter_numerics():
    """params reads the filter names from the registry, which loads no filter on import."""
    code = (
        "import sys, viresad.params; "
        "print(sorted(m for m in sys.modules if m.startswith('viresad.filters.')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "[]"


def test_add_many_leaves_each_slot_as_add_does():
    from viresad.filters.bank import SisoBank

    params = FilterParams(filter="adaptive", guard="probe")
    one, many = SisoBank(capacity=2), SisoBank(capacity=2)
    for bank in (one, many):  # a freed slot is reused first, then the bank grows
        bank.remove(bank.add(FilterParams()))
    slots_one = np.array([one.add(params) for _ in range(5)])
    slots_many = many.add_many(params, 5)
    assert sorted(slots_one.tolist()) == sorted(slots_many.tolist())
    y = np.array([10.0, 30.0, 50.0, 70.0, 90.0])
    for _ in range(3):
        a = one.step(slots_one, y, cap=np.full(5, 40.0))
        b = many.step(slots_many, y, cap=np.full(5, 40.0))
        np.testing.assert_array_equal(a.allocation, b.allocation)
        np.testing.assert_array_equal(a.prediction, b.prediction)
