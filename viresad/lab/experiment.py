"""`viresad experiment`: the paper's closed-loop comparison, on the simulated host.

Two tiers (web, db) of one application follow the same client schedule (WL1 or WL2: 700
clients, +500 during samples 10-25 and 30-45 of 5 s; 250 s). Each controller runs the real
ControlLoop on the fake backend under a virtual clock, so a run takes well under a second
and the same seed gives the same table. The metrics are the paper's (paper-notes.md):
mean response time per 5-s window (the application's RT = web tier RT + db tier RT, from
the fake backend's plant), SLO obedience = fraction of windows with mRT < 0.5 s, average
mRT = mean of the window means, CR = completed requests of the closed-loop clients
(each completes one request per think time + RT; mean think time 7 s).

Controllers: the paper's filters (kalman, hinf, mcckf), `last` (last usage / c),
`static` (no control: allocation fixed at a_max) and `oracle` (the coming interval's true
demand / c: perfect prediction, the bound of this approach).
"""

from __future__ import annotations

import csv
import json
import math
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from viresad.allocation import allocate
from viresad.backends.fake import FakeBackend, wl_clients
from viresad.clock import ManualClock
from viresad.config import Config, DemandConfig, FakeConfig, FakeDomainConfig
from viresad.filters.bank import BankStep
from viresad.loop import ControlLoop
from viresad.metrics import Metrics, Snapshot
from viresad.params import FILTERS, FilterParams

CONTROLLERS = (*FILTERS, "static", "oracle")
DURATION_S = 250.0
INTERVAL_S = 5.0
SLO_S = 0.5
THINK_S = 7.0
# Per tier: CPU demand of one client (% of one CPU; 1,200 clients load the web tier to
# ~66 % and the db tier to ~30 %: the web tier is the bottleneck, as in the paper) and the
# service time of one request on an idle tier (the fake backend's queue RT model).
TIERS = (("web", 0.055, 0.04), ("db", 0.025, 0.02))


@dataclass(frozen=True)
class Summary:
    controller: str
    completed_requests: float
    usage_pct: dict[str, float]
    allocation_pct: dict[str, float]
    mean_mrt_s: float
    slo_obedience: float


def simulated_host(workload: str, seed: int) -> FakeConfig:
    base = DemandConfig(model=workload, clients=700, step_clients=500)
    return FakeConfig(
        speedup=1.0,
        seed=seed,
        domains=tuple(
            FakeDomainConfig(
                name,
                vcpus=1,
                demand=replace(base, pct_per_client=per_client),
                noise_pct=2.0,
                service_time_s=service_s,
            )
            for name, per_client, service_s in TIERS
        ),
    )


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
        nxt = np.array([
            self._backend.true_demand_pct(n, now, now + self._config.interval) for n in names
        ])  # fmt: skip
        p = self._config.controller
        alloc = allocate(nxt, usage, p.c, p.a_min, p.a_max, p.floor_at_usage)
        n = len(names)
        return BankStep(tuple(names), usage, alloc, nxt, alloc, np.ones(n), np.full(n, p.c),
                        np.zeros(n, dtype=bool))  # fmt: skip

    def remove(self, name: str) -> None:
        pass


