"""`viresad experiment`: the paper's closed-loop comparison, on the simulated host.

Two tiers (web, db) of one application follow the same client schedule (a workload of
viresad.workloads: WL1 or WL2). Each controller runs the real ControlLoop on the fake
backend under a virtual clock, so a run takes well under a second and the same seed gives
the same table. The metrics are the paper's (viresad.lab.results, docs/paper-notes.md):
the application's RT per 5-s window = web tier RT + db tier RT, from the fake backend's
plant; CR = completed requests of the closed-loop clients (each completes one request per
think time + RT; the workload's mean think time).

Controllers: the paper's filters (kalman, hinf, mcckf), `last` (last usage / c),
`static` (no control: allocation fixed at a_max) and `oracle` (the coming interval's true
demand / c: perfect prediction, the bound of this approach).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from viresad.allocation import allocate
from viresad.backends.fake import DemandConfig, FakeBackend, FakeConfig, FakeDomainConfig
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.filters.bank import BankStep
from viresad.lab.results import INTERVAL_S, TIERS, Summary, summarize, tier_columns
from viresad.loop import ControlLoop
from viresad.metrics import Metrics, Snapshot
from viresad.params import FILTERS, FilterParams
from viresad.workloads import WORKLOADS

CONTROLLERS = (*FILTERS, "static", "oracle")
# Per tier: CPU demand of one client (% of one CPU; 1,200 clients load the web tier to
# ~66 % and the db tier to ~30 %: the web tier is the bottleneck, as in the paper) and the
# service time of one request on an idle tier (the fake backend's queue RT model).
TIER_LOAD = {"web": (0.055, 0.04), "db": (0.025, 0.02)}


def simulated_host(workload: str, seed: int) -> FakeConfig:
    wl = WORKLOADS[workload]
    base = DemandConfig(model=wl.name, clients=wl.base_clients, step_clients=wl.step_clients)
    return FakeConfig(
        speedup=1.0,
        seed=seed,
        domains=tuple(
            FakeDomainConfig(
                name,
                vcpus=1,
                demand=replace(base, pct_per_client=TIER_LOAD[name][0]),
                noise_pct=2.0,
                service_time_s=TIER_LOAD[name][1],
            )
            for name in TIERS
        ),
    )


def controller_params(controller: str, params: FilterParams) -> FilterParams:
    """The controller's parameters: a filter's own, else `last`'s (static: a_min = a_max,
    so every allocation is a_max: no control; oracle: replaced by OracleEstimator)."""
    p = replace(params, filter=controller if controller in FILTERS else "last")
    return replace(p, a_min=p.a_max) if controller == "static" else p


class OracleEstimator:
    """Allocates the coming interval's true demand / c: no predictor can do better."""

    def __init__(self, backend: FakeBackend, config: Config, clock: ManualClock) -> None:
        self._backend, self._config, self._clock = backend, config, clock

    def step(
        self,
        names: Sequence[str],
        usage: np.ndarray,
        cap: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
    ) -> BankStep:
        now = self._clock.now()
        end = now + self._config.interval
        nxt = np.array([self._backend.true_demand_pct(n, now, end) for n in names])
        p = self._config.controller
        alloc = allocate(nxt, usage, p.c, p.a_min, p.a_max, p.floor_at_usage)
        n = len(names)
        return BankStep(
            tuple(names),
            usage,
            alloc,
            nxt,
            alloc,
            np.ones(n),
            np.full(n, p.c),
            np.zeros(n, dtype=bool),
        )

    def remove(self, name: str) -> None:
        pass


def run_controller(
    controller: str, workload: str, seed: int, params: FilterParams
) -> tuple[list[dict[str, float]], Summary]:
    """One closed-loop run of the workload's period; returns per-interval rows
    (viresad.lab.results) and the paper's summary figures."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}")
    wl = WORKLOADS[workload]
    fake = simulated_host(workload, seed)
    p = controller_params(controller, params)
    config = Config(
        backend="fake",
        sections={"fake": fake},
        controller=p,
        sample_period=1.0,
        interval=INTERVAL_S,
    )
    clock = ManualClock()
    backend = FakeBackend(fake, clock, sample_period_s=config.sample_period)
    estimator = None
    if controller == "oracle":
        estimator = lambda cfg: OracleEstimator(backend, cfg, clock)  # noqa: E731
    loop = ControlLoop(config, backend, clock, Metrics(process=False), estimator=estimator)
    loop.start()
    snaps: list[Snapshot] = []
    loop.run(threading.Event(), snaps.append, max_intervals=int(wl.period_s / INTERVAL_S))
    backend.close()
    rows = []
    for snap, tiers in zip(snaps, tier_columns(snaps, p.a_max), strict=True):
        t1 = snap.time_s
        clients = float(np.mean(wl.clients(np.arange(t1 - INTERVAL_S, t1) + 0.5)))
        row: dict[str, float] = {"interval": snap.interval, "time_s": t1, "clients": clients}
        row.update(tiers)
        mrt = sum(tiers[f"{n}_mrt_s"] for n in TIERS)
        row["mrt_s"] = mrt
        row["completed_requests"] = clients * INTERVAL_S / (wl.think_s + mrt)
        rows.append(row)
    return rows, summarize(controller, rows)
