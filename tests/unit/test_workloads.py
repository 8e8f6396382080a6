"""The paper's workloads (viresad/workloads.py): the schedule, the think models, the registry."""

import numpy as np
import pytest

from viresad.lab.plant import transition_mean_think_s, transition_waits_s
from viresad.lab.testbed.client import TransitionTable
from viresad.workloads import WL1, WL2, WORKLOADS, Workload


def test_the_papers_schedule():
    t = np.array([0.0, 49.9, 50.0, 124.9, 125.0, 149.9, 150.0, 224.9, 225.0, 249.9])
    assert list(WL1.clients(t)) == [700, 700, 1200, 1200, 700, 700, 1200, 1200, 700, 700]
    assert list(WL1.clients(t + 250.0)) == list(WL1.clients(t))  # repeats every period
    # other counts on the same schedule, broadcast per domain (rows: time, columns: domain)
    both = WL1.clients(np.array([[10.0], [60.0]]), np.array([350.0, 1.0]), np.array([250.0, 0.0]))
    assert both.tolist() == [[350.0, 1.0], [600.0, 1.0]]
    assert WL1.step_fraction == pytest.approx(150 / 250)
    assert WL1.think_s == 7.0 and WL1.period_s == 250.0


def test_wl2_is_wl1_schedule_with_the_transition_tables_think_times():
    assert WL2.clients(np.arange(250.0)).tolist() == WL1.clients(np.arange(250.0)).tolist()
    assert (WL1.think_model, WL2.think_model) == ("exponential", "transition")
    assert WL1.think_max_s == 70.0
    # WL2's think_s is the table's mean wait per request, within the walk's sampling error
    assert WL2.think_s == pytest.approx(transition_mean_think_s(), abs=0.02)
    assert WL2.think_s <= WL1.think_s  # the issue: WL2's mean think time is at most WL1's


def test_transition_walk_waits_are_the_tables():
    table = TransitionTable.packaged()
    waits = transition_waits_s(table, 20_000, seed=5)
    allowed = {0.0} | {ms / 1000.0 for ms in table.wait_ms.values()}
    assert set(np.unique(waits)) <= allowed
    assert waits[0] == 0.0  # a walk starts at Home without a wait
    assert 0.2 < np.mean(waits == 0.0) < 0.35  # Back and End of Session: no wait
    assert transition_waits_s(table, 500, seed=5).tolist() == waits[:500].tolist()


def test_think_model_is_checked():
    with pytest.raises(ValueError, match="think_model"):
        Workload("x", 1, 0, (), 10.0, 1.0, think_model="lognormal")


def test_registry_by_name():
    assert WORKLOADS == {"wl1": WL1, "wl2": WL2}
    assert all(name == w.name for name, w in WORKLOADS.items())
