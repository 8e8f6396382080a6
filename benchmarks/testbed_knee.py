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
missing counts) and knee.png (mRT with the SLO line and the knee; throughput and usage per
tier). Then set KNEE_CLIENTS in viresad/lab/testbed/run.py to the knee printed here.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import sys
import time
from pathlib import Path

import numpy as np

from viresad.lab.reproduction import paper_params
from viresad.lab.results import INTERVAL_S, SLO_S
from viresad.lab.testbed import quiet
from viresad.lab.testbed.run import (
    PAPER_KNEE_CLIENTS,
    RENDER_CPU_MS,
    run_testbed,
    testbed_unavailable_reason,
)
from viresad.workloads import WL1

FIELDS = (
    "clients",
    "mrt_s",
    "throughput_rps",
    "web_usage_pct",
    "db_usage_pct",
    "completed_requests",
    "failed_requests",
    "duration_s",
    "warmup_s",
    "seed",
    "cpu_shares",
    "load_1m",
    "load_5m",
    "quiet",
    "warnings",
    "started",
)


def point(rows: list[dict[str, float]], warmup_s: float) -> dict[str, float]:
    """The figures of one static run's rows after the warm-up (request-weighted mRT)."""
    kept = [r for r in rows if r["time_s"] > warmup_s and r["completed_requests"] > 0]
    done = sum(r["completed_requests"] for r in kept)
    span_s = (kept[-1]["time_s"] - kept[0]["time_s"] + INTERVAL_S) if kept else math.nan
    weighted = sum(r["mrt_s"] * r["completed_requests"] for r in kept)
    return {
        "mrt_s": weighted / done if done else math.nan,
        "throughput_rps": done / span_s if kept else math.nan,
        "web_usage_pct": float(np.nanmean([r["web_usage_pct"] for r in kept])),
        "db_usage_pct": float(np.nanmean([r["db_usage_pct"] for r in kept])),
        "completed_requests": done,
    }


def knee(curve: list[tuple[float, float]], level_s: float = SLO_S) -> float:
    """Clients where mRT first crosses `level_s` (linear between points; nan if never)."""
    for (n0, m0), (n1, m1) in itertools.pairwise(sorted(curve)):
        if m0 <= level_s < m1:
            return n0 + (level_s - m0) / (m1 - m0) * (n1 - n0)
    return math.nan


def plot(path: Path, points: list[dict[str, object]], knee_clients: float, title: str) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    pts = sorted(points, key=lambda p: float(p["clients"]))  # type: ignore[arg-type]
    n = [float(p["clients"]) for p in pts]  # type: ignore[arg-type]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.2))
    ax.plot(n, [float(p["mrt_s"]) for p in pts], marker="o", label="mRT")  # type: ignore[arg-type]
    ax.axhline(SLO_S, color="red", linestyle="--", label=f"SLO {SLO_S:g} s")
    if math.isfinite(knee_clients):
        ax.axvline(knee_clients, color="0.4", linestyle=":", label=f"knee {knee_clients:.0f}")
    ax.set_yscale("log")
    ax.set(xlabel="static clients (100 % caps)", ylabel="mRT, request-weighted (s, log)")
    ax.set_title("mean response time (Fig. 3)")
    ax.legend(frameon=False)
    rps = [float(p["throughput_rps"]) for p in pts]  # type: ignore[arg-type]
    bx.plot(n, rps, marker="o", color="C2", label="throughput")
    bx.set(xlabel="static clients (100 % caps)", ylabel="throughput (requests/s)")
    bx.set_title("throughput and usage per tier (Fig. 4)")
    ux = bx.twinx()
    for tier, color in (("web", "C0"), ("db", "C1")):
        values = [float(p[f"{tier}_usage_pct"]) for p in pts]  # type: ignore[arg-type]
        ux.plot(n, values, marker=".", linestyle="--", color=color, label=f"{tier} usage %")
    ux.set(ylabel="usage (% of one CPU)", ylim=(0, 105))
    (h1, l1), (h2, l2) = bx.get_legend_handles_labels(), ux.get_legend_handles_labels()
    bx.legend(h1 + h2, l1 + l2, frameon=False, loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def read_points(path: Path) -> list[dict[str, object]]:
    if not path.exists():
        return []
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def write_points(path: Path, points: list[dict[str, object]]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS)
        w.writeheader()
        for p in sorted(points, key=lambda p: float(p["clients"])):  # type: ignore[arg-type]
            w.writerow({k: p.get(k, "") for k in FIELDS})
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", default="400,600,800,900,1000,1100,1200,1300,1400")
    ap.add_argument("--duration-s", type=float, default=90.0)
    ap.add_argument("--warmup-s", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cpu-shares", type=int, default=None, help="the tier groups' cpu.shares")
    ap.add_argument("--out", default="docs/testbed/calibration")
    ap.add_argument("--resume", action="store_true", help="keep the points already in knee.csv")
    args = ap.parse_args(argv)
    reason = testbed_unavailable_reason()
    if reason:
        print(f"testbed unavailable: {reason}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "knee.csv"
    points = read_points(csv_path) if args.resume else []
    have = {int(float(p["clients"])) for p in points}  # type: ignore[arg-type]
    wanted = [int(x) for x in args.clients.split(",") if x.strip()]
    todo = [n for n in wanted if n not in have]
    t_start = time.monotonic()
    for k, n in enumerate(todo):
        q = quiet.check()
        if not q.quiet:
            print(f"  warning: machine not quiet: {'; '.join(q.warnings)}", flush=True)
        started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        res = run_testbed(
            "static",
            "wl1",
            args.seed,
            paper_params(),
            duration_s=args.duration_s,
            static_clients=n,
            cpu_shares=args.cpu_shares,
        )
        p: dict[str, object] = {
            "clients": n,
            **point(res.rows, args.warmup_s),
            "failed_requests": res.failed_requests,
            "duration_s": args.duration_s,
            "warmup_s": args.warmup_s,
            "seed": args.seed,
            "cpu_shares": args.cpu_shares or "",
            "load_1m": q.load_avg[0],
            "load_5m": q.load_avg[1],
            "quiet": q.quiet,
            "warnings": "; ".join(q.warnings),
            "started": started,
        }
        points.append(p)
        write_points(csv_path, points)
        elapsed = time.monotonic() - t_start
        eta = elapsed / (k + 1) * (len(todo) - k - 1)
        print(
            f"[{k + 1}/{len(todo)}] {n} clients: mRT {p['mrt_s']:.3f} s, "
            f"{p['throughput_rps']:.1f} req/s, web {p['web_usage_pct']:.1f} %, "
            f"db {p['db_usage_pct']:.1f} %, load {q.load_avg[0]:.2f}, "
            f"elapsed {elapsed:.0f} s, ETA {eta:.0f} s",
            flush=True,
        )
    curve = [(float(p["clients"]), float(p["mrt_s"])) for p in points]  # type: ignore[arg-type]
    k_clients = knee(curve)
    scale = k_clients / PAPER_KNEE_CLIENTS
    title = (
        f"testbed knee {k_clients:.0f} clients (paper {PAPER_KNEE_CLIENTS}): scale {scale:.3f}; "
        f"render {RENDER_CPU_MS:g} ms, {time.strftime('%Y-%m-%d')}"
    )
    plot(out / "knee.png", points, k_clients, title)
    print(title)
    high = WL1.base_clients + WL1.step_clients
    print(f"base {WL1.base_clients * scale:.0f} clients, steps {high * scale:.0f} (KNEE_CLIENTS)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
