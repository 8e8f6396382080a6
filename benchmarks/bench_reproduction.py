"""Speed of the whole simulated reproduction of the paper (issue 13's target: < 2 minutes
on one core).

Runs viresad.lab.reproduction.reproduce: SISO (kalman, hinf, mcckf, last, static, oracle)
and MIMO (kalman, hinf, mcckf printed only, last), WL1 and WL2, the printed and the code
equations, --seeds seeds each, on the closed-loop simulated host; the process is pinned to
one CPU. Prints the runs, the wall and CPU time, and the target. No figures (matplotlib
time is not the reproduction's).

    python benchmarks/bench_reproduction.py [--seeds 5] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from viresad.lab.reproduction import reproduce

TARGET_S = 120.0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=3, help="timed runs (the median is reported)")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    seeds = tuple(range(1, args.seeds + 1))
    walls, cpus, runs = [], [], 0
    for _ in range(args.repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        cells = reproduce(seeds)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        runs = sum(len(v) for v in cells.values())
    wall = statistics.median(walls)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"
    )
    print(f"table cells: {len(cells)}, closed-loop runs of 250 s: {runs}")
    print(
        f"wall {wall:.2f} s (median of {args.repeat}; min {min(walls):.2f}, max {max(walls):.2f}),"
        f" CPU {statistics.median(cpus):.2f} s, {wall / runs * 1000:.1f} ms per run"
    )
    verdict = "met" if wall < TARGET_S else "NOT met"
    print(f"target: the whole reproduction in < {TARGET_S:.0f} s on one core: {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
