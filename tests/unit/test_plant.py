"""The closed-loop simulated host (viresad/lab/plant.py): closed loop, calibration, seeds.

The calibration facts are the issue's targets (docs/research.md, "The simulated host"),
asserted where they are deterministic per seed."""

import numpy as np
import pytest

from viresad.clock import ManualClock
from viresad.lab.experiment import knee_clients, run_controller
from viresad.lab.plant import PlantBackend, PlantConfig
from viresad.lab.reproduction import paper_params, usage_noise


def plant(seconds: int, caps=(), **config) -> PlantBackend:
    p = PlantBackend(PlantConfig(**config), ManualClock())
    p.start()
    for ref, cap in zip(p.refs, caps, strict=False):
        p.set_cap(ref, cap)
    for _ in range(seconds):
        p.step_second()
    return p


def test_deterministic_per_seed():
    a = plant(300, seed=4).record
    assert plant(300, seed=4).record == a
    assert plant(300, seed=5).record != a


def test_closed_loop_a_slow_tier_lowers_the_request_rate():
    free = plant(200, static_clients=1200).record[50:]
    capped = plant(200, caps=(60,), static_clients=1200).record[50:]
    rate_free = np.mean([s.completed for s in free])
    rate_capped = np.mean([s.completed for s in capped])
    # 1,200 clients thinking 7 s ask ~165 requests/s; 60 % of a CPU serves ~122
    assert rate_free == pytest.approx(1200 / 7.25, rel=0.03)
    assert rate_capped == pytest.approx(0.60 / 0.0049, rel=0.03)
    assert np.mean([s.rt_s for s in capped]) > 2.0  # the rest of the clients wait in the queue
    assert max(s.usage_pct[0] for s in capped) <= 60.0 + 1e-9


def test_knee_of_fig3():
    knee, curve = knee_clients(seed=1)
    assert 1250 <= knee <= 1450
    mrt = [m for _, m in curve]
    assert mrt == sorted(mrt)  # grows with the clients


def test_usage_noise_within_the_authors_traces():
    # 5-s usage differences of an uncapped tier at 1,000 clients: 4-7 points as in
    # ../shared/data/viresa-rubis (their std: 4.1-8.7)
    assert 4.0 <= usage_noise(seed=2, clients=1000) <= 7.0


def test_the_oracle_looks_ahead_with_the_same_draws():
    p = plant(30, static_clients=900)
    ahead = p.uncapped_usage_pct(5)
    for _ in range(5):
        p.step_second()
    seen = np.mean([s.usage_pct for s in p.record[-5:]], axis=0)
    assert ahead == pytest.approx(tuple(seen))


def test_wl1_usage_like_the_papers_table_and_wl2_heavier():
    p = paper_params()  # the paper's filters exactly (no guard)
    _, k1 = run_controller("kalman", "wl1", 1, p)
    _, k2 = run_controller("kalman", "wl2", 1, p)
    assert 60 <= k1.usage_pct["web"] <= 70 and 15 <= k1.usage_pct["db"] <= 20  # 63 / 17
    assert k2.completed_requests > k1.completed_requests  # the paper: CR(WL2) > CR(WL1)
    _, s1 = run_controller("static", "wl1", 1, p)
    _, s2 = run_controller("static", "wl2", 1, p)
    assert s2.completed_requests > s1.completed_requests


def test_static_and_oracle_hold_the_slo_on_wl1():
    p = paper_params()  # the paper's filters exactly (no guard)
    for seed in (1, 2):
        assert run_controller("static", "wl1", seed, p)[1].slo_obedience >= 0.97
        assert run_controller("oracle", "wl1", seed, p)[1].slo_obedience >= 0.95


def test_mrt_against_c_like_fig6():
    mrt = {
        c: run_controller("kalman", "wl1", 1, paper_params(c=c), static_clients=1000)[1].mean_mrt_s
        for c in (0.7, 0.8, 0.9, 0.95)
    }
    # steeper above 0.8 than below (docs/research.md: the paper's "flat" below is not met),
    # and the SLO crossed between 0.8 and 0.9
    assert mrt[0.9] - mrt[0.8] > 1.5 * (mrt[0.8] - mrt[0.7]) > 0
    assert mrt[0.8] < 0.5 < mrt[0.9] < mrt[0.95]
