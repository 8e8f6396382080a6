"""One controller setting on the real two-tier testbed, at a calibration's scale, seed by seed.

    sudo .venv/bin/python benchmarks/testbed_point.py \\
        'adaptive-p0.15:filter=adaptive,target_exceedance=0.15' [--workload wl1] \\
        [--seeds 1,2,3] [--calibration docs/testbed/calibration/2026-12-24-1710]

A point beside the campaign's rows (docs/testbed/campaign/report.md): the campaign runs
each controller with the paper's parameters (reproduction.paper_params: the guard off,
the printed equations); this runs one with other values, the same way and at the same scale,
and prints the paper's table (results.format_table) with a row per seed, then their mean
± std. The setting is NAME:KEY=VAL,... as sweep_adaptive.py's --variant. The
machine must be quiet, as for the campaign (~4.3 min a run).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from sweep_adaptive import parse_variant

from viresad.lab.reproduction import paper_params
from viresad.lab.results import format_table
from viresad.lab.testbed import calibration
from viresad.lab.testbed.run import run_testbed

DURATION_S = 250.0  # the paper's, as the campaign's


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("setting", help="NAME:filter=CTL,KEY=VAL,... (the controller's parameters)")
    ap.add_argument("--workload", default="wl1", choices=("wl1", "wl2"))
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--calibration", default="docs/testbed/calibration/2026-12-24-1710")
    ap.add_argument("--duration-s", type=float, default=DURATION_S)
    args = ap.parse_args(argv)
    name, overrides = parse_variant(args.setting)
    controller = overrides.pop("filter", "adaptive")
    params = replace(paper_params(), filter=controller, **overrides)
    cal = calibration.read(Path(args.calibration))
    seeds = [int(s) for s in args.seeds.split(",")]
    print(
        f"{name}: {controller} {overrides}, {args.workload}, seeds {seeds}, "
        f"calibration {cal.folder} (knee {cal.knee_clients:.0f}, scale {cal.scale:.3f})"
    )
    summaries = []
    for seed in seeds:
        res = run_testbed(
            controller, args.workload, seed, params, duration_s=args.duration_s, scale=cal.scale
        )
        assert res.summary is not None
        summaries.append(res.summary)
        print(f"seed {seed} done: SLO obedience {res.summary.slo_obedience:.2f}", flush=True)
    # one row per seed, then the mean ± std over the seeds (as the campaign's tables)
    rows = {f"{name} seed {seed}": [r] for seed, r in zip(seeds, summaries, strict=True)}
    print(format_table(args.workload, {**rows, name: summaries}, backend="cgroup"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
