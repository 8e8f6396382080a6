"""`viresad frontier`: each filter's slack/shortfall frontier over its knob, per trace.

For every filter, trace and knob value (the paper's c, or adaptive's target exceedance):
  slack       1 - sum(usage) / sum(allocation in force)
  shortfall   share of intervals with usage > allocation in force
  CPU deficit sum(max(0, usage - allocation in force)) / sum(usage)
Written to DIR as frontier.csv and frontier.json, one PNG per trace (shortfall, log axis,
against slack; `oracle` allocates each interval's own usage / c: the limit no predictor
reaches) and summary.txt: each filter's shortfall interpolated at slack levels common to
all filters, and which filter is lowest at each (it dominates when lowest at all).

The knob values of one filter are replayed together: the batch is repeated once per value
(domain i of copy v has the knob's v-th value), so one vectorised pass gives the curve.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from viresad.fleet.engine import ParamsFor, Sums, combine, replay_batch
from viresad.fleet.io import Batch
from viresad.params import ADAPTIVE, FilterParams
from viresad.replay import ORACLE, ReplayRun
from viresad.trace import TraceError, trace_stem

KNOBS = {"c": "c", "target": "target_exceedance"}  # flag name -> FilterParams field
DEFAULT_C = "c=0.5:0.95:0.05"
DEFAULT_TARGET = "target=0.005:0.2"
LEVELS = 6  # common slack levels of the summary


@dataclass(frozen=True)
class Knob:
    name: str  # c or target
    values: tuple[float, ...]

    @property
    def field(self) -> str:
        return KNOBS[self.name]


def parse_knob(text: str) -> Knob:
    """c=LO:HI:STEP (inclusive) or target=LO:HI[:STEP] (without STEP: 10 values spaced
    evenly on a log scale, as exceedances span decades)."""
    name, sep, spec = text.partition("=")
    if not sep or name not in KNOBS:
        raise TraceError(f"--knob {text!r}: expected c=LO:HI:STEP or target=LO:HI[:STEP]")
    try:
        parts = [float(x) for x in spec.split(":")]
    except ValueError:
        raise TraceError(f"--knob {text!r}: LO:HI[:STEP] must be numbers") from None
    if len(parts) not in (2, 3) or not parts[0] < parts[1]:
        raise TraceError(f"--knob {text!r}: expected LO:HI[:STEP] with LO < HI")
    lo, hi = parts[0], parts[1]
    if len(parts) == 3:
        if parts[2] <= 0:
            raise TraceError(f"--knob {text!r}: STEP must be > 0")
        count = math.floor((hi - lo) / parts[2] + 1e-9) + 1
        values = [round(lo + i * parts[2], 12) for i in range(count)]
    elif name == "target":
        values = np.geomspace(lo, hi, 10).round(12).tolist()
    else:
        values = np.linspace(lo, hi, 10).round(12).tolist()
    if len(values) > 200:
        raise TraceError(f"--knob {text!r}: {len(values)} values; at most 200")
    return Knob(name, tuple(values))


def knob_for(filter_name: str, given: Knob | None) -> Knob:
    """The knob a filter sweeps: adaptive its target exceedance, the others c (unless the
    given knob is one the filter has: target applies to adaptive only)."""
    if given is not None and (given.name == "c") != (filter_name == ADAPTIVE):
        return given
    return parse_knob(DEFAULT_TARGET if filter_name == ADAPTIVE else DEFAULT_C)


def check_knob(filter_name: str, knob: Knob, base: FilterParams) -> None:
    for v in knob.values:
        p = base if filter_name == ORACLE else replace(base, filter=filter_name)
        problems = replace(p, **{knob.field: v}).problems()
        if problems:
            name, message = problems[0]
            raise TraceError(f"--knob {knob.name}={v:g} ({filter_name}): {name} {message}")


def frontier_batch(batch: Batch, filter_name: str, params_for: ParamsFor, knob: Knob) -> list[Sums]:
    """Sums per knob value for one batch: the batch repeated once per value, one pass."""
    d, n, k = len(batch.names), len(batch), len(knob.values)
    codes = np.concatenate([batch.codes + v * d for v in range(k)])
    wide = Batch(
        batch.path,
        np.tile(batch.time_s, k),
        codes,
        tuple(f"{v}\x00{name}" for v in range(k) for name in batch.names),
        np.tile(batch.usage_pct, k),
        None if batch.usage_max is None else np.tile(batch.usage_max, k),
        None if batch.usage_std is None else np.tile(batch.usage_std, k),
    )
    made: dict[tuple[int, int], tuple[FilterParams, FilterParams]] = {}

    def wide_params(key: str) -> FilterParams:
        v, _, name = key.partition("\x00")
        p = params_for(name)
        entry = made.get((id(p), int(v)))
        if entry is None or entry[0] is not p:
            entry = made[(id(p), int(v))] = (p, replace(p, **{knob.field: knob.values[int(v)]}))
        return entry[1]

    run = replay_batch(wide, filter_name, wide_params)
    sums = []
    for v in range(k):
        rows = slice(v * n, (v + 1) * n)
        part = ReplayRun(
            filter_name, run.prediction[rows], run.allocation[rows], run.in_force[rows]
        )
        sums.append(Sums.of(batch.usage_pct, part))
    return sums


@dataclass(frozen=True)
class Point:
    trace: str
    filter: str
    knob: str
    value: float
    intervals: int
    mean_usage_pct: float
    mean_allocation_pct: float
    slack: float
    shortfall: float
    cpu_deficit: float


def points(
    trace: str, filter_name: str, knob: Knob, per_batch: Sequence[Sequence[Sums]]
) -> list[Point]:
    out = []
    for i, value in enumerate(knob.values):
        s, deficit = combine(filter_name, [b[i] for b in per_batch])
        out.append(
            Point(
                trace,
                filter_name,
                knob.name,
                value,
                s.intervals,
                s.mean_usage_pct,
                s.mean_allocation_pct,
                s.slack,
                s.shortfall,
                deficit,
            )
        )
    return out


def _curve(pts: Sequence[Point]) -> tuple[np.ndarray, np.ndarray]:
    """(slack, shortfall) sorted by slack, for interpolation."""
    order = sorted(pts, key=lambda p: p.slack)
    return np.array([p.slack for p in order]), np.array([p.shortfall for p in order])


def compare(pts: Sequence[Point]) -> dict:
    """Shortfall of each filter at slack levels every filter reaches (oracle aside: its
    shortfall is 0 at every slack it has); the lowest at each level; the one that
    dominates (lowest at every level), if any."""
    by: dict[str, list[Point]] = {}
    for p in pts:
        if p.filter != ORACLE:
            by.setdefault(p.filter, []).append(p)
    oracle = [p.slack for p in pts if p.filter == ORACLE]
    doc: dict = {"oracle_min_slack": min(oracle) if oracle else None, "levels": []}
    if not by:
        return doc
    lo = max(min(p.slack for p in v) for v in by.values())
    hi = min(max(p.slack for p in v) for v in by.values())
    if not lo < hi:
        doc["note"] = "the filters' slack ranges do not overlap: widen --knob"
        return doc
    best_all: set[str] | None = None
    for level in np.linspace(lo, hi, LEVELS):
        at = {f: float(np.interp(level, *_curve(v))) for f, v in by.items()}
        low = min(at.values())
        best = sorted(f for f, x in at.items() if x <= low + 1e-12)
        doc["levels"].append({"slack": float(level), "shortfall": at, "lowest": best})
        best_all = set(best) if best_all is None else best_all & set(best)
    doc["dominates"] = sorted(best_all or ())
    return doc


def format_summary(trace: str, doc: dict) -> str:
    lines = [f"trace: {trace}"]
    if doc.get("oracle_min_slack") is not None:
        lines.append(f"  oracle: shortfall 0 from slack {doc['oracle_min_slack']:.3f}")
    if not doc["levels"]:
        lines.append(f"  {doc.get('note', 'no common slack level')}")
        return "\n".join(lines)
    filters = list(doc["levels"][0]["shortfall"])
    lines.append("  shortfall at slack " + "".join(f"{f:>10}" for f in filters) + "  lowest")
    for lv in doc["levels"]:
        row = "".join(f"{lv['shortfall'][f]:>10.4f}" for f in filters)
        lines.append(f"  {lv['slack']:>18.3f}{row}  {','.join(lv['lowest'])}")
    dom = doc.get("dominates") or []
    lines.append(
        f"  dominates: {', '.join(dom)} (lowest shortfall at every common slack level)"
        if dom
        else "  no filter is lowest at every common slack level"
    )
    return "\n".join(lines)


def write_outputs(out: Path, traces: Sequence[str], pts: Sequence[Point], docs: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    cols = list(Point.__dataclass_fields__)
    with open(out / "frontier.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for p in pts:
            w.writerow([getattr(p, c) for c in cols])
    doc = {"points": [p.__dict__ for p in pts], "summary": docs}
    (out / "frontier.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    (out / "summary.txt").write_text(
        "\n\n".join(format_summary(t, docs[t]) for t in traces) + "\n", encoding="utf-8"
    )
    for t in traces:
        plot(out / f"{trace_stem(t)}.png", t, [p for p in pts if p.trace == t])


def plot(path: Path, trace: str, pts: Sequence[Point]) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the plot extra; the CSV and JSON are written regardless
        return
    n = max((p.intervals for p in pts), default=1)
    floor = 0.5 / n  # a shortfall of 0 drawn at half of one interval's share (log axis)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for f in dict.fromkeys(p.filter for p in pts):
        mine = [p for p in pts if p.filter == f]
        if f == ORACLE:
            x = min(p.slack for p in mine)
            ax.axvline(x, color="black", linestyle="--", linewidth=1)
            ax.text(
                x,
                0.02,
                " oracle: shortfall 0 from here",
                fontsize=8,
                transform=ax.get_xaxis_transform(),
            )
            continue
        xs, ys = _curve(mine)
        ax.plot(xs, np.maximum(ys, floor), marker="o", markersize=3, label=f)
    ax.set_yscale("log")
    ax.set_xlabel("slack (1 - usage / allocation)")
    ax.set_ylabel("shortfall (share of intervals, log)")
    ax.set_title(f"{trace_stem(trace)}: {n} intervals", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
