"""`viresad experiment`: the paper's closed-loop comparison, on the simulated host.

Two tiers (web, db) of one application serve closed-loop clients following a workload of
viresad.workloads (WL1 or WL2): viresad.lab.plant, whose clients think, then wait for their
request's response, so a slow tier lowers the request rate. Each controller runs the real
ControlLoop on that plant under a virtual clock, so a run takes a fraction of a second and
the same seed gives the same table. Rows and metrics are the paper's (viresad.lab.results):
per 5-s window the completed requests and their mean RT, the tiers' usage and allocation.

Controllers: the paper's filters (kalman, hinf, mcckf), `last` (last usage / c), `adaptive`
(viresad's), `static` (no control: allocation fixed at a_max) and `oracle` (the coming
interval's demand on uncapped tiers, with the same random draws, / c: perfect prediction,
the bound of this approach). `mimo=True` estimates web and db jointly as one MIMO group
(eq. (covariance), theta = 0.1 unless set: viresad.params.group_params).
"""

from __future__ import annotations

import csv
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from viresad.allocation import allocate
from viresad.clock import ManualClock
from viresad.config import Config
from viresad.filters.bank import BankStep
from viresad.lab.plant import PlantBackend, PlantConfig
from viresad.lab.results import (
    INTERVAL_S,
    TIERS,
    Summary,
    format_table,
    knee,
    plot_curves,
    plot_summary,
    summarize,
    tier_columns,
    write_outputs,
)
from viresad.loop import ControlLoop
from viresad.metrics import Metrics, Snapshot
from viresad.params import ADAPTIVE, FILTERS, FilterParams, GroupSpec, group_params
from viresad.workloads import WORKLOADS

CONTROLLERS = (*FILTERS, "static", "oracle")
MIMO_GROUP = "app"
SATURATED_SHARE = 0.97  # an interval whose usage reaches this share of its cap is saturated


def controller_params(controller: str, params: FilterParams) -> FilterParams:
    """The controller's parameters: a filter's own, else `last`'s (static: a_min = a_max,
    so every allocation is a_max: no control; oracle: replaced by OracleEstimator)."""
    p = replace(params, filter=controller if controller in FILTERS else "last")
    return replace(p, a_min=p.a_max) if controller == "static" else p


def uses_group(controller: str, mimo: bool) -> bool:
    """MIMO applies to the paper's filters (and last); static and oracle are the same
    either way, adaptive is per domain only."""
    return mimo and controller in FILTERS and controller != ADAPTIVE


class OracleEstimator:
    """Allocates the coming interval's demand on uncapped tiers / c: no predictor can do
    better (the plant simulates that interval ahead with the draws it will use)."""

    def __init__(self, plant: PlantBackend, config: Config) -> None:
        self._plant, self._config = plant, config

    def step(
        self,
        names: Sequence[str],
        usage: np.ndarray,
        cap: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
        usage_std: np.ndarray | None = None,
    ) -> BankStep:
        ahead = dict(
            zip(
                (t.name for t in self._plant.tiers),
                self._plant.uncapped_usage_pct(round(self._config.interval)),
                strict=True,
            )
        )
        nxt = np.array([ahead[n] for n in names])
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
    controller: str,
    workload: str,
    seed: int,
    params: FilterParams,
    *,
    mimo: bool = False,
    static_clients: int | None = None,
    intervals: int | None = None,
    host: PlantConfig | None = None,
    group_theta: float | None = None,
) -> tuple[list[dict[str, float]], Summary]:
    """One closed-loop run (the workload's period unless `intervals`); returns per-interval
    rows (viresad.lab.results) and the paper's summary figures. `host`: another plant
    calibration (its workload, seed and clients are this call's). `group_theta`: the MIMO
    group's theta (default GROUP_DEFAULT_THETA = 0.1, the paper's MIMO choice)."""
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}")
    wl = WORKLOADS[workload]
    p = controller_params(controller, params)
    groups: tuple[GroupSpec, ...] = ()
    if uses_group(controller, mimo):
        theta = {} if group_theta is None else {"theta": group_theta}
        groups = (GroupSpec(MIMO_GROUP, TIERS, group_params(p, theta)),)
    config = Config(controller=p, groups=groups, sample_period=1.0, interval=INTERVAL_S)
    clock = ManualClock()
    plant_config = replace(
        host or PlantConfig(), workload=workload, seed=seed, static_clients=static_clients
    )
    plant = PlantBackend(plant_config, clock)
    estimator = None
    if controller == "oracle":
        estimator = lambda cfg: OracleEstimator(plant, cfg)  # noqa: E731
    loop = ControlLoop(config, plant, clock, Metrics(process=False), estimator=estimator)
    loop.start()
    snaps: list[Snapshot] = []
    n_intervals = intervals or int(wl.period_s / INTERVAL_S)
    loop.run(threading.Event(), snaps.append, max_intervals=n_intervals)
    plant.close()
    by_end = {round(s.t_s): s for s in plant.record}
    rows = []
    for snap, tiers in zip(snaps, tier_columns(snaps, p.a_max), strict=True):
        t1 = round(snap.time_s)
        secs = [by_end[t] for t in range(t1 - round(INTERVAL_S) + 1, t1 + 1) if t in by_end]
        done = sum(s.completed for s in secs)
        row: dict[str, float] = {
            "interval": snap.interval,
            "time_s": snap.time_s - plant.record[0].t_s + 1.0,
            "clients": float(np.mean([s.clients for s in secs])),
        }
        row.update(tiers)
        # the cap in force is the plant's, second by second: the guard's reflex raises a cap
        # within an interval, after the one written at its start
        for i, tier in enumerate(plant.tiers):
            row[f"{tier.name}_allocation_pct"] = float(np.mean([s.cap_pct[i] for s in secs]))
        row["mrt_s"] = sum(s.completed * s.rt_s for s in secs) / done if done else float("nan")
        row["completed_requests"] = done
        row["saturated"] = float(
            any(
                row[f"{n}_usage_pct"] >= SATURATED_SHARE * row[f"{n}_allocation_pct"] for n in TIERS
            )
        )
        rows.append(row)
    return rows, summarize(controller, rows)


