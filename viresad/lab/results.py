"""The lab's results: per-interval rows, the paper's summary figures, the table and the files.

Both lab hosts (the simulated host of `viresad.lab.experiment`, the real testbed of
`viresad.lab.testbed.run`) produce the same rows, one per 5-s control interval:
`interval`, `time_s`, `clients`, per tier `TIER_usage_pct` (the interval's mean usage),
`TIER_allocation_pct` (the cap in force during it: the one written after the previous
interval, a_max first) and `TIER_mrt_s` (nan where not measured), then `mrt_s` (the
application's mean response time in the window) and `completed_requests`.

The metrics are the paper's (docs/paper-notes.md): SLO obedience = fraction of windows with
mRT < 0.5 s, average mRT = mean of the window means, CR = completed requests.

Written per controller by `write_outputs`: CONTROLLER.csv (every row of every run, with
its run index), CONTROLLER.json (the per-run summaries), CONTROLLER.png (the first run).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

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
    slo_obedience: float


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


def summarize(controller: str, rows: list[dict[str, float]]) -> Summary:
    mrt = np.array([r["mrt_s"] for r in rows])
    return Summary(
        controller=controller,
        completed_requests=float(sum(r["completed_requests"] for r in rows)),
        usage_pct={n: float(np.nanmean([r[f"{n}_usage_pct"] for r in rows])) for n in TIERS},
        allocation_pct={n: float(np.mean([r[f"{n}_allocation_pct"] for r in rows])) for n in TIERS},
        mean_mrt_s=float(np.nanmean(mrt)),
        slo_obedience=float(np.mean(mrt < SLO_S)),
    )


def format_table(workload: str, results: dict[str, list[Summary]], backend: str = "fake") -> str:
    """The paper's table, one row per controller; mean±std over repeats when repeated."""
    header = ["controller", "CR"]
    for n in TIERS:
        header += [f"{n} use %", f"{n} alloc %"]
    header += ["avg mRT s", "SLO obed."]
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
    out: Path, controller: str, runs: list[list[dict[str, float]]], summaries: list[Summary]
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
    t = [r["interval"] for r in rows]
    fig, axes = plt.subplots(1, len(TIERS) + 1, figsize=(5 * (len(TIERS) + 1), 3.6))
    for ax, n in zip(axes, TIERS, strict=False):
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
