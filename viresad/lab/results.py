"""The lab's results: per-interval rows, the paper's summary figures, the table and the files.

Both lab hosts (the simulated host of `viresad.lab.experiment`, the real testbed of
`viresad.lab.testbed.run`) produce the same rows, one per 5-s control interval:
`interval`, `time_s`, `clients`, per tier `TIER_usage_pct` (the interval's mean usage),
`TIER_allocation_pct` (the cap in force during it: the one written after the previous
interval, a_max first) and `TIER_mrt_s` (nan where not measured), then `mrt_s` (the
application's mean response time of the requests completed in the window) and
`completed_requests`; the simulated host adds `saturated` (1 where a tier's usage reached
its cap).

The metrics are the paper's (section "Evaluation Metrics"; docs/paper-notes.md):
- CR: completed requests over the run;
- average usage per tier (the paper's "Average VM CPU usage"), with the allocation next to it;
- SLO obedience: the requests completed in windows whose mRT <= 0.5 s over all completed
  requests (request-weighted); `slo_windows`, the share of windows with mRT <= 0.5 s, is
  an extra column;
- average mRT: the mean of the windows' mRT over the run.

Written per controller by `write_outputs`: CONTROLLER.csv (every row of every run, with
its run index), CONTROLLER.json (the per-run summaries), CONTROLLER.png (every run: median
and band, see `plot`); `plot_summary` draws the Fig. 13-style bars.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from viresad.metrics import Snapshot

INTERVAL_S = 5.0  # the paper's control interval, one result window
SLO_S = 0.5
TIERS = ("web", "db")  # the application's tiers, in column, table and plot order
HOSTS = {"fake": "the simulated host", "cgroup": "the real two-tier testbed (cgroups)"}


@dataclass(frozen=True)
class Summary:
    controller: str
    completed_requests: float
    usage_pct: dict[str, float]
    allocation_pct: dict[str, float]
    mean_mrt_s: float
    slo_obedience: float  # request-weighted, the paper's
    slo_windows: float = float("nan")  # share of 5-s windows within the SLO
    saturated_share: float = float("nan")  # share of intervals with a tier at its cap


def tier_columns(snaps: Iterable[Snapshot], a_max: float) -> Iterator[dict[str, float]]:
    """Per snapshot, the tier columns of its row (see the module docstring)."""
    in_force = dict.fromkeys(TIERS, a_max)  # uncapped at start = a_max
    for snap in snaps:
        by = {d.name: d for d in snap.domains}
        cols: dict[str, float] = {}
        for n in TIERS:
            d = by.get(n)
            cols[f"{n}_usage_pct"] = d.usage_pct if d else math.nan
            cols[f"{n}_allocation_pct"] = in_force[n]
            rt = d.response_time_s if d and d.response_time_s is not None else math.nan
            cols[f"{n}_mrt_s"] = rt
            if d:
                in_force[n] = d.cap_pct
        yield cols


def slo_obedience(rows: list[dict[str, float]]) -> float:
    """The paper's SLO obedience: requests completed in windows with mRT <= SLO_S over all
    completed requests (nan when none completed)."""
    done = np.array([r["completed_requests"] for r in rows], dtype=float)
    mrt = np.array([r["mrt_s"] for r in rows], dtype=float)
    total = float(np.nansum(done))
    if total <= 0:
        return math.nan
    within = np.nan_to_num(mrt, nan=math.inf) <= SLO_S
    return float(np.nansum(done[within]) / total)


def summarize(controller: str, rows: list[dict[str, float]]) -> Summary:
    mrt = np.array([r["mrt_s"] for r in rows], dtype=float)
    sat = [r["saturated"] for r in rows if "saturated" in r]
    return Summary(
        controller=controller,
        completed_requests=float(sum(r["completed_requests"] for r in rows)),
        usage_pct={n: float(np.nanmean([r[f"{n}_usage_pct"] for r in rows])) for n in TIERS},
        allocation_pct={n: float(np.mean([r[f"{n}_allocation_pct"] for r in rows])) for n in TIERS},
        mean_mrt_s=float(np.nanmean(mrt)),
        slo_obedience=slo_obedience(rows),
        slo_windows=float(np.mean(np.nan_to_num(mrt, nan=math.inf) <= SLO_S)),
        saturated_share=float(np.mean(sat)) if sat else math.nan,
    )


def format_table(workload: str, results: dict[str, list[Summary]], backend: str = "fake") -> str:
    """The paper's table, one row per controller; mean±std over repeats when repeated."""
    header = ["controller", "CR"]
    for n in TIERS:
        header += [f"{n} use %", f"{n} alloc %"]
    header += ["avg mRT s", "SLO obed.", "SLO windows"]
    table = [header]
    for ctl, runs in results.items():

        def cell(values: list[float], fmt: str) -> str:
            text = format(float(np.mean(values)), fmt)
            return text if len(values) == 1 else f"{text}±{format(float(np.std(values)), fmt)}"

        row = [ctl, cell([r.completed_requests for r in runs], ".0f")]
        for n in TIERS:
            row.append(cell([r.usage_pct[n] for r in runs], ".1f"))
            row.append(cell([r.allocation_pct[n] for r in runs], ".1f"))
        row.append(cell([r.mean_mrt_s for r in runs], ".3f"))
        row.append(cell([r.slo_obedience for r in runs], ".2f"))
        row.append(cell([r.slo_windows for r in runs], ".2f"))
        table.append(row)
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    lines = [f"workload {workload} on {HOSTS[backend]}"]
    for r in table:
        cells = zip(r, widths, strict=True)
        lines.append(
            "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(cells))
        )
    return "\n".join(lines)