def knee_clients(
    seed: int = 1,
    clients: Sequence[int] = tuple(range(1000, 1801, 50)),
    seconds: int = 300,
    host: PlantConfig | None = None,
) -> tuple[float, list[tuple[int, float]]]:
    """Fig. 3: the request-weighted mRT of static client counts at 100 % allocation, and the
    count where it crosses SLO_S (linear interpolation; nan if never)."""
    curve = []
    for n in clients:
        config = replace(host or PlantConfig(), workload="wl1", seed=seed, static_clients=n)
        plant = PlantBackend(config, ManualClock())
        plant.start()
        for _ in range(seconds):
            plant.step_second()
        rec = plant.record[60:]  # past the start-up
        done = sum(s.completed for s in rec)
        curve.append((n, sum(s.completed * s.rt_s for s in rec) / done))
    return knee(curve), curve


# --- the command: tables, MIMO, parameter sweeps ---------------------------------------

# Sweepable parameters and the paper's figure each reproduces (its study's defaults).
SWEEPS = {
    "theta": ("fig-theta", "hinf"),  # the theta/sigma figure, theta half (WL1)
    "sigma": ("fig-sigma", "mcckf"),  # the theta/sigma figure, sigma half (WL1)
    "window": ("fig5-window", "kalman"),  # Fig. 5 chose T from the usage's std; here mRT
    "c": ("fig6-c", "kalman"),  # Fig. 6: mRT against c, 1,000 static clients
}
HOST_NAMES = {"fake": "simulated host", "cgroup": "testbed"}
Runner = Callable[..., tuple[list[dict[str, float]], Summary]]


