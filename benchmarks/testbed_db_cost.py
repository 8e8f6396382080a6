"""The database tier's CPU time per page of the browsing mix (no cgroups, no clients).

    sudo .venv/bin/python benchmarks/testbed_db_cost.py [--requests 4000] [--seed 1]
        [--repeat 1] [--gap-s 0]

Starts the testbed's PostgreSQL on its reused database (viresad.lab.testbed.db.database,
generated on first use), walks the RUBiS browsing mix with one client session
(viresad.lab.testbed.client.Session) and calls the web tier's WSGI app in this process
(render cost off) over one connection; the server backend's CPU time (/proc/PID/stat,
utime + stime, 10-ms ticks) is read before and after every page. Prints, per page, the
requests, the database's and the app's mean CPU milliseconds and the page's share of the
database's time, then the mean per request. The figures are recorded in
viresad/lab/testbed/README.md, "The database tier". The walk is the calibration's speed probe
(viresad.lab.testbed.calibration.probe). `--repeat N` walks it N times, `--gap-s` apart,
and prints each walk's figures and their range: how far one probe moves on this machine
(docs/testbed/README.md, "A machine whose speed moves").
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from viresad.lab.testbed import calibration as cal


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1, help="walks, each of --requests")
    ap.add_argument("--gap-s", type=float, default=0.0, help="pause between walks")
    args = ap.parse_args(argv)
    per: dict[str, list[float]] = {}
    speeds = []
    for k in range(args.repeat):
        if k:
            time.sleep(args.gap_s)
        t0 = time.perf_counter()
        speeds.append(cal.probe(args.requests, args.seed, per_page=per))
        print(f"{args.requests} requests in {time.perf_counter() - t0:.1f} s: {speeds[-1].text()}")
    if len(speeds) > 1:
        for what in ("db_ms", "app_ms"):
            vals = [getattr(s, what) for s in speeds]
            print(
                f"{what}: min {min(vals):.2f}, median {statistics.median(vals):.2f}, "
                f"max {max(vals):.2f} over {len(vals)} walks"
            )
    db_total = sum(db for _, db, _ in per.values())
    for page, (n, db, own) in sorted(per.items(), key=lambda kv: -kv[1][1]):
        print(
            f"{page:26s} {int(n):6d} requests  db {1000 * db / n:6.2f} ms  "
            f"app {1000 * own / n:5.2f} ms  {db / max(db_total, 1e-9):5.0%} of the db's time"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