def run_controller(
    controller: str, workload: str, seed: int, params: FilterParams
) -> tuple[list[dict[str, float]], Summary]:
    """One closed-loop run; returns per-interval rows and the paper's summary figures."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}")
    fake = simulated_host(workload, seed)
    filt = controller if controller in FILTERS else "last"
    p = replace(params, filter=filt)
    if controller == "static":
        p = replace(p, a_min=p.a_max)  # every allocation is a_max: no control
    config = Config(backend="fake", fake=fake, controller=p, sample_period=1.0,
                    interval=INTERVAL_S)  # fmt: skip
    clock = ManualClock()
    backend = FakeBackend(fake, clock, sample_period_s=config.sample_period)
    estimator = None
    if controller == "oracle":
        estimator = lambda cfg: OracleEstimator(backend, cfg, clock)  # noqa: E731
    loop = ControlLoop(config, backend, clock, Metrics(process=False), estimator=estimator)
    loop.start()
    snaps: list[Snapshot] = []
    loop.run(threading.Event(), snaps.append, max_intervals=int(DURATION_S / INTERVAL_S))
    backend.close()
    names = [n for n, *_ in TIERS]
    in_force = {n: p.a_max for n in names}  # uncapped at start = 100 % of the 1-vCPU tier
    rows = []
    for snap in snaps:
        by = {d.name: d for d in snap.domains}
        t1 = snap.time_s
        clients = float(np.mean(wl_clients(np.arange(t1 - INTERVAL_S, t1) + 0.5, 700, 500)))
        row: dict[str, float] = {"interval": snap.interval, "time_s": t1, "clients": clients}
        mrt = 0.0
        for n in names:
            d = by.get(n)
            row[f"{n}_usage_pct"] = d.usage_pct if d else math.nan
            row[f"{n}_allocation_pct"] = in_force[n]
            rt = d.response_time_s if d and d.response_time_s is not None else math.nan
            row[f"{n}_mrt_s"] = rt
            mrt += rt
            if d:
                in_force[n] = d.cap_pct
        row["mrt_s"] = mrt
        row["completed_requests"] = clients * INTERVAL_S / (THINK_S + mrt)
        rows.append(row)
    return rows, summarize(controller, rows)


def summarize(controller: str, rows: list[dict[str, float]]) -> Summary:
    names = [n for n, *_ in TIERS]
    mrt = np.array([r["mrt_s"] for r in rows])
    return Summary(
        controller=controller,
        completed_requests=float(sum(r["completed_requests"] for r in rows)),
        usage_pct={n: float(np.nanmean([r[f"{n}_usage_pct"] for r in rows])) for n in names},
        allocation_pct={n: float(np.mean([r[f"{n}_allocation_pct"] for r in rows])) for n in names},
        mean_mrt_s=float(np.nanmean(mrt)),
        slo_obedience=float(np.mean(mrt < SLO_S)),
    )


def format_table(workload: str, results: dict[str, list[Summary]], backend: str = "fake") -> str:
    """The paper's table, one row per controller; mean±std over repeats when repeated."""
    names = [n for n, *_ in TIERS]
    header = ["controller", "CR"]
    for n in names:
        header += [f"{n} use %", f"{n} alloc %"]
    header += ["avg mRT s", "SLO obed."]
    table = [header]
    for ctl, runs in results.items():

        def cell(values: list[float], fmt: str) -> str:
            text = format(float(np.mean(values)), fmt)
            return text if len(values) == 1 else f"{text}±{format(float(np.std(values)), fmt)}"

        row = [ctl, cell([r.completed_requests for r in runs], ".0f")]
        for n in names:
            row.append(cell([r.usage_pct[n] for r in runs], ".1f"))
            row.append(cell([r.allocation_pct[n] for r in runs], ".1f"))
        row.append(cell([r.mean_mrt_s for r in runs], ".3f"))
        row.append(cell([r.slo_obedience for r in runs], ".2f"))
        table.append(row)
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    where = "the simulated host" if backend == "fake" else "the real two-tier testbed (cgroups)"
    lines = [f"workload {workload} on {where}"]
    for r in table:
        cells = zip(r, widths, strict=True)
        lines.append(
            "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(cells))
        )
    return "\n".join(lines)


def write_outputs(out: Path, controller: str, runs: list[list[dict[str, float]]],
                  summaries: list[Summary]) -> None:  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{controller}.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=["run", *runs[0][0]])
        w.writeheader()
        for i, rows in enumerate(runs):
            for row in rows:
                w.writerow({"run": i, **row})
    (out / f"{controller}.json").write_text(
        json.dumps([asdict(s) for s in summaries], indent=2) + "\n", encoding="utf-8"
    )
    plot(out / f"{controller}.png", controller, runs[0])


def plot(path: Path, controller: str, rows: list[dict[str, float]]) -> bool:
    """Usage and allocation per tier, and mRT with the SLO line, like the paper's figures.
    Needs the optional `plot` extra (matplotlib); returns False without it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    names = [n for n, *_ in TIERS]
    t = [r["interval"] for r in rows]
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(5 * (len(names) + 1), 3.6))
    for ax, n in zip(axes, names, strict=False):
        ax.plot(t, [r[f"{n}_usage_pct"] for r in rows], label="usage")
        ax.step(t, [r[f"{n}_allocation_pct"] for r in rows], where="mid", label="allocation")
        ax.set(title=f"{controller}: {n} tier", xlabel="sample (5 s)", ylabel="CPU %")
        ax.legend()
    ax = axes[-1]
    ax.plot(t, [r["mrt_s"] for r in rows], label="mRT")
    ax.axhline(SLO_S, color="red", linestyle="--", label="SLO 0.5 s")
    ax.set(title=f"{controller}: mean response time", xlabel="sample (5 s)", ylabel="s")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True
