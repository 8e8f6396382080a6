"""testbed_point.py's per-seed rows, summarised per setting: allocation, and allocation / usage.

    python benchmarks/testbed_points_summary.py docs/testbed/points/wl1-2026-12-25.txt \\
        docs/testbed/points/wl1-2026-12-25-seeds4-6.txt

Reads the per-seed rows of saved testbed_point.py output (the table of results.format_table,
and the older script's `seed web-alloc db-alloc web-use db-use mRT SLO` rows) and prints, per
setting, for each file's seeds and then for all of them: web and db allocation (mean ±
population std), the db tier's usage range, allocation / usage per tier (each run's own
ratio, averaged over its seeds: it takes out the run-to-run spread of the usage, which moves
every allocation with it) and SLO obedience (mean ± population std). No testbed run is made.
"""

from __future__ import annotations

import argparse
import re
import statistics
from dataclasses import dataclass
from pathlib import Path

SETTING = re.compile(r"^(\S+): \w+ \{")  # testbed_point.py's first line of a setting
# results.format_table's row of one seed: name seed N, CR, web use/alloc, db use/alloc, mRT, SLO
TABLE_ROW = re.compile(
    r"^(\S+) seed (\d+)\s+\d+\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+[\d.]+\s+([\d.]+)\s"
)
# the older script's row: seed, web alloc, db alloc, web use, db use, mRT, SLO
OLD_ROW = re.compile(r"^\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+[\d.]+\s+([\d.]+)$")


@dataclass(frozen=True)
class Run:
    setting: str
    seed: int
    web_use_pct: float
    web_alloc_pct: float
    db_use_pct: float
    db_alloc_pct: float
    slo_obedience: float


def read_runs(path: Path) -> list[Run]:
    runs, setting = [], None
    for line in path.read_text(encoding="utf-8").splitlines():
        if m := SETTING.match(line):
            setting = m.group(1)
        elif m := TABLE_ROW.match(line):
            name, seed, wu, wa, du, da, slo = m.groups()
            runs.append(Run(name, int(seed), *map(float, (wu, wa, du, da, slo))))
        elif setting and (m := OLD_ROW.match(line)):
            seed, wa, da, wu, du, slo = m.groups()
            runs.append(Run(setting, int(seed), *map(float, (wu, wa, du, da, slo))))
    return runs


def summary(runs: list[Run]) -> str:
    def spread(values: list[float]) -> str:
        return f"{statistics.fmean(values):.1f} ± {statistics.pstdev(values):.1f}"

    web_ratio = statistics.fmean(r.web_alloc_pct / r.web_use_pct for r in runs)
    db_ratio = statistics.fmean(r.db_alloc_pct / r.db_use_pct for r in runs)
    slo = [r.slo_obedience for r in runs]
    db_use = [r.db_use_pct for r in runs]
    return (
        f"web alloc {spread([r.web_alloc_pct for r in runs])}  "
        f"db alloc {spread([r.db_alloc_pct for r in runs])}  "
        f"db use {min(db_use):.1f}-{max(db_use):.1f}  "
        f"alloc/use web {web_ratio:.3f} db {db_ratio:.3f}  "
        f"SLO {statistics.fmean(slo):.2f} ± {statistics.pstdev(slo):.2f}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("points", nargs="+", type=Path, help="saved testbed_point.py output")
    args = ap.parse_args(argv)
    per_file = {path: read_runs(path) for path in args.points}
    settings = dict.fromkeys(r.setting for runs in per_file.values() for r in runs)
    for setting in settings:
        print(setting)
        groups = {
            path.name: [r for r in runs if r.setting == setting] for path, runs in per_file.items()
        }
        groups = {name: runs for name, runs in groups.items() if runs}
        if len(groups) > 1:
            groups["all"] = [r for runs in groups.values() for r in runs]
        for name, runs in groups.items():
            seeds = ",".join(str(r.seed) for r in sorted(runs, key=lambda r: r.seed))
            print(f"  seeds {seeds:<11} {summary(runs)}  ({name})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
