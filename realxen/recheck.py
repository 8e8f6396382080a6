"""Re-run the real-Xen suite's cap checks on kept runs, as recorded and with the caps moved.

    python -m realxen.recheck [--shift 7,10] RUN_DIR...

RUN_DIR is a run folder of the suite (`${VIRESAD_REALXEN_CACHE}/runs/SCHED-PID`). With a
`result.repr` (VIRESAD_REALXEN_KEEP=1) every check that reads caps runs on the scenario as
the suite saw it. Without one, the convergence check runs on `share/rec.jsonl` alone, its
snapshot taken at mid's last xentop row (the suite destroys mid just after it) and no
learned r. A check that passes as recorded and fails with the caps moved by +-K points tells
a served cap from one K points off: the way to judge a change to the checks' tolerance
against every run on record (no QEMU needed).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load_suite():
    sys.path[:0] = [str(HERE.parent / "tests"), str(HERE.parent)]
    spec = importlib.util.spec_from_file_location(
        "real_xen_suite", HERE.parent / "tests" / "system" / "test_real_xen.py"
    )
    suite = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(suite)  # skips (raises) when QEMU is absent: not needed here
    return suite


def scenario_of(run: Path) -> dict | None:
    kept = run / "result.repr"
    if kept.exists():
        # the suite's own repr of its scenario (inf and nan are its only non-literals)
        scenario = eval(kept.read_text(), {"inf": float("inf"), "nan": float("nan")})
        scenario.setdefault("ratios", [])
        return scenario
    rec = run / "share" / "rec.jsonl"
    if not rec.exists():
        return None
    rows = [json.loads(line) for line in rec.read_text().splitlines() if line.strip()]
    mid = [r["t"] for r in rows if "mid" in r["cpu"]]
    if not mid or not any("caps" in r for r in rows):
        return None
    return {"rows": rows, "snap_a_t": max(mid), "ratios": []}


def moved(scenario: dict, points: int, name: str) -> dict:
    scenario = copy.deepcopy(scenario)
    for row in scenario["rows"]:
        if row.get("caps", {}).get(name):  # an uncapped 0 stays uncapped
            row["caps"][name] += points
    return scenario


def passes(check, scenario: dict) -> bool:
    try:
        check(scenario)
    except AssertionError:
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--shift", default="7,10", help="cap moves to try, points (comma-separated)")
    args = ap.parse_args(argv)
    shifts = [int(s) for k in args.shift.split(",") for s in (k, f"-{k}")]
    suite = load_suite()
    full = {  # each check, and the guests whose caps it reads
        suite.test_steady_guests_converge_to_usage_over_c: ("steady", "mid"),
        suite.test_step_up_raises_cap_within_a_few_intervals: ("late",),
        suite.test_guest_created_mid_run_is_controlled: ("late",),
    }
    recorded = failed = 0
    distances: list[float] = []
    caught: dict[tuple[str, int], list[int]] = {}
    for run in args.runs:
        scenario = scenario_of(run)
        if scenario is None:
            continue
        checks = list(full) if "late_step_t" in scenario else list(full)[:1]
        verdicts = {c.__name__: passes(c, scenario) for c in checks}
        recorded += 1
        converged = suite.converged_caps(scenario)
        distances += [suite.cap_distance(cap, u, ds) for _, cap, u, ds, _ in converged]
        failed += not all(verdicts.values())
        print(run.name, " ".join(f"{n}={'pass' if ok else 'FAIL'}" for n, ok in verdicts.items()))
        for check in checks:
            for points in shifts:
                for name in full[check]:
                    tally = caught.setdefault((check.__name__, points), [0, 0])
                    tally[0] += not passes(check, moved(scenario, points, name))
                    tally[1] += 1
    print(f"\n{recorded} runs, {failed} failing as recorded")
    if distances:
        distances.sort()
        at = {q: distances[min(len(distances) - 1, int(q * len(distances)))] for q in (0.5, 0.9)}
        print(
            f"convergence check, held cap's distance to usage / d over {len(distances)} "
            f"guest-runs: median {at[0.5]:.1f}, 90 % {at[0.9]:.1f}, max {distances[-1]:.1f} "
            f"points (tolerance {suite.TOL:g})"
        )
    for (name, points), (n_caught, n) in sorted(caught.items()):
        print(f"{name} caps {points:+d}: caught {n_caught} of {n}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
