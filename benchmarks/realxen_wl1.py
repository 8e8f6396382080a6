"""The paper's WL1 schedule on a real Xen 4.17 host (QEMU TCG), CPU only.

    .venv/bin/python benchmarks/realxen_wl1.py [--filters kalman,hinf,mcckf,last]
        [--scheduler credit2|credit] [--base 35] [--high 60] [--out docs/realxen]

WL1 (viresad/workloads.py; Makridis et al.): 700 clients, +500 during samples 10-25 and
30-45 of 5 s, 250 s in all. Here the clients become a guest's CPU demand: `--base` % of one
vCPU (700 clients) and `--high` % (by default in proportion, 1200 clients: 35 x 1200/700 =
60) during 50-125 s and 150-225 s. For each
filter the guest is created afresh with the schedule on its kernel command line, viresad
runs in Dom0 as in production (that filter, every other setting from config/host.yaml),
and Dom0's recorder reads usage (xentop) and cap (xl sched-credit2) once a second.
Written: OUT/wl1-FILTER.csv (per 5-s interval: nominal demand, usage, cap in force, seconds
at cap), OUT/wl1-summary.csv, OUT/wl1.png. No application runs: no response times.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from realxen import host as rx  # noqa: E402
from viresad.workloads import WL1  # noqa: E402

INTERVAL = 5  # seconds per sample, the daemon's interval
SAMPLES = round(WL1.period_s / INTERVAL)
HIGH = [(round(lo / INTERVAL), round(hi / INTERVAL)) for lo, hi in WL1.step_windows_s]


def schedule(base: int, high: int) -> list[tuple[int, int]]:
    pts = []
    for a, b in HIGH:
        pts += [(high, a * INTERVAL), (base, b * INTERVAL)]
    return pts


def nominal(k: int, base: int, high: int) -> int:
    return high if any(a <= k < b for a, b in HIGH) else base


def config(filt: str) -> str:
    return rx.host_config(filter=filt, on_exit="uncap")


def run_one(h: rx.Host, filt: str, base: int, high: int, lead_s: float) -> list[dict]:
    t0 = h.now() + lead_s  # Dom0's clock, which the guest and the recorder use
    h.create_guest("web", duty_pct=base, sched=schedule(base, high), t0=t0)
    h.start_recorder(f"wl1-{filt}")
    h.start_daemon(config(filt), tag=f"viresad-{filt}")
    h.sleep_until(t0 + SAMPLES * INTERVAL + 2)
    h.stop_daemon(tag=f"viresad-{filt}")
    rows = h.stop_recorder(f"wl1-{filt}")
    h.destroy("web")
    out = []
    for k in range(SAMPLES):
        w = [
            r
            for r in rows
            if t0 + k * INTERVAL <= r["t"] < t0 + (k + 1) * INTERVAL and "web" in r["cpu"]
        ]
        if not w:
            continue
        usage = sum(r["cpu"]["web"] for r in w) / len(w)
        caps = [r["caps"].get("web", 0) or 100 for r in w]
        at_cap = sum(1 for r, c in zip(w, caps, strict=False) if r["cpu"]["web"] >= c - 2.0)
        out.append(
            {
                "interval": k,
                "t_s": k * INTERVAL,
                "demand_nominal": nominal(k, base, high),
                "usage": round(usage, 2),
                "cap": caps[-1],
                "seconds_at_cap": at_cap,
                "seconds": len(w),
            }
        )
    return out


def step_lags(rows: list[dict], high: float, key: str = "usage") -> list[int]:
    """Per step up, the intervals until `key` (usage, or the cap: issue 14's step lag)
    reached 0.9 x the new demand `high` (-1: never)."""
    lags = []
    for a, b in HIGH:
        after = [r for r in rows if a <= r["interval"] < b]
        hit = [r["interval"] - a for r in after if r[key] >= 0.9 * high]
        lags.append(hit[0] if hit else -1)
    return lags


def measured_high(results: dict[str, list[dict]], high: int) -> float:
    """The guest's own demand in the high phases: the median usage of its high intervals
    below 0.9 x the cap, over every run. A guest below its cap has no backlog, so there it
    uses what it asks for. An emulated guest need not read its nominal duty (at a nominal
    60 %, one host read 63.5 %, another 81.3 %). Without such an interval, the nominal."""
    free = [
        r["usage"]
        for rows in results.values()
        for r in rows
        if r["demand_nominal"] == high and r["usage"] < 0.9 * r["cap"]
    ]
    return statistics.median(free) if free else float(high)


def read_rows(path: Path) -> list[dict]:
    """One run's rows back from its CSV (numbers as numbers)."""
    with open(path, newline="") as fh:
        return [
            {k: float(v) if "." in v else int(v) for k, v in r.items()} for r in csv.DictReader(fh)
        ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--filters", default="kalman,hinf,mcckf,last,adaptive")
    ap.add_argument("--scheduler", default="credit2", choices=["credit2", "credit"])
    ap.add_argument("--base", type=int, default=35)
    ap.add_argument(
        "--high", type=int, help="%% during the steps (default: --base x the clients' ratio)"
    )
    ap.add_argument(
        "--lead",
        type=float,
        default=60.0,
        help="seconds between creating the guest and the schedule's start (daemon start-up)",
    )
    ap.add_argument("--out", default=str(REPO / "docs" / "realxen"))
    ap.add_argument(
        "--replot",
        action="store_true",
        help="no Xen: rebuild the summary and plot from OUT/wl1-FILTER.csv of earlier runs",
    )
    a = ap.parse_args(argv)
    if a.high is None:
        a.high = round(a.base * (WL1.base_clients + WL1.step_clients) / WL1.base_clients)
    out = Path(a.out)
    start = time.monotonic()
    if a.replot:
        results = {f: read_rows(out / f"wl1-{f}.csv") for f in a.filters.split(",")}
    else:
        reason = rx.preflight()
        if reason:
            print(f"cannot run: {reason}", file=sys.stderr)
            return 2
        out.mkdir(parents=True, exist_ok=True)
        results = {}
        with rx.boot(a.scheduler) as h:
            for filt in a.filters.split(","):
                t = time.monotonic()
                results[filt] = rows = run_one(h, filt, a.base, a.high, a.lead)
                with open(out / f"wl1-{filt}.csv", "w", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=list(rows[0]))
                    w.writeheader()
                    w.writerows(rows)
                print(f"{filt}: {len(rows)} intervals, {time.monotonic() - t:.0f} s", flush=True)
    demand = measured_high(results, a.high)
    print(f"the guest's demand in the high phases, measured: {demand:.1f} % (nominal {a.high})")
    summary = []
    for filt, rows in results.items():
        su, sc = sum(r["usage"] for r in rows), sum(r["cap"] for r in rows)
        summary.append(
            {
                "filter": filt,
                "intervals": len(rows),
                "mean_usage": round(su / len(rows), 2),
                "mean_cap": round(sc / len(rows), 2),
                "slack": round(1 - su / sc, 3),
                "seconds_at_cap": sum(r["seconds_at_cap"] for r in rows),
                "seconds": sum(r["seconds"] for r in rows),
                "step_lag_intervals": " ".join(str(n) for n in step_lags(rows, a.high)),
                "demand_high_measured": round(demand, 2),
                "cap_lag_intervals": " ".join(str(n) for n in step_lags(rows, demand, "cap")),
            }
        )
    with open(out / "wl1-summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    for s in summary:
        print(s)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(len(results), 1, figsize=(8, 2.4 * len(results)), sharex=True)
        axes_list = list(axes) if len(results) > 1 else [axes]
        for ax, (filt, rows) in zip(axes_list, results.items(), strict=False):
            t = [r["t_s"] for r in rows]
            ax.plot(t, [r["demand_nominal"] for r in rows], "k:", label="nominal demand")
            ax.plot(t, [r["usage"] for r in rows], label="usage (xentop)")
            ax.step(t, [r["cap"] for r in rows], where="post", label="cap (xl)")
            ax.set_title(filt)
            ax.set_ylabel("% of a pCPU")
            ax.set_ylim(0, 105)
        axes_list = list(axes) if len(results) > 1 else [axes]
        axes_list[0].legend(loc="upper right", fontsize=7)
        axes_list[-1].set_xlabel("s")
        fig.tight_layout()
        fig.savefig(out / "wl1.png", dpi=90)
    except ImportError:
        print("matplotlib not installed: no plot", file=sys.stderr)
    print(f"total {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