def write_outputs(
    out: Path,
    controller: str,
    runs: list[list[dict[str, float]]],
    summaries: list[Summary],
    title: str = "",
) -> None:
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
    plot(out / f"{controller}.png", controller, runs, title)


def knee(curve: Sequence[tuple[float, float]], level_s: float = SLO_S) -> float:
    """Fig. 3's knee: the clients where mRT first crosses `level_s`, linear between the
    (clients, mRT) points around it; nan if it never does."""
    for (n0, m0), (n1, m1) in itertools.pairwise(sorted(curve)):
        if m0 <= level_s < m1:
            return n0 + (level_s - m0) / (m1 - m0) * (n1 - n0)
    return math.nan


def pyplot() -> ModuleType | None:
    """matplotlib's pyplot on the Agg backend, None without matplotlib (the `plot` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def save_figure(fig: Any, path: Path, title: str | None = None) -> None:
    """The suptitle, the layout, the PNG (90 dpi), the figure closed."""
    plt = pyplot()
    if title is not None:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    if plt is not None:
        plt.close(fig)


def _shade_steps(ax: Any, t: np.ndarray, clients: np.ndarray) -> None:
    """Shade the intervals with more clients than the run's fewest (the +500 phases)."""
    if not np.isfinite(clients).any():
        return
    high = clients > np.nanmin(clients) + 1.0
    for k in np.flatnonzero(high):
        ax.axvspan(t[k] - 0.5, t[k] + 0.5, color="0.9", lw=0, zorder=0)


def _column(runs: list[list[dict[str, float]]], key: str) -> np.ndarray:
    n = min(len(r) for r in runs)
    return np.array([[row[key] for row in rows[:n]] for rows in runs], dtype=float)


