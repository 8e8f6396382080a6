"""`filter: adaptive` against the paper's filters: the frontier at common slack, and calibration.

    python benchmarks/sweep_adaptive.py [TRACE...] [--variant NAME:KEY=VALUE,...]...
        [--calibration-a-min PCT]

Per trace (default: the three uncapped RUBiS runs and the ten PlanetLab days of the shared
reference set), with viresad.fleet.frontier's sweep (the batch repeated per knob value):
- frontier: shortfall at 7 slack levels from the oracle's least slack (c = 0.95) to it
  + 15 points, of the best paper filter (kalman, hinf, mcckf, last, each over c = 0.3..1.0,
  the lowest at each level) and of each adaptive variant (over its target exceedance),
  and their ratio (issue 14's goal: <= 0.5); '-' where a curve does not reach the level.
- calibration: for target exceedance 0.01, 0.05, 0.10, the realised shortfall overall and
  of the median domain, per variant; and the most a domain can fall short at a_min
  (overall and median of min(target, share of its intervals with usage > a_min)): an
  allocation is never below a_min, so no controller falls short more often than that.
A variant is adaptive with the defaults of viresad/params.py and the given overrides
(`default` has none).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from viresad.fleet.engine import replay_batch
from viresad.fleet.frontier import Knob, Point, _curve, parse_knob
from viresad.fleet.io import read_whole
from viresad.fleet.run import frontier_local
from viresad.params import FilterParams
from viresad.replay import ORACLE

PAPER = ("kalman", "hinf", "mcckf", "last")
PAPER_KNOB = "c=0.3:1.0:0.02"
TARGETS = Knob("target", tuple(np.geomspace(0.002, 0.5, 16).round(6).tolist()))
ORACLE_KNOB = Knob("c", (0.95,))  # the least slack of the frontier's oracle
SPAN = 0.15  # the goal's slack range: the oracle's + 15 points
LEVELS = 7
CALIBRATION = (0.01, 0.05, 0.10)
DEFAULT_VARIANTS = (
    "default:",
    "gain0:calibration_gain=0",
    "gain0.3:calibration_gain=0.3",
    "gain3:calibration_gain=3",
    "window24:error_window=24",
    "window96:error_window=96",
    "no-moves:saturation_growth=1,max_drop=1",
)


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, spec = text.partition(":")
    fields = FilterParams.__dataclass_fields__
    overrides: dict = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition("=")
        kind = type(getattr(FilterParams(), key)) if key in fields else None
        if kind is None:
            raise SystemExit(f"--variant {text!r}: {key!r} is not a controller parameter")
        overrides[key] = kind(float(value)) if kind in (int, float) else kind(value)
    return name, overrides


def at_levels(pts: list[Point], levels: np.ndarray) -> np.ndarray:
    """Shortfall interpolated at each slack level; NaN outside the curve's slack range."""
    x, y = _curve(pts)
    return np.interp(levels, x, y, left=np.nan, right=np.nan)


def frontier(trace: str, variants: dict[str, FilterParams]) -> None:
    base = FilterParams(filter="adaptive")
    knobs = {f: parse_knob(PAPER_KNOB) for f in PAPER} | {ORACLE: ORACLE_KNOB}
    pts = frontier_local(trace, [*PAPER, ORACLE], lambda _: base, knobs)
    low = min(p.slack for p in pts if p.filter == ORACLE)
    levels = np.linspace(low, low + SPAN, LEVELS)
    best = np.nanmin([at_levels([p for p in pts if p.filter == f], levels) for f in PAPER], 0)
    print("  frontier (shortfall at slack; ratio = adaptive / best paper filter)")
    print("    slack            " + "".join(f"{s:>8.3f}" for s in levels))
    print("    best paper       " + "".join(_cell(b) for b in best))
    for name, params in variants.items():
        mine = frontier_local(trace, ["adaptive"], lambda _, q=params: q, {"adaptive": TARGETS})
        sf = at_levels(mine, levels)
        span = f"[{min(p.slack for p in mine):.3f}-{max(p.slack for p in mine):.3f}]"
        print(f"    {name:<17}" + "".join(_cell(s) for s in sf) + f"  slack {span}")
        print(f"    {'  ratio':<17}" + "".join(_cell(r, 2) for r in sf / best))


def _cell(value: float, digits: int = 4) -> str:
    return f"{'-':>8}" if not np.isfinite(value) else f"{value:>8.{digits}f}"


def calibration(trace: str, variants: dict[str, FilterParams], a_min: float | None) -> None:
    batch = read_whole(trace)
    usage = batch.usage_pct
    n = np.bincount(batch.codes, minlength=len(batch.names))
    floor = a_min if a_min is not None else FilterParams().a_min
    above = np.bincount(batch.codes, weights=usage > floor, minlength=len(batch.names)) / n
    head = "".join(f"{f'p={p:g}':>22}" for p in CALIBRATION)
    print(f"  calibration at a_min {floor:g} (realised shortfall overall / median domain)")
    print(f"    {'':<17}{head}")
    bound = [np.minimum(p, above) for p in CALIBRATION]
    print(f"    {'most possible':<17}" + "".join(_pair(b.mean(), np.median(b)) for b in bound))
    for name, params in variants.items():
        cells = []
        for p in CALIBRATION:
            q = replace(params, target_exceedance=p)
            if a_min is not None:
                q = replace(q, a_min=a_min)
            run = replay_batch(batch, "adaptive", lambda _, q=q: q)
            short = usage > run.in_force
            per = np.bincount(batch.codes, weights=short, minlength=len(batch.names)) / n
            cells.append(_pair(short.mean(), np.median(per)))
        print(f"    {name:<17}" + "".join(cells))


def _pair(overall: float, median: float) -> str:
    return f"{overall:>12.4f} / {median:.4f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trace", nargs="*")
    ap.add_argument("--variant", action="append", metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--calibration-a-min", type=float, metavar="PCT")
    ap.add_argument("--no-frontier", action="store_true")
    args = ap.parse_args()
    shared = Path(os.environ.get("VIRESAD_SHARED", "../shared")) / "data"
    traces = args.trace or [
        *map(str, sorted((shared / "viresa-rubis").glob("uncapped-*.csv"))),
        *map(str, sorted((shared / "planetlab").glob("*.csv.gz"))),
    ]
    variants = {
        name: replace(FilterParams(filter="adaptive"), **overrides)
        for name, overrides in map(parse_variant, args.variant or DEFAULT_VARIANTS)
    }
    for trace in traces:
        print(f"trace: {trace}")
        if not args.no_frontier:
            frontier(trace, variants)
        calibration(trace, variants, args.calibration_a_min)
        print(flush=True)


if __name__ == "__main__":
    main()
