"""One controller setting on the real two-tier testbed, at a calibration's scale, seed by seed.

    sudo .venv/bin/python benchmarks/testbed_point.py \\
        'adaptive-p0.15:filter=adaptive,target_exceedance=0.15' [--workload wl1] \\
        [--seeds 1,2,3] [--calibration docs/testbed/calibration/2026-12-24-1710]

A point beside the campaign's rows (docs/testbed/campaign/report.md): the campaign runs
each controller with the paper's parameters (reproduction.paper_params: the guard off,
the printed equations); this runs one with other values, the same way and at the same scale,
and prints each seed's web and db allocation, SLO obedience (request-weighted) and mRT,
then their mean. The setting is NAME:KEY=VAL,... as sweep_adaptive.py's --variant. The
machine must be quiet, as for the campaign (~4.3 min a run).
"""

from __future__ import annotations

import argparse
import statistics
from dataclasses import replace
from pathlib import Path

from sweep_adaptive import parse_variant

from viresad.lab.reproduction import paper_params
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
    print("seed  web alloc %  db alloc %  web use %  db use %  mRT s  SLO obedience")
    rows = []
    for seed in seeds:
        s = run_testbed(
            controller, args.workload, seed, params, duration_s=args.duration_s, scale=cal.scale
        ).summary
        assert s is not None
        rows.append(s)
        print(
            f"{seed:>4}  {s.allocation_pct['web']:>11.1f}  {s.allocation_pct['db']:>10.1f}"
            f"  {s.usage_pct['web']:>9.1f}  {s.usage_pct['db']:>8.1f}  {s.mean_mrt_s:>5.3f}"
            f"  {s.slo_obedience:>13.2f}",
            flush=True,
        )

    def mean(get) -> str:
        vals = [get(s) for s in rows]
        spread = statistics.stdev(vals) if len(vals) > 1 else 0.0
        return f"{statistics.mean(vals):.2f} ± {spread:.2f}"

    print(
        f"mean  web alloc {mean(lambda s: s.allocation_pct['web'])}, db alloc "
        f"{mean(lambda s: s.allocation_pct['db'])}, mRT {mean(lambda s: s.mean_mrt_s)} s, "
        f"SLO obedience {mean(lambda s: s.slo_obedience)}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
