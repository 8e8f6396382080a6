"""Closed loop on the simulated host: SLO obedience against allocation, over each knob.

    python benchmarks/closed_loop_frontier.py [--seeds 5] [--workloads wl1,wl2] [--jobs 2]
        [--point NAME:filter=CONTROLLER,KEY=VALUE,... ...] [--out DIR]

Issue 14's closed-loop goal compares adaptive with the best paper filter at one point each
(SLO obedience >= at <= allocation on each tier). When one controller allocates more, one
point each cannot say which is better; this sweeps each controller's own knob on the
closed-loop simulated host (viresad.lab.plant, the paper's parameters, guard off as in
docs/research.md's table): the paper's filters over c, adaptive over its target exceedance,
and the oracle over c as the limit. Each point is the mean of seeds 1..N (request-weighted
SLO obedience, the paper's).

Prints, per workload and adaptive point, the best paper filter's SLO obedience at the same
web allocation (interpolated along each filter's c curve; '-' outside it) and the paper
points it dominates (web and db allocation <= theirs, SLO obedience >= theirs). Each
--point is one more controller at one setting (FilterParams keys over the paper's
parameters, as sweep_adaptive.py's --variant; e.g. `reflex:filter=kalman,guard=probe,
guard_reflex_polls=1`), measured and reported the same way against the paper's curves.
With --out, writes frontier.csv (one row per run) and frontier-WL.png per workload.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sweep_adaptive import parse_variant

from viresad.lab.experiment import run_controller
from viresad.lab.reproduction import paper_params
from viresad.lab.results import pyplot, save_figure

PAPER = ("kalman", "hinf", "mcckf", "last")
C_VALUES = (0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95)
TARGETS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3)
KNOB = {"adaptive": ("target_exceedance", TARGETS), "oracle": ("c", C_VALUES)}
KNOB.update({name: ("c", C_VALUES) for name in PAPER})


@dataclass(frozen=True)
class Run:
    workload: str
    controller: str
    knob: str
    value: float
    seed: int
    web_alloc_pct: float
    db_alloc_pct: float
    slo_obedience: float
    mean_mrt_s: float


@dataclass(frozen=True)
class Task:
    workload: str
    label: str  # the controller, or a --point's name
    controller: str
    overrides: dict  # over the paper's parameters
    knob: str  # the swept key, or "point"
    value: float  # its value (NaN for a point)
    seed: int


def one_run(task: Task) -> Run:
    params = paper_params(**task.overrides)
    summary = run_controller(task.controller, task.workload, task.seed, params)[1]
    return Run(
        task.workload,
        task.label,
        task.knob,
        task.value,
        task.seed,
        summary.allocation_pct["web"],
        summary.allocation_pct["db"],
        summary.slo_obedience,
        summary.mean_mrt_s,
    )


@dataclass(frozen=True)
class Point:
    controller: str
    value: float | None  # the knob's value; None for a --point
    web: float
    db: float
    slo: float


def points(runs: list[Run], workload: str) -> dict[str, list[Point]]:
    """Each controller's curve for one workload: the mean over seeds at each knob value,
    in the order of the web allocation."""
    by: dict[tuple[str, float | None], list[Run]] = {}
    for r in runs:
        if r.workload == workload:
            value = None if r.knob == "point" else r.value  # a point's NaN, one key
            by.setdefault((r.controller, value), []).append(r)
    curves: dict[str, list[Point]] = {}
    for (ctl, value), rs in by.items():
        web, db, slo = (
            statistics.fmean(getattr(r, key) for r in rs)
            for key in ("web_alloc_pct", "db_alloc_pct", "slo_obedience")
        )
        curves.setdefault(ctl, []).append(Point(ctl, value, web, db, slo))
    return {ctl: sorted(pts, key=lambda p: p.web) for ctl, pts in curves.items()}


def slo_at(curve: list[Point], web: float) -> float | None:
    """A curve's SLO obedience at this web allocation (linear between its points)."""
    webs = [p.web for p in curve]
    if not webs or web < webs[0] or web > webs[-1]:
        return None
    return float(np.interp(web, webs, [p.slo for p in curve]))