def parse_sweep(text: str) -> tuple[str, tuple[float, ...]]:
    """`NAME=START:STOP:STEP` (STOP included) or `NAME=V1,V2,...` -> (name, values)."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    if not sep or name not in SWEEPS:
        raise ValueError(
            f"--sweep {text!r}: want NAME=START:STOP:STEP or NAME=V1,V2, NAME one of "
            f"{', '.join(SWEEPS)}"
        )
    try:
        if ":" in spec:
            start, stop, step = (float(x) for x in spec.split(":"))
            if step <= 0 or stop < start:
                raise ValueError
            count = math.floor((stop - start) / step + 1e-9) + 1
            values = tuple(round(start + i * step, 10) for i in range(count))
        else:
            values = tuple(float(x) for x in spec.split(",") if x.strip())
    except ValueError:
        raise ValueError(
            f"--sweep {text!r}: values must be numbers, START:STOP:STEP with STEP > 0"
        ) from None
    if not values:
        raise ValueError(f"--sweep {text!r}: no values")
    if name == "window":
        values = tuple(float(int(v)) for v in values)
    return name, values


def run_title(
    workload: str, backend: str, seeds: Sequence[int], params: FilterParams, mimo: bool
) -> str:
    seed_text = f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}"
    return (
        f"{workload.upper()}, {HOST_NAMES.get(backend, backend)}, {'MIMO' if mimo else 'SISO'}, "
        f"{seed_text}, "
        f"equations {params.equations}, process noise {params.process_noise}"
    )


def run_table(
    runner: Runner,
    controllers: Sequence[str],
    workload: str,
    seeds: Sequence[int],
    params: FilterParams,
    *,
    backend: str = "fake",
    mimo: bool = False,
    static_clients: int | None = None,
    out: Path | None = None,
    group_theta: float | None = None,
) -> str:
    """The paper's table for the controllers (with --out: each one's CSV, JSON and plot,
    and the Fig. 13-style summary)."""
    kwargs: dict[str, object] = {}
    if mimo:
        kwargs["mimo"] = True
    if static_clients is not None:
        kwargs["static_clients"] = static_clients
    if group_theta is not None:
        kwargs["group_theta"] = group_theta
    title = run_title(workload, backend, seeds, params, mimo)
    tables: dict[str, list[Summary]] = {}
    for ctl in controllers:
        runs, summaries = [], []
        for seed in seeds:
            rows, summary = runner(ctl, workload, seed, params, **kwargs)
            runs.append(rows)
            summaries.append(summary)
        tables[ctl] = summaries
        if out is not None:
            write_outputs(out, ctl, runs, summaries, title=f"{ctl}: {title}")
    if out is not None:
        plot_summary(out / "fig13-summary.png", {"MIMO" if mimo else "SISO": tables}, title)
    return format_table(workload, tables, backend) + f"\n({title})"


def run_sweep(
    name: str,
    values: Sequence[float],
    controllers: Sequence[str],
    workload: str,
    seeds: Sequence[int],
    params: FilterParams,
    *,
    mimo: bool = False,
    static_clients: int | None = None,
    out: Path | None = None,
    group_theta: float | None = None,
) -> str:
    """A parameter study on the simulated host: every controller at every value, average
    mRT and SLO obedience (mean ± std over the seeds); with --out a CSV and the plot named
    after the paper's figure (SWEEPS)."""
    cast = int if name == "window" else float
    curves: dict[str, list[tuple[float, list[float]]]] = {}
    table = []
    for ctl in controllers:
        for value in values:
            p = replace(params, **{name: cast(value)})
            theta = float(value) if name == "theta" else group_theta
            kw = {"mimo": mimo, "static_clients": static_clients, "group_theta": theta}
            runs = [run_controller(ctl, workload, s, p, **kw)[1] for s in seeds]
            mrt = [r.mean_mrt_s for r in runs]
            slo = [r.slo_obedience for r in runs]
            curves.setdefault(ctl, []).append((value, mrt))
            web = float(np.mean([r.allocation_pct["web"] for r in runs]))
            table.append((ctl, value, mrt, slo, web))
    title = run_title(workload, "fake", seeds, params, mimo)
    if static_clients is not None:
        title += f", {static_clients} static clients"
    lines = [
        f"sweep of {name} ({title})",
        f"{'controller':<10} {name:>8} {'avg mRT s':>15} {'SLO obed.':>11} {'web alloc %':>11}",
    ]
    for ctl, value, mrt, slo, web in table:
        lines.append(
            f"{ctl:<10} {value:>8g} {np.mean(mrt):>8.3f}±{np.std(mrt):<6.3f} "
            f"{np.mean(slo):>5.2f}±{np.std(slo):<4.2f} {web:>11.1f}"
        )
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        figure = SWEEPS[name][0] + ("-mimo" if mimo else "")
        with open(out / f"{figure}.csv", "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["controller", name, "seed", "mean_mrt_s", "slo_obedience"])
            for ctl, value, mrt, slo, _web in table:
                for s, m, o in zip(seeds, mrt, slo, strict=True):
                    w.writerow([ctl, value, s, m, o])
        plot_curves(
            out / f"{figure}.png",
            name,
            curves,
            f"average mRT vs {name}: {title}",
            logx=name == "sigma",
        )
    return "\n".join(lines)
