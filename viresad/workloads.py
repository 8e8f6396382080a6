"""The paper's workloads, WL1 and WL2, declared once (docs/paper-notes.md, "RUBiS client").

A workload is a client schedule: `base_clients`, plus `step_clients` while the model time
t (seconds, t mod `period_s`) is in one of `step_windows_s`, repeating every `period_s`;
each client thinks `think_s` on average between requests. The paper's: 700 clients,
+500 during samples 10-25 and 30-45 of 5 s ([50, 125) and [150, 225) s), 250 s, the
TPC-W think time of 7 s on average.

WL1's exponential think time (mean 7 s over hundreds of clients) makes the aggregate
smooth. The paper only says WL2 uses "a custom think time" from the RUBiS workload files;
its SISO mean response times are 3-4x WL1's at the same client counts, i.e. burstier load.
WL2 is therefore WL1's schedule times a mean-one lognormal factor, exp(s Z - s^2/2) with
s = `burstiness_sigma` = 0.4 (about 40 % per second, 18 % over a 5-s interval); who draws
the Z (per sample on the simulated host, per second of think times on the testbed) is the
user's business.

Users: the fake backend (`demand: {model: wl1|wl2}`), the lab (viresad.lab.experiment, the
testbed's client schedule) and benchmarks/realxen_wl1.py. This module is part of the daemon
core's world: it imports nothing from viresad, and nothing from the lab.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["WL1", "WL2", "WORKLOADS", "Workload"]


@dataclass(frozen=True)
class Workload:
    name: str
    base_clients: int
    step_clients: int  # added during the step windows
    step_windows_s: tuple[tuple[float, float], ...]  # [lo, hi) within a period, seconds
    period_s: float  # the paper's experiment length; the schedule repeats
    think_s: float  # mean think time of one client
    burstiness_sigma: float = 0.0  # log-std of the multiplicative burstiness; 0 = none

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

    def burst_factor(self, z: np.ndarray) -> np.ndarray:
        """Mean-one lognormal factors of standard normals z (all ones without burstiness)."""
        s = self.burstiness_sigma
        return np.exp(s * np.asarray(z, dtype=float) - 0.5 * s**2)


WL1 = Workload(
    name="wl1",
    base_clients=700,
    step_clients=500,
    step_windows_s=((50.0, 125.0), (150.0, 225.0)),  # samples 10-25 and 30-45 of 5 s
    period_s=250.0,
    think_s=7.0,
)
WL2 = replace(WL1, name="wl2", burstiness_sigma=0.4)

WORKLOADS: dict[str, Workload] = {w.name: w for w in (WL1, WL2)}