def against_paper(curves: dict[str, list[Point]], a: Point, key: str, width: int = 6) -> str:
    """One point's line: its allocation and SLO, the best paper filter's SLO at its web
    allocation, and the paper points it dominates."""
    at = {ctl: slo_at(curves[ctl], a.web) for ctl in PAPER if ctl in curves}
    known = {ctl: v for ctl, v in at.items() if v is not None}
    best = max(known.items(), key=lambda kv: kv[1]) if known else None
    best_text = f"{best[1]:.2f} ({best[0]})" if best else "-"
    beaten = [
        f"{p.controller} c={p.value:g}"
        for ctl in PAPER
        for p in curves.get(ctl, [])
        if a.web <= p.web and a.db <= p.db and a.slo >= p.slo
    ]
    return (
        f"  {key:>{width}} {a.web:>6.1f} {a.db:>6.1f} {a.slo:>5.2f}  {best_text:<28}"
        f"  {', '.join(beaten) or 'none'}"
    )


def report(curves: dict[str, list[Point]], workload: str, labels: list[str] = ()) -> list[str]:
    lines = [f"{workload}: adaptive (target) against the paper's filters (c), mean of seeds"]
    header = (
        f"{'web %':>6} {'db %':>6} {'SLO':>5}  best paper SLO at that web %"
        "      dominates (web and db <=, SLO >=)"
    )
    lines.append(f"  {'target':>6} {header}")
    lines += [against_paper(curves, a, f"{a.value:g}") for a in curves.get("adaptive", [])]
    width = max((len(label) for label in labels), default=6)
    if labels:
        lines.append(f"  {'point':>{width}} {header}")
    lines += [
        against_paper(curves, a, label, width) for label in labels for a in curves.get(label, [])
    ]
    for ctl in (*PAPER, "oracle"):
        if ctl in curves:
            pts = " ".join(f"c={p.value:g}:{p.web:.1f}/{p.db:.1f}/{p.slo:.2f}" for p in curves[ctl])
            lines.append(f"  {ctl} (web/db/SLO): {pts}")
    return lines


def plot(path: Path, curves: dict[str, list[Point]], workload: str, labels: list[str] = ()) -> bool:
    plt = pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, tier in zip(axes, ("web", "db"), strict=True):
        for ctl, pts in curves.items():
            style = {"linestyle": "--", "color": "0.3"} if ctl == "oracle" else {}
            if ctl == "adaptive":
                style = {"linewidth": 2.5, "color": "black"}
            ax.plot(
                [getattr(p, tier) for p in pts],
                [p.slo for p in pts],
                marker="*" if ctl in labels else "o",
                markersize=11 if ctl in labels else 6,
                label=ctl,
                **style,
            )
        ax.set(xlabel=f"mean {tier} allocation (%)", title=f"{tier} tier")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("SLO obedience (request-weighted)")
    axes[1].legend(loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    save_figure(
        fig,
        path,
        f"{workload.upper()}, simulated host: paper filters over c, adaptive over its target",
    )
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--workloads", default="wl1,wl2")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--point", action="append", default=[], metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    workloads = args.workloads.split(",")
    seeds = range(1, args.seeds + 1)
    tasks = [
        Task(wl, ctl, ctl, {knob: value}, knob, value, seed)
        for wl in workloads
        for ctl, (knob, values) in KNOB.items()
        for value in values
        for seed in seeds
    ]
    extra = dict(map(parse_variant, args.point))
    for name, overrides in extra.items():
        if name in KNOB or "filter" not in overrides:
            raise SystemExit(f"--point {name}: needs a new name and filter=CONTROLLER")
        controller = overrides["filter"]
        tasks += [
            Task(wl, name, controller, overrides, "point", float("nan"), seed)
            for wl in workloads
            for seed in seeds
        ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        runs = list(pool.map(one_run, tasks, chunksize=4))
    for wl in workloads:
        curves = points(runs, wl)
        print("\n".join(report(curves, wl, list(extra))))
        if args.out:
            args.out.mkdir(parents=True, exist_ok=True)
            plot(args.out / f"frontier-{wl}.png", curves, wl, list(extra))
    if args.out:
        with open(args.out / "frontier.csv", "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(Run.__dataclass_fields__)
            for r in runs:
                writer.writerow(
                    [f"{v:.6g}" if isinstance(v, float) else v for v in vars(r).values()]
                )


if __name__ == "__main__":
    main()
