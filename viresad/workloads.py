"""The paper's workloads, WL1 and WL2, declared once (docs/paper-notes.md, "RUBiS client").

A workload is a client schedule: `base_clients`, plus `step_clients` while the model time
t (seconds, t mod `period_s`) is in one of `step_windows_s`, repeating every `period_s`;
and a think model, how long a client waits between a response and its next request:

* `exponential` (WL1): TPC-W's think time, min(Exp(`think_s`), `think_max_s`) = min(Exp(7 s),
  70 s), as RUBiS's client draws it with its TPC-W think time on.
* `transition` (WL2): the paper's "custom think time which is included in the default RUBiS
  workload files": the per-state "Transition waiting time" column of the RUBiS transition
  table (viresad/lab/testbed/browse_only_transitions.txt, milliseconds), deterministic per
  page, 0 after a Back or End-of-Session transition. `think_s` is then the mean wait per
  request of the table's walk, 3.95 s: measured by viresad.lab.plant.transition_mean_think_s
  and pinned by tests/unit/test_workloads.py (the daemon core must not import viresad.lab,
  so the figure is a constant here, checked against the table there).

The paper's schedule: 700 clients, +500 during samples 10-25 and 30-45 of 5 s ([50, 125)
and [150, 225) s), 250 s. WL2's shorter mean think time makes it the heavier workload (the
paper's WL2 completes more requests than WL1, at 3.5x the mean RT).

Users: the fake backend (`demand: {model: wl1|wl2}`, open loop: a WL2 client issues
WL1.think_s / WL2.think_s times a WL1 client's requests), the lab (viresad.lab.plant, the
closed-loop simulated host; the testbed's client) and benchmarks/realxen_wl1.py. This
module is part of the daemon core's world: it imports nothing from viresad, and nothing
from the lab.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["THINK_MODELS", "WL1", "WL2", "WORKLOADS", "Workload"]

THINK_MODELS = ("exponential", "transition")
TPCW_THINK_S = 7.0  # TPC-W's mean think time, WL1's: the reference client of request_rate_factor


@dataclass(frozen=True)
class Workload:
    name: str
    base_clients: int
    step_clients: int  # added during the step windows
    step_windows_s: tuple[tuple[float, float], ...]  # [lo, hi) within a period, seconds
    period_s: float  # the paper's experiment length; the schedule repeats
    think_s: float  # mean think time of one client, per request
    think_model: str = "exponential"  # one of THINK_MODELS (module docstring)
    think_max_s: float = 70.0  # truncation of the exponential think time (TPC-W)

    def __post_init__(self) -> None:
        if self.think_model not in THINK_MODELS:
            raise ValueError(f"think_model must be one of {THINK_MODELS}, got {self.think_model!r}")

    def in_step(self, t_s: np.ndarray) -> np.ndarray:
        """True where model time t (seconds) is in a step window."""
        phase = np.mod(np.asarray(t_s, dtype=float), self.period_s)
        high = np.zeros(phase.shape, dtype=bool)
        for lo, hi in self.step_windows_s:
            high |= (phase >= lo) & (phase < hi)
        return high

    def clients(
        self,
        t_s: np.ndarray,
        base_clients: float | np.ndarray | None = None,
        step_clients: float | np.ndarray | None = None,
    ) -> np.ndarray:
        """Client count at model time t; other base and step counts (scalars or arrays that
        broadcast against t, e.g. one per domain) follow the same schedule."""
        base = self.base_clients if base_clients is None else base_clients
        step = self.step_clients if step_clients is None else step_clients
        return base + step * self.in_step(t_s)

    @property
    def step_fraction(self) -> float:
        """Fraction of a period spent in the step windows (for time averages)."""
        return sum(hi - lo for lo, hi in self.step_windows_s) / self.period_s

    @property
    def request_rate_factor(self) -> float:
        """Requests a client issues per TPC-W client's (an open-loop demand scales with it)."""
        return TPCW_THINK_S / self.think_s


WL1 = Workload(
    name="wl1",
    base_clients=700,
    step_clients=500,
    step_windows_s=((50.0, 125.0), (150.0, 225.0)),  # samples 10-25 and 30-45 of 5 s
    period_s=250.0,
    think_s=TPCW_THINK_S,
)
# think_s: the transition table's mean wait per request (module docstring)
WL2 = replace(WL1, name="wl2", think_model="transition", think_s=3.95)

WORKLOADS: dict[str, Workload] = {w.name: w for w in (WL1, WL2)}
