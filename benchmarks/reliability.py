"""Reliability figures: faults injected, crashes, forbidden writes, recoveries, rejections.

    python benchmarks/reliability.py [--domains 1000] [--intervals 2000] [--skip-xen]

1. A soak of the control loop on the fake backend (tests/support/soak.py): `--domains`
   domains with churn (add, remove, reboot, migrate), odd names and injected faults for
   `--intervals` control intervals, every cap write checked; RSS sampled through the run.
2. Every xl/xentop fault of tests/support/xen_faults.py under the real daemon on the mock tools.
3. The invalid configurations and the malformed traces of tests/support/bad_inputs.py (the
   unit tests' cases), each run through the CLI.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"
sys.path.insert(0, str(TESTS))

from support.bad_inputs import BAD_TRACES, INVALID  # noqa: E402
from support.soak import run_soak  # noqa: E402
from support.xen_faults import INTERVAL_S, run_faults  # noqa: E402

from viresad.cli import main as cli  # noqa: E402


def rejected(cases, argv_for) -> tuple[int, int]:
    ok = 0
    with tempfile.TemporaryDirectory() as tmp:
        for i, (text, _) in enumerate(cases):
            path = Path(tmp) / f"case{i}"
            path.write_text(text)
            with contextlib.redirect_stderr(io.StringIO()) as err:
                code = cli(argv_for(path))
            ok += code == 2 and str(path) in err.getvalue()
    return ok, len(cases)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--domains", type=int, default=1000)
    ap.add_argument("--intervals", type=int, default=2000)
    ap.add_argument("--skip-xen", action="store_true")
    args = ap.parse_args()
    logging.getLogger("viresad").setLevel(logging.CRITICAL)  # the figures, not the log

    t0 = time.monotonic()
    soak = run_soak(args.domains, args.intervals, seed=7, fault_every=5)
    took = time.monotonic() - t0
    rss = soak.rss_mb
    warm = rss[len(rss) // 4] if rss else 0.0
    print(
        f"soak (fake backend): {soak.intervals} intervals, {soak.domain_intervals:,} "
        f"domain-intervals, {args.domains} domains at start, {took:.0f} s"
    )
    print(f"  churn: {dict(soak.churn)}")
    print(f"  faults injected by kind: {dict(soak.faults)}")
    print(
        f"  cap writes checked: {soak.writes_checked:,}; forbidden or out-of-bounds: "
        f"{len(soak.violations)}; crashes: {soak.crashes}"
    )
    print(
        f"  recoveries within one interval: {soak.recoveries_within_one_interval}/{soak.recoveries}"
    )
    print(
        f"  RSS MB after 1/4 of the run: {warm:.1f}, at the end: {rss[-1]:.1f}, max {max(rss):.1f}"
    )

    if not args.skip_xen:
        with tempfile.TemporaryDirectory() as tmp:
            run = run_faults(Path(tmp))
        kinds = Counter(c.label.split(":")[0] for c in run.cases)
        print(f"xen faults (real daemon, mock xl/xentop): {len(run.cases)} cases {dict(kinds)}")
        print(
            f"  daemon alive after every fault: {all(c.alive for c in run.cases)}; "
            f"exit code {run.exit_code}"
        )
        # Recovery: from the fault clearing to the right cap in force again. The interval in
        # progress may be partial, the next complete one (2 s) must be normal; xentop faults
        # add its respawn and the dropped first frame (1 s each).
        bound = 2 * INTERVAL_S + 3
        within = [c for c in run.cases if c.recovered and c.recovery_s <= bound]
        print(
            f"  recovered by the first complete interval after the fault cleared: "
            f"{len(within)}/{len(run.cases)}"
        )
        slowest = sorted(run.cases, key=lambda c: -(c.recovery_s or 1e9))[:4]
        print(
            "  slowest recoveries (interval 2 s): "
            + "; ".join(f"{c.label} {c.recovery_s:.1f} s" for c in slowest)
        )
        print(f"  cap calls checked: forbidden or out-of-bounds: {len(run.violations)}")

    ok, n = rejected(INVALID, lambda p: ["--config", str(p), "--check"])
    print(f"invalid configs rejected with exit 2 naming the file: {ok}/{n}")
    ok, n = rejected(BAD_TRACES, lambda p: ["replay", str(p)])
    print(f"malformed traces rejected with exit 2 naming the file: {ok}/{n}")


if __name__ == "__main__":
    main()
