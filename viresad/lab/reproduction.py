"""The paper's whole simulated reproduction: every table and parameter study, one call.

`python -m viresad.lab.reproduction [--seeds N] [--out DIR]` runs, on the closed-loop
simulated host (viresad.lab.plant), SISO and MIMO, WL1 and WL2, the printed and the code
equations (`code`: equations code, process_noise fixed, w0 = 2.56, the authors' recorded
controllers' constant gains), N seeds each (default 5), and prints the tables as Markdown
(docs/research.md quotes them). With --out it also writes the calibration figures (Fig. 3's
knee, the usage noise against the authors' traces, Fig. 6's mRT against c), the parameter
studies (theta, sigma, window) and a Fig. 13-style summary per workload.

The paper's filters run exactly as the paper has them: a guard or any other addition of
viresad's that FilterParams may carry is switched off here (`paper_params`).
benchmarks/bench_reproduction.py times `reproduce()` without the figures.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from viresad.clock import ManualClock
from viresad.lab.experiment import knee_clients, run_controller, run_table, uses_group
from viresad.lab.plant import PlantBackend, PlantConfig
from viresad.lab.results import Summary, plot_curves, plot_summary
from viresad.params import FilterParams

SISO_CONTROLLERS = ("kalman", "hinf", "mcckf", "last", "static", "oracle")
MIMO_CONTROLLERS = ("kalman", "hinf", "mcckf", "last")
WORKLOADS_RUN = ("wl1", "wl2")
# equations form -> parameter overrides (docs/research.md, issue 13)
EQUATIONS = {
    "printed": {},
    "code": {"equations": "code", "process_noise": "fixed", "w0": 2.56},
}
# The paper's tables (SISO and MIMO, Kalman / H-inf / MCC-KF): CR, web %, db %, mRT s, SLOO.
PAPER = {
    ("siso", "wl1"): {
        "kalman": (34044, 62.8, 17.3, 0.260, 0.890),
        "hinf": (34061, 57.6, 17.4, 0.224, 0.900),
        "mcckf": (34152, 63.1, 17.4, 0.246, 0.889),
    },
    ("siso", "wl2"): {
        "kalman": (36020, 64.1, 18.6, 0.908, 0.586),
        "hinf": (36561, 64.8, 18.8, 0.789, 0.596),
        "mcckf": (36498, 65.4, 18.6, 0.792, 0.596),
    },
    ("mimo", "wl1"): {
        "kalman": (34053, 58.4, 17.6, 0.309, 0.872),
        "hinf": (34402, 61.3, 18.0, 0.270, 0.881),
        "mcckf": (34332, 61.1, 17.8, 0.290, 0.881),
    },
    ("mimo", "wl2"): {
        "kalman": (36140, 64.1, 18.4, 0.896, 0.592),
        "hinf": (36523, 59.9, 18.5, 0.834, 0.617),
        "mcckf": (36441, 62.0, 18.8, 0.835, 0.610),
    },
}
SWEEP_VALUES = {
    "theta": (0.1, 0.3, 0.5, 0.7, 0.9),
    "sigma": (1.0, 10.0, 100.0, 1000.0),
    "window": (3, 5, 10, 15),
    "c": (0.7, 0.8, 0.9, 0.95),
}
SWEEP_FILTER = {"theta": "hinf", "sigma": "mcckf", "window": "kalman", "c": "kalman"}
FIGURE = {"theta": "fig-theta", "sigma": "fig-sigma", "window": "fig5-window", "c": "fig6-c"}


def paper_params(base: FilterParams | None = None, **overrides: object) -> FilterParams:
    """The paper's parameters: viresad's additions switched off where FilterParams has them."""
    p = base or FilterParams()
    names = {f.name for f in fields(p)}
    if "guard" in names:
        p = replace(p, guard="off")
    return replace(p, **overrides)


@dataclass(frozen=True)
class Cell:
    mode: str  # siso | mimo
    workload: str
    equations: str
    controller: str


def reproduce(seeds: Sequence[int] = (1, 2, 3, 4, 5)) -> dict[Cell, list[Summary]]:
    """Every table cell of the reproduction, one Summary per seed."""
    out: dict[Cell, list[Summary]] = {}
    for mode, controllers in (("siso", SISO_CONTROLLERS), ("mimo", MIMO_CONTROLLERS)):
        for wl in WORKLOADS_RUN:
            for eq, over in EQUATIONS.items():
                p = paper_params(**over)
                for ctl in controllers:
                    g = replace(p, filter=ctl)
                    if mode == "mimo" and g.problems(grouped=True):
                        continue  # e.g. mcckf has no MIMO code form
                    mimo = mode == "mimo" and uses_group(ctl, True)
                    out[Cell(mode, wl, eq, ctl)] = [
                        run_controller(ctl, wl, s, p, mimo=mimo)[1] for s in seeds
                    ]
    return out


def _ms(values: Sequence[float], fmt: str) -> str:
    return f"{format(float(np.mean(values)), fmt)} ± {format(float(np.std(values)), fmt)}"


def markdown_tables(cells: dict[Cell, list[Summary]]) -> str:
    """One Markdown table per (mode, workload): printed and code side by side, the paper's
    row under each of its filters."""
    lines: list[str] = []
    for mode in ("siso", "mimo"):
        for wl in WORKLOADS_RUN:
            lines += [
                f"**{mode.upper()}, {wl.upper()}** (mean ± std over the seeds; paper: its table)",
                "",
                "| controller | equations | CR | web use % | web alloc % | db use % | "
                "db alloc % | avg mRT s | SLO obedience | SLO windows |",
                "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
            ]
            names = dict.fromkeys(c.controller for c in cells if (c.mode, c.workload) == (mode, wl))
            for ctl in names:
                for eq in EQUATIONS:
                    runs = cells.get(Cell(mode, wl, eq, ctl))
                    if not runs:
                        continue
                    lines.append(
                        f"| {ctl} | {eq} | {_ms([r.completed_requests for r in runs], '.0f')} | "
                        f"{_ms([r.usage_pct['web'] for r in runs], '.1f')} | "
                        f"{_ms([r.allocation_pct['web'] for r in runs], '.1f')} | "
                        f"{_ms([r.usage_pct['db'] for r in runs], '.1f')} | "
                        f"{_ms([r.allocation_pct['db'] for r in runs], '.1f')} | "
                        f"{_ms([r.mean_mrt_s for r in runs], '.3f')} | "
                        f"{_ms([r.slo_obedience for r in runs], '.2f')} | "
                        f"{_ms([r.slo_windows for r in runs], '.2f')} |"
                    )
                paper = PAPER[(mode, wl)].get(ctl)
                if paper:
                    cr, web, db, mrt, slo = paper
                    lines.append(
                        f"| *paper: {ctl}* | testbed | {cr} | {web} | | {db} | | {mrt:.3f} | "
                        f"{slo:.3f} | |"
                    )
            lines.append("")
    return "\n".join(lines)


def usage_noise(seed: int = 1, clients: int = 1000, seconds: int = 1000) -> float:
    """Std of the 5-s usage differences of the uncapped web tier at static clients."""
    plant = PlantBackend(PlantConfig(seed=seed, static_clients=clients), ManualClock())
    plant.start()
    for _ in range(seconds):
        plant.step_second()
    web = np.array([s.usage_pct[0] for s in plant.record[50:]])
    five = web[: len(web) // 5 * 5].reshape(-1, 5).mean(axis=1)
    return float(np.diff(five).std())


def figures(out: Path, cells: dict[Cell, list[Summary]], seeds: Sequence[int]) -> list[str]:
    """The calibration and parameter-study figures; returns lines of measured figures."""
    out.mkdir(parents=True, exist_ok=True)
    notes = []
    knees = [knee_clients(seed=s) for s in seeds]
    notes.append(
        "knee (mRT = 0.5 s, 100 % allocation): "
        + ", ".join(f"{k:.0f}" for k, _ in knees)
        + " clients"
    )
    plot_curves(
        out / "fig3-knee.png",
        "static clients (100 % allocation)",
        {
            "simulated host": [
                (n, [c[i][1] for _, c in knees]) for i, (n, _) in enumerate(knees[0][1])
            ]
        },
        f"Fig. 3: mRT against clients (knee {np.mean([k for k, _ in knees]):.0f}; paper ~1,350)",
        ylabel="mRT (s, request-weighted)",
    )
    noise = {n: [usage_noise(s, n) for s in seeds] for n in (300, 500, 700, 1000, 1200)}
    traces = _authors_noise()
    notes.append(
        "5-s usage-difference std, uncapped web tier: "
        + ", ".join(f"{n} clients {np.mean(v):.1f}" for n, v in noise.items())
        + (f"; the authors' traces: {', '.join(f'{x:.1f}' for x in traces)}" if traces else "")
    )
    curves = {"simulated host": [(float(n), v) for n, v in noise.items()]}
    plot_curves(
        out / "calibration-noise.png",
        "static clients (uncapped)",
        curves,
        "5-s usage-difference std vs the authors' uncapped traces (4-7 points, dashed)",
        ylabel="std of 5-s usage differences (points)",
        hline=None,
        bands=(4.0, 7.0),
    )
    for name, values in SWEEP_VALUES.items():
        for mode in ("siso", "mimo"):
            ctl = SWEEP_FILTER[name]
            static = 1000 if name == "c" else None
            curve = []
            for v in values:
                cast = int(v) if name == "window" else float(v)
                p = paper_params(**{name: cast})
                theta = float(v) if name == "theta" else None
                kw = {"mimo": mode == "mimo", "static_clients": static, "group_theta": theta}
                runs = [run_controller(ctl, "wl1", s, p, **kw)[1] for s in seeds]
                curve.append((float(v), [r.mean_mrt_s for r in runs]))
            notes.append(
                f"{FIGURE[name]} {mode} {ctl}: "
                + ", ".join(f"{name}={v:g}: {np.mean(m):.3f}" for v, m in curve)
            )
            what = "1,000 static clients" if static else "WL1"
            plot_curves(
                out / f"{FIGURE[name]}-{mode}.png",
                name,
                {f"{ctl} {mode.upper()}": curve},
                f"average mRT vs {name}: {ctl} {mode.upper()}, {what}, "
                f"seeds {seeds[0]}-{seeds[-1]}",
                logx=name == "sigma",
            )
            _write_curve(out / f"{FIGURE[name]}-{mode}.csv", name, curve, seeds)
    for wl in WORKLOADS_RUN:
        for eq in EQUATIONS:
            tables = {
                mode.upper(): {
                    c.controller: runs
                    for c, runs in cells.items()
                    if (c.mode, c.workload, c.equations) == (mode, wl, eq)
                }
                for mode in ("siso", "mimo")
            }
            plot_summary(
                out / f"fig13-{wl}-{eq}.png",
                tables,
                f"Fig. 13: {wl.upper()}, simulated host, equations {eq}, "
                f"seeds {seeds[0]}-{seeds[-1]}",
            )
    for wl in WORKLOADS_RUN:  # every interval of every run, per controller (printed, SISO/MIMO)
        for mode, controllers in (
            ("siso", (*SISO_CONTROLLERS, "adaptive")),
            ("mimo", MIMO_CONTROLLERS),
        ):
            folder = out / f"{wl}-{mode}"
            table = run_table(
                run_controller,
                controllers,
                wl,
                seeds,
                paper_params(),
                mimo=mode == "mimo",
                out=folder,
            )
            (folder / "table.txt").write_text(table + "\n", encoding="utf-8")
    return notes


def _write_curve(
    path: Path, name: str, curve: list[tuple[float, list[float]]], seeds: Sequence[int]
) -> None:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow([name, "seed", "mean_mrt_s"])
        for v, mrts in curve:
            for s, m in zip(seeds, mrts, strict=True):
                w.writerow([v, s, m])


def _authors_noise() -> list[float]:
    """Std of the 5-s differences of the authors' uncapped traces, where the shared data is."""
    import os

    from viresad.trace import read_trace

    root = Path(os.environ.get("VIRESAD_SHARED", Path(__file__).resolve().parents[3] / "shared"))
    out = []
    for f in sorted((root / "data" / "viresa-rubis").glob("uncapped-*.csv")):
        u = np.asarray(read_trace(str(f)).usage_pct, dtype=float)
        out.append(float(np.diff(u).std()))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m viresad.lab.reproduction")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", metavar="DIR", help="write the figures here")
    args = ap.parse_args(argv)
    seeds = tuple(range(1, args.seeds + 1))
    cells = reproduce(seeds)
    print(markdown_tables(cells))
    if args.out:
        for line in figures(Path(args.out), cells, seeds):
            print(f"- {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
