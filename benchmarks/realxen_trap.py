"""Issue 14's trap on a real Xen 4.17 host (QEMU TCG): three guests pinned under low caps.

    .venv/bin/python benchmarks/realxen_trap.py [--guards off,probe] [--scheduler credit2]
        [--start-cap 20] [--intervals 30] [--host-load 0] [--out docs/realxen]

Three guests of one vCPU ask for 60, 30 and 80 % (realxen/guest-init.sh: work-conserving
duty). Each starts under a cap of `--start-cap` set by hand (0: uncapped), so each is
pinned when viresad takes over, as after a demand step or an operator's low cap. Then
viresad runs in Dom0 with config/host.yaml (the default controller) and `guard:` set to
each of `--guards` in turn, the guests created afresh for each. `--host-load N` runs N busy
loops on this machine, outside QEMU, for the whole run: a busy host, where a pinned guest
reads less of its cap (the trap needs usage / cap < c = 0.8 to hold for good).

Measured per guest, from the first interval in which viresad changed a cap: the intervals
until the cap in force is >= 0.9 x the demand (issue 14's goal: within 14) and the share of
the later intervals it stayed there, the final cap, and the pinned ratio (median usage / cap
of the 1-s samples while the cap was below 0.9 x the demand).
Written: OUT/trap-SCHED-loadN.csv (per guard, guest and 5-s interval: demand, usage, cap),
OUT/trap-SCHED-loadN-summary.csv, OUT/trap-SCHED-loadN.png.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from realxen import host as rx  # noqa: E402

INTERVAL = 5  # seconds, the daemon's interval
DEMANDS = {"g60": 60, "g30": 30, "g80": 80}
GOAL_SHARE = 0.9  # issue 14: cap >= 0.9 x demand
GOAL_INTERVALS = 14


def config(guard: str) -> str:
    return rx.host_config(guard=guard, on_exit="uncap")


def run_one(h: rx.Host, guard: str, start_cap: int, intervals: int) -> list[dict]:
    h.create_guests({name: {"duty_pct": pct} for name, pct in DEMANDS.items()})
    if start_cap:
        for name in DEMANDS:
            h.set_cap(name, start_cap)
    h.start_recorder(f"trap-{guard}")
    h.start_daemon(config(guard), tag=f"viresad-{guard}")
    start = h.now()
    # the daemon's first cap write: importing numpy under TCG takes tens of seconds
    t_control = None
    while t_control is None and h.now() < start + 240:
        h.sleep(INTERVAL)
        for r in h.recording(f"trap-{guard}"):
            caps = r.get("caps", {})
            if any(caps.get(n, start_cap) not in (start_cap, None) for n in DEMANDS):
                t_control = r["t"]
                break
    if t_control is None:
        log = h.daemon_log(f"viresad-{guard}")
        raise SystemExit(f"guard {guard}: viresad changed no cap in 240 s\n{log}")
    h.sleep_until(t_control + intervals * INTERVAL + 1)
    h.stop_daemon(tag=f"viresad-{guard}")
    rows = h.stop_recorder(f"trap-{guard}")
    for name in DEMANDS:
        h.destroy(name)
    out = []
    for k in range(intervals):
        w = [r for r in rows if t_control + k * INTERVAL <= r["t"] < t_control + (k + 1) * INTERVAL]
        for name, demand in DEMANDS.items():
            samples = [(r["cpu"][name], r["caps"].get(name) or 100) for r in w if name in r["cpu"]]
            if not samples:
                continue
            out.append(
                {
                    "guard": guard,
                    "guest": name,
                    "interval": k,
                    "demand_pct": demand,
                    "usage_pct": round(sum(u for u, _ in samples) / len(samples), 2),
                    "cap_pct": samples[-1][1],
                    "pinned_ratio_1s": round(statistics.median(u / c for u, c in samples), 3)
                    if samples[-1][1] < GOAL_SHARE * demand
                    else "",
                }
            )
    return out


def summarise(rows: list[dict]) -> list[dict]:
    summary = []
    for guard in dict.fromkeys(r["guard"] for r in rows):
        for name, demand in DEMANDS.items():
            mine = [r for r in rows if r["guard"] == guard and r["guest"] == name]
            ok = [r["cap_pct"] >= GOAL_SHARE * demand for r in mine]
            reach = ok.index(True) if True in ok else -1
            ratios = [r["pinned_ratio_1s"] for r in mine if r["pinned_ratio_1s"] != ""]
            summary.append(
                {
                    "guard": guard,
                    "guest": name,
                    "demand_pct": demand,
                    "intervals_to_goal": reach,
                    "met": 0 <= reach <= GOAL_INTERVALS,
                    "held_after": round(sum(ok[reach:]) / len(ok[reach:]), 3) if reach >= 0 else 0,
                    "final_cap_pct": mine[-1]["cap_pct"] if mine else "",
                    "final_usage_pct": mine[-1]["usage_pct"] if mine else "",
                    "pinned_ratio_median": round(statistics.median(ratios), 3) if ratios else "",
                }
            )
    return summary


def plot(rows: list[dict], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot", file=sys.stderr)
        return
    guards = list(dict.fromkeys(r["guard"] for r in rows))
    fig, axes = plt.subplots(len(guards), 1, figsize=(8, 2.6 * len(guards)), sharex=True)
    axes = list(axes) if len(guards) > 1 else [axes]
    for ax, guard in zip(axes, guards, strict=True):
        for name, demand in DEMANDS.items():
            mine = [r for r in rows if r["guard"] == guard and r["guest"] == name]
            k = [r["interval"] for r in mine]
            (line,) = ax.step(k, [r["cap_pct"] for r in mine], where="post", label=f"{name} cap")
            ax.plot(k, [r["usage_pct"] for r in mine], ":", color=line.get_color())
            ax.axhline(GOAL_SHARE * demand, color=line.get_color(), lw=0.5)
        ax.axvline(GOAL_INTERVALS, color="k", lw=0.5)
        ax.set_title(f"guard: {guard} (caps solid, usage dotted, 0.9 x demand thin)")
        ax.set_ylabel("% of a pCPU")
        ax.set_ylim(0, 105)
    axes[0].legend(loc="lower right", fontsize=7)
    axes[-1].set_xlabel("interval (5 s) since viresad's first cap")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--guards", default="off,probe")
    ap.add_argument("--scheduler", default="credit2", choices=["credit2", "credit"])
    ap.add_argument("--start-cap", type=int, default=20, help="cap set by hand first (0: none)")
    ap.add_argument("--intervals", type=int, default=30)
    ap.add_argument("--host-load", type=int, default=0, help="busy loops on this machine")
    ap.add_argument("--out", default=str(REPO / "docs" / "realxen"))
    a = ap.parse_args(argv)
    reason = rx.preflight()
    if reason:
        print(f"cannot run: {reason}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"trap-{a.scheduler}-load{a.host_load}"
    hogs = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(a.host_load)
    ]
    rows: list[dict] = []
    start = time.monotonic()
    try:
        with rx.boot(a.scheduler) as h:
            for guard in a.guards.split(","):
                t = time.monotonic()
                rows += run_one(h, guard, a.start_cap, a.intervals)
                print(f"guard {guard}: {time.monotonic() - t:.0f} s", flush=True)
    finally:
        for p in hogs:
            p.kill()
            p.wait(timeout=10)
    with open(f"{stem}.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    summary = summarise(rows)
    with open(f"{stem}-summary.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    for s in summary:
        print(s)
    plot(rows, Path(f"{stem}.png"))
    print(f"total {time.monotonic() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
