"""Filter-bank throughput vs a per-domain pure-Python loop, and `viresad replay` wall time.

    python benchmarks/bench_bank.py [--shared ../shared]

Targets (issue: controllers): the bank >= 20x the loop at 10,000 domains; one PlanetLab day
(~1,000 domains x 288 intervals) replayed in < 3 s on a 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from viresad.filters.bank import SisoBank
from viresad.filters.reference import ScalarFilter
from viresad.params import FILTERS, FilterParams


def domain_params(n: int, kind: str) -> list[FilterParams]:
    """All domains on one filter, or `mixed`: kalman, hinf, mcckf in turn (masked path)."""
    kinds = FILTERS[:3] if kind == "mixed" else (kind,)
    return [FilterParams(filter=kinds[i % len(kinds)]) for i in range(n)]


def bench_bank(kind: str, n: int, steps: int, usage: np.ndarray) -> float:
    bank = SisoBank()
    slots = np.array([bank.add(p) for p in domain_params(n, kind)])
    t0 = time.perf_counter()
    for k in range(steps):
        bank.step(slots, usage[k])
    return n * steps / (time.perf_counter() - t0)


def bench_guard(
    kind: str, guard: str, n: int, steps: int, usage: np.ndarray, warm_up: int = 0
) -> float:
    """ms per bank step with the caps in force and the 1-s spread known (the daemon's call):
    caps at usage / 0.8 of the interval before, so flat domains sit in the guard's zone.
    The first `warm_up` intervals (windows filling) are stepped but not timed."""
    bank = SisoBank()
    slots = np.array([bank.add(replace(p, guard=guard)) for p in domain_params(n, kind)])
    std = np.where(np.arange(n) % 2 == 0, 0.0, 5.0)  # half flat (probed), half noisy
    cap = np.full(n, 50.0)
    for k in range(warm_up + steps):
        if k == warm_up:
            t0 = time.perf_counter()
        step = bank.step(slots, usage[k % len(usage)], cap, usage_std=std)
        cap = np.round(step.allocation)
    return 1000.0 * (time.perf_counter() - t0) / steps


def bench_loop(kind: str, n: int, steps: int, usage: np.ndarray) -> float:
    filters = [ScalarFilter(p) for p in domain_params(n, kind)]
    rows = usage.tolist()
    t0 = time.perf_counter()
    for k in range(steps):
        row = rows[k]
        for i, f in enumerate(filters):
            f.step(row[i])
    return n * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shared", default=os.environ.get("VIRESAD_SHARED", "../shared"))
    args = ap.parse_args()
    rng = np.random.default_rng(1)
    print(f"{'filter':>7} {'domains':>8} {'bank steps/s':>14} {'loop steps/s':>14} {'speed-up':>9}")
    for kind in ("kalman", "hinf", "mcckf", "adaptive", "mixed"):
        for n, steps in ((1, 2000), (100, 500), (10_000, 50)):
            usage = np.clip(40 + 15 * rng.standard_normal((steps, n)), 0, 200)
            bank = bench_bank(kind, n, steps, usage)
            loop = bench_loop(kind, n, steps, usage)
            print(f"{kind:>7} {n:>8} {bank:>14,.0f} {loop:>14,.0f} {bank / loop:>8.1f}x")

    # the saturation guard's cost (issue 14): one step of 10,000 domains, guard off vs probe
    n, steps = 10_000, 50
    usage = np.clip(40 + 15 * rng.standard_normal((steps, n)), 0, 200)
    step_ms = {}
    for kind in ("kalman", "mcckf", "adaptive"):
        off = min(bench_guard(kind, "off", n, steps, usage) for _ in range(3))
        on = min(bench_guard(kind, "probe", n, steps, usage) for _ in range(3))
        step_ms[kind] = (off, on)
        print(
            f"guard: {kind:>8} {n} domains, caps known: bank step {off:.2f} ms guard off, "
            f"{on:.2f} ms guard probe ({on / off:.2f}x; best of 3)"
        )
    (k_off, k_on), (a_off, a_on) = step_ms["kalman"], step_ms["adaptive"]
    print(
        f"cost, first {steps} intervals: adaptive / kalman bank step at {n} domains: "
        f"{a_off / k_off:.1f}x guard off, {a_on / k_on:.1f}x guard probe"
    )
    # steady state (every window full), kalman and adaptive in turn so drift hits both
    warm_up = FilterParams().error_window + 12
    best: dict[tuple[str, str], float] = {}
    for _ in range(5):
        for guard in ("off", "probe"):
            for kind in ("kalman", "adaptive"):
                ms = bench_guard(kind, guard, n, steps, usage, warm_up)
                best[kind, guard] = min(best.get((kind, guard), ms), ms)
    for guard in ("off", "probe"):
        k, a = best["kalman", guard], best["adaptive", guard]
        print(
            f"cost, steady state, guard {guard}: bank step at {n} domains kalman {k:.2f} ms, "
            f"adaptive {a:.2f} ms: {a / k:.1f}x (issue 14's goal: <= 3x; best of 5, in turn)"
        )

    day = Path(args.shared) / "data" / "planetlab" / "20110303.csv.gz"
    if not day.exists():
        print(f"replay: skipped, {day} not found (pass --shared)")
        return
    for extra in ([], ["--out", os.devnull], ["--filter", "adaptive"]):
        cmd = [sys.executable, "-m", "viresad", "replay", str(day), *extra]
        best = min(_wall(cmd) for _ in range(3))
        label = " ".join(["viresad replay", day.name, *extra])
        print(f"replay: {label}: {best:.2f} s wall (best of 3)")


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=120)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