def plot(path: Path, controller: str, runs: list[list[dict[str, float]]], title: str = "") -> bool:
    """Usage and allocation per tier, and mRT (log axis, the 0.5-s SLO line), like the
    paper's Figs. 7-12: every run drawn as the median and its min-max band; the +500-client
    phases shaded; saturated intervals (a tier at its cap) marked. Needs the optional
    `plot` extra (matplotlib); returns False without it."""
    plt = pyplot()
    if plt is None:
        return False
    t = _column(runs, "interval")[0]
    clients = _column(runs, "clients")[0]
    fig, axes = plt.subplots(1, len(TIERS) + 1, figsize=(6 * (len(TIERS) + 1), 4.2))
    for ax, n in zip(axes, TIERS, strict=False):
        _shade_steps(ax, t, clients)
        for key, label, color in (("usage", "usage", "C0"), ("allocation", "allocation", "C1")):
            v = _column(runs, f"{n}_{key}_pct")
            ax.plot(t, np.median(v, axis=0), color=color, label=f"{label} (median)")
            if len(runs) > 1:
                ax.fill_between(t, v.min(axis=0), v.max(axis=0), color=color, alpha=0.25, lw=0)
        ax.set(title=f"{controller}: {n} tier", xlabel="sample (5 s)", ylabel="CPU % of one CPU")
        ax.set_ylim(0, 105)
    ax = axes[-1]
    _shade_steps(ax, t, clients)
    mrt = np.clip(_column(runs, "mrt_s"), 1e-3, None)
    ax.plot(t, np.median(mrt, axis=0), color="C2", label="mRT (median)")
    if len(runs) > 1:
        ax.fill_between(t, mrt.min(axis=0), mrt.max(axis=0), color="C2", alpha=0.25, lw=0)
    ax.axhline(SLO_S, color="red", linestyle="--", label=f"SLO {SLO_S:g} s")
    if runs and "saturated" in runs[0][0] and _column(runs, "saturated").any():
        sat = _column(runs, "saturated").mean(axis=0)
        hit = sat > 0
        ax.scatter(
            t[hit],
            np.full(hit.sum(), 0.0015),
            marker="|",
            color="k",
            s=60,
            label="saturated (share of runs)",
            alpha=np.clip(sat[hit], 0.2, 1.0),
        )
    ax.set_yscale("log")
    ax.set(title=f"{controller}: mean response time", xlabel="sample (5 s)", ylabel="s (log)")
    handles, labels = [], []
    for a in axes:
        h, lab = a.get_legend_handles_labels()
        for hh, ll in zip(h, lab, strict=True):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    handles.append(plt.Rectangle((0, 0), 1, 1, color="0.9"))
    labels.append("+500-client phase")
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), frameon=False)
    runs_text = f"{len(runs)} run{'s' if len(runs) > 1 else ''}"
    fig.suptitle(f"{title} ({runs_text})" if title else runs_text)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_summary(path: Path, tables: dict[str, dict[str, list[Summary]]], title: str) -> bool:
    """Fig. 13: average mRT and SLO obedience per controller, one bar per table (e.g. SISO
    and MIMO), mean over runs with the std as the error bar."""
    plt = pyplot()
    if plt is None:
        return False
    names = list(dict.fromkeys(c for table in tables.values() for c in table))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    width = 0.8 / max(len(tables), 1)
    x = np.arange(len(names))
    for j, (label, table) in enumerate(tables.items()):
        for ax, metric in zip(axes, ("mean_mrt_s", "slo_obedience"), strict=True):
            vals = [[getattr(s, metric) for s in table.get(c, [])] for c in names]
            mean = [float(np.mean(v)) if v else np.nan for v in vals]
            std = [float(np.std(v)) if v else 0.0 for v in vals]
            ax.bar(x + (j - (len(tables) - 1) / 2) * width, mean, width, yerr=std, label=label)
    axes[0].axhline(SLO_S, color="red", linestyle="--", label=f"SLO {SLO_S:g} s")
    axes[0].set(title="average mRT", ylabel="s")
    axes[1].set(title="SLO obedience (request-weighted)", ylabel="share of requests")
    axes[1].set_ylim(0, 1.05)
    for ax in axes:
        ax.set_xticks(x, names, rotation=20)
    axes[1].legend(loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    save_figure(fig, path, title)
    return True


def plot_curves(
    path: Path,
    xlabel: str,
    curves: dict[str, list[tuple[float, list[float]]]],
    title: str,
    ylabel: str = "average mRT (s)",
    hline: float | None = SLO_S,
    logx: bool = False,
    bands: tuple[float, float] | None = None,
) -> bool:
    """One line per label through (x, values over runs): mean, with the min-max band (the
    parameter studies, Figs. 3, 5, 6 and the theta/sigma figure)."""
    plt = pyplot()
    if plt is None:
        return False
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for label, pts in curves.items():
        xs = np.array([p[0] for p in pts], dtype=float)
        vals = [np.asarray(p[1], dtype=float) for p in pts]
        ax.plot(xs, [v.mean() for v in vals], marker="o", label=label)
        if any(len(v) > 1 for v in vals):
            lo, hi = [v.min() for v in vals], [v.max() for v in vals]
            ax.fill_between(xs, lo, hi, alpha=0.2, lw=0)
    if hline is not None:
        ax.axhline(hline, color="red", linestyle="--", label=f"SLO {hline:g} s")
    if bands is not None:
        ax.axhspan(*bands, color="0.85", lw=0, zorder=0, label="target range")
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    save_figure(fig, path)
    return True
