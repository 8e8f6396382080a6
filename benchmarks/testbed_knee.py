"""The testbed's Fig. 3: mRT and throughput against static clients at 100 % caps.

    sudo .venv/bin/python benchmarks/testbed_knee.py [--clients 400,600,...]
        [--duration-s 90] [--warmup-s 30] [--seed 1] [--cpu-shares N]
        [--out docs/testbed/calibration] [--resume]

Each point is one real testbed run (viresad.lab.testbed.run.run_testbed, controller
`static`: both caps at a_max) with N clients throughout, WL1's think time, for
`--duration-s`; the first `--warmup-s` are left out (sessions start at Home and reach the
database-heavy searches after a few pages). Per point: the request-weighted mRT and the
throughput of the windows after the warm-up, the tiers' mean usage, the failed requests,
and the machine's state before the run (viresad.lab.testbed.quiet: load averages, busy
CPUs and processes). The knee is where mRT crosses the 0.5-s SLO (linear interpolation
between the points around it), as the paper's 1,350 clients.

Written to OUT: knee.csv (one row per point, rewritten after each point so an interrupted
sweep keeps its points; --resume keeps the points of an earlier sweep and runs only the
missing counts), knee.png (mRT with the SLO line and the knee; throughput and usage per
tier) and machine.json (the machine, its speed probe before the sweep, the knee, the
scale, and the confirmation point at the knee run after the sweep):
viresad.lab.testbed.calibration. The campaign takes the first calibration whose knee a
confirmation point holds on the machine it runs on, those made at its probe first (and
makes one when none does).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from viresad.lab.testbed import calibration as cal
from viresad.lab.testbed.run import testbed_unavailable_reason
from viresad.workloads import WL1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", default=",".join(map(str, cal.SWEEP_CLIENTS)))
    ap.add_argument("--duration-s", type=float, default=cal.SWEEP_DURATION_S)
    ap.add_argument("--warmup-s", type=float, default=cal.SWEEP_WARMUP_S)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cpu-shares", type=int, default=None, help="the tier groups' cpu.shares")
    ap.add_argument("--out", default="docs/testbed/calibration")
    ap.add_argument("--resume", action="store_true", help="keep the points already in knee.csv")
    args = ap.parse_args(argv)
    reason = testbed_unavailable_reason()
    if reason:
        print(f"testbed unavailable: {reason}", file=sys.stderr)
        return 2
    try:
        made = cal.calibrate(
            Path(args.out),
            [int(x) for x in args.clients.split(",") if x.strip()],
            say=lambda msg: print(msg, flush=True),
            duration_s=args.duration_s,
            warmup_s=args.warmup_s,
            seed=args.seed,
            cpu_shares=args.cpu_shares,
            resume=args.resume,
        )
    except ValueError as exc:
        print(f"testbed_knee: {exc}", file=sys.stderr)
        return 1
    high = WL1.base_clients + WL1.step_clients
    print(f"base {WL1.base_clients * made.scale:.0f} clients, steps {high * made.scale:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
