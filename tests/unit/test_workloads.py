"""The paper's workloads (viresad/workloads.py): the schedule, WL2's burstiness, the registry."""

import numpy as np
import pytest

from viresad.workloads import WL1, WL2, WORKLOADS


def test_the_papers_schedule():
    t = np.array([0.0, 49.9, 50.0, 124.9, 125.0, 149.9, 150.0, 224.9, 225.0, 249.9])
    assert list(WL1.clients(t)) == [700, 700, 1200, 1200, 700, 700, 1200, 1200, 700, 700]
    assert list(WL1.clients(t + 250.0)) == list(WL1.clients(t))  # repeats every period
    # other counts on the same schedule, broadcast per domain (rows: time, columns: domain)
    both = WL1.clients(np.array([[10.0], [60.0]]), np.array([350.0, 1.0]), np.array([250.0, 0.0]))
    assert both.tolist() == [[350.0, 1.0], [600.0, 1.0]]
    assert WL1.step_fraction == pytest.approx(150 / 250)
    assert WL1.think_s == 7.0 and WL1.period_s == 250.0


def test_wl2_is_wl1_with_burstiness():
    assert WL2.clients(np.arange(250.0)).tolist() == WL1.clients(np.arange(250.0)).tolist()
    assert WL1.burstiness_sigma == 0.0 and WL2.burstiness_sigma == 0.4
    z = np.random.default_rng(3).standard_normal(200_000)
    assert WL1.burst_factor(z).tolist() == [1.0] * len(z)
    factor = WL2.burst_factor(z)
    assert factor.mean() == pytest.approx(1.0, abs=0.005)  # mean one
    assert np.log(factor).std() == pytest.approx(0.4, rel=0.01)


def test_registry_by_name():
    assert WORKLOADS == {"wl1": WL1, "wl2": WL2}
    assert all(name == w.name for name, w in WORKLOADS.items())
