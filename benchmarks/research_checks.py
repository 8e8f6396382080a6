"""Figures of docs/research.md that no table of `python -m viresad.lab.reproduction` holds.

    python benchmarks/research_checks.py [--seeds 5]

Prints: WL2 on the simulated host with the transition table's walk scaled to a 6.6-s mean
think time (the paper's own WL2 figures imply about that; "Why WL2 misses"), and the web
tier's usage at the Fig. 3 knee (1,350 static clients, 100 % allocation).
"""

from __future__ import annotations

import argparse
import statistics

from viresad.lab.experiment import run_controller
from viresad.lab.plant import PlantConfig
from viresad.lab.reproduction import paper_params


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--think-s", type=float, default=6.6)
    args = ap.parse_args()
    seeds = range(1, args.seeds + 1)
    host = PlantConfig(think_s=args.think_s)
    print(f"WL2, walk scaled to a {args.think_s:g}-s mean think time, seeds 1-{args.seeds}:")
    for ctl in ("kalman", "mcckf", "static"):
        runs = [run_controller(ctl, "wl2", s, paper_params(), host=host)[1] for s in seeds]
        cr = statistics.fmean(r.completed_requests for r in runs)
        slo = statistics.fmean(r.slo_obedience for r in runs)
        print(f"  {ctl:7s} CR {cr:8.0f}  SLO obedience {slo:.2f}")
    knee = [
        run_controller("static", "wl1", s, paper_params(), static_clients=1350)[1] for s in seeds
    ]
    web = statistics.fmean(r.usage_pct["web"] for r in knee)
    print(f"web usage at 1,350 static clients, 100 % allocation: {web:.1f} %")


if __name__ == "__main__":
    main()
