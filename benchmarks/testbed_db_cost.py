"""The database tier's CPU time per page of the browsing mix (no cgroups, no clients).

    sudo .venv/bin/python benchmarks/testbed_db_cost.py [--requests 4000] [--seed 1]

Starts the testbed's PostgreSQL on its reused database (viresad.lab.testbed.db.database,
generated on first use), walks the RUBiS browsing mix with one client session
(viresad.lab.testbed.client.Session) and calls the web tier's WSGI app in this process
(render cost off) over one connection; the server backend's CPU time (/proc/PID/stat,
utime + stime, 10-ms ticks) is read before and after every page. Prints, per page, the
requests, the database's and the app's mean CPU milliseconds and the page's share of the
database's time, then the mean per request. The figures are recorded in
viresad/lab/testbed/README.md, "The database tier".
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import sys
import time

from viresad.lab.testbed import app as app_mod
from viresad.lab.testbed.client import Session, TransitionTable
from viresad.lab.testbed.db import PostgresCluster, Sizes, database, ids, prepare
from viresad.lab.testbed.quiet import parse_proc_stat


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        return parse_proc_stat(fh.read())[1] / os.sysconf("SC_CLK_TCK")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--requests", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    sizes = Sizes()
    with database(sizes, log=print) as data:
        cluster = PostgresCluster(data=data)
        try:
            cluster.start()
            with cluster.connect() as conn:
                prepare(conn)
            conn = cluster.connect()
            backend = conn.execute("SELECT pg_backend_pid()").fetchone()[0]
            app = app_mod.make_app(lambda: conn)
            session = Session(TransitionTable.packaged(), random.Random(args.seed), ids(sizes))
            per: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0, 0.0])
            db0, t0 = cpu_s(backend), time.perf_counter()
            for _ in range(args.requests):
                state = session.next_state()
                path, _, query = session.url(state).partition("?")
                env = {"PATH_INFO": path, "QUERY_STRING": query, "REQUEST_METHOD": "GET"}
                c0, p0 = cpu_s(backend), time.process_time()
                app(env, lambda _status, _headers: None)
                entry = per[state]
                entry[0] += 1
                entry[1] += cpu_s(backend) - c0
                entry[2] += time.process_time() - p0
            db_total = cpu_s(backend) - db0
            conn.close()
        finally:
            cluster.cleanup()
    print(
        f"{args.requests} requests in {time.perf_counter() - t0:.1f} s: database "
        f"{1000 * db_total / args.requests:.2f} ms of CPU per request"
    )
    for page, (n, db, own) in sorted(per.items(), key=lambda kv: -kv[1][1]):
        print(
            f"{page:26s} {int(n):6d} requests  db {1000 * db / n:6.2f} ms  "
            f"app {1000 * own / n:5.2f} ms  {db / max(db_total, 1e-9):5.0%} of the db's time"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
