"""The testbed campaign (issue 15): the paper's tables on real caps, with seeds, unattended.

    sudo .venv/bin/python -m viresad.lab.testbed.campaign [--out docs/testbed/campaign]
        [--seeds 3] [--mimo-seeds 2] [--wait-quiet-s 60] [--cpu-shares N]
        [--dry-run] [--report] [--max-runs N] [--duration-s 250]

The plan (`plan`): WL1 and WL2; SISO: kalman, hinf and mcckf with the printed and with the
code equations (viresad.lab.reproduction.EQUATIONS: kalman's printed only, its code form
differing only by the fixed process noise), last, adaptive and static, `--seeds` seeds each;
MIMO (web and db as one group): kalman, hinf and mcckf with the code equations,
`--mimo-seeds` seeds (mcckf has no MIMO code form, params.NO_MIMO_CODE_FORM: printed).
Runs go seed by seed, so an interrupted campaign has every controller at the seeds it
finished; within a seed the controllers start from a different one each seed (`rotated`).

Each run is `run.run_testbed` for `--duration-s` (the paper's 250 s; shorter only for a
smoke test) and writes OUT/WL-MODE/CONTROLLER-EQUATIONS-seedN.{csv,json,png} through
viresad.lab.results.write_outputs; the JSON's summary then gets a `run` record (the plan
entry, duration, set-up and tear-down times, failed requests, the quiet check, the commit,
the calibration constants). A run whose JSON has that record for the same duration is done:
a second invocation skips it (resume after an interruption; SIGTERM or Ctrl-C stops the
runner with one line and exit status 143 or 130). Before each run the machine is
checked (viresad.lab.testbed.quiet), for up to `--wait-quiet-s`; a run started on a busy
machine logs the warnings and keeps them in its JSON.

The clients are the paper's times the knee of the machine the runs are made on over the
paper's 1,350 (viresad.lab.testbed.calibration): at its start the runner probes the
machine's speed and tries the calibrations under `--calibrations`, those made at that speed
first, newest first: it takes the first whose knee a confirmation point at the knee holds
(`choose_calibration`; or `--calibration DIR`), else sweeps one first. Each run is probed
before it starts; a probe off the calibration's is warned about; both go to the run's
record, and the confirmation to the calibration's machine.json. A calibration
whose sweep was made on a busy machine or with raised cpu.shares is warned about at the
start and noted in every run's record.

`--report` aggregates what exists into OUT/report.md: the paper's layout
(viresad.lab.reproduction.markdown_tables: SISO and MIMO, per tier usage and allocation,
CR, avg mRT, SLO obedience request-weighted and per window, mean ± std over the seeds, the
paper's row under each of its filters), then per table the differences that exceed the seed
spread (`beyond_spread`: the two controllers' seed ranges do not overlap), and the runs
made on a busy machine. Fig. 13-style bars per workload: OUT/fig13-WL.png.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import TypeVar

import numpy as np

from viresad.lab.reproduction import EQUATIONS, WORKLOADS_RUN, Cell, markdown_tables, paper_params
from viresad.lab.results import Summary, plot_summary, write_outputs
from viresad.params import FilterParams

from . import calibration, quiet
from .run import PAPER_KNEE_CLIENTS

T = TypeVar("T")

# (controller, equations) of the SISO table; kalman, last, adaptive, static: printed only
SISO_CELLS = (
    ("kalman", "printed"),
    ("hinf", "printed"),
    ("hinf", "code"),
    ("mcckf", "printed"),
    ("mcckf", "code"),
    ("last", "printed"),
    ("adaptive", "printed"),
    ("static", "printed"),
)
MIMO_CONTROLLERS = ("kalman", "hinf", "mcckf")
MIMO_EQUATIONS = "code"
DEFAULT_DURATION_S = 250.0  # the paper's experiment
# Per run besides the workload: quiet check ~3 s, set-up 2-4.3 s (the database reused),
# tear-down ~1-2 s, the outputs ~2 s (docs/testbed/README.md, "Campaign").
RUN_OVERHEAD_S = 15.0
MAX_CONFIRMS = 2  # calibrations confirmed at the start before a new sweep
SPREAD_METRICS = (
    ("CR", lambda s: s.completed_requests),
    ("web alloc %", lambda s: s.allocation_pct["web"]),
    ("db alloc %", lambda s: s.allocation_pct["db"]),
    ("avg mRT s", lambda s: s.mean_mrt_s),
    ("SLO obedience", lambda s: s.slo_obedience),
    ("SLO windows", lambda s: s.slo_windows),
)


@dataclass(frozen=True)
class Run:
    mode: str  # siso | mimo
    workload: str
    equations: str
    controller: str
    seed: int

    @property
    def cell(self) -> Cell:
        return Cell(self.mode, self.workload, self.equations, self.controller)

    @property
    def folder(self) -> str:
        return f"{self.workload}-{self.mode}"

    @property
    def stem(self) -> str:
        return f"{self.controller}-{self.equations}-seed{self.seed}"

    def json_path(self, out: Path) -> Path:
        return out / self.folder / f"{self.stem}.json"

    def params(self) -> FilterParams:
        return paper_params(**EQUATIONS[self.equations])

    def label(self) -> str:
        return (
            f"{self.workload} {self.mode} {self.controller}"
            f"{'' if self.equations == 'printed' else ' (code)'} seed {self.seed}"
        )


def mimo_equations(controller: str) -> str:
    """The code equations, or printed where a group cannot run them (mcckf)."""
    p = replace(paper_params(**EQUATIONS[MIMO_EQUATIONS]), filter=controller)
    return "printed" if p.problems(grouped=True) else MIMO_EQUATIONS


def rotated(items: Sequence[T], seed: int) -> list[T]:
    """`items` from a different start in each seed (by a third of the list): a machine that
    drifts during a block then favours no controller in every seed."""
    shift = (seed - 1) * max(1, len(items) // 3) % len(items)
    return [*items[shift:], *items[:shift]]


def plan(seeds: int = 3, mimo_seeds: int = 2) -> list[Run]:
    """Every run of the campaign, seed by seed (module docstring)."""
    runs = []
    for seed in range(1, max(seeds, mimo_seeds) + 1):
        for wl in WORKLOADS_RUN:
            if seed <= seeds:
                cells = rotated(SISO_CELLS, seed)
                runs += [Run("siso", wl, eq, ctl, seed) for ctl, eq in cells]
            if seed <= mimo_seeds:
                runs += [
                    Run("mimo", wl, mimo_equations(ctl), ctl, seed)
                    for ctl in rotated(MIMO_CONTROLLERS, seed)
                ]
    return runs


def calibration_warning(folder: Path) -> str | None:
    """Why the calibration's knee may not hold: its sweep (knee.csv) missing, or made on a
    busy machine or with raised cpu.shares; None when every point was quiet."""
    path = folder / "knee.csv"
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            points = list(csv.DictReader(fh))
    except OSError:
        return f"no calibration sweep at {path}: run benchmarks/testbed_knee.py first"
    busy = sum(1 for p in points if p.get("quiet") != "True")
    shares = sorted({p.get("cpu_shares") or "" for p in points} - {""})
    if not busy and not shares:
        return None
    return (
        f"the knee comes from a sweep ({path}) with {busy} of {len(points)} points on a busy "
        "machine"
        + (f", cpu.shares {', '.join(shares)}" if shares else "")
        + ": re-run benchmarks/testbed_knee.py on the quiet machine"
    )


def choose_calibration(
    given: str | None,
    root: Path,
    speed: calibration.Speed,
    say: Callable[[str], None],
    confirm: bool = True,
) -> calibration.Calibration:
    """The calibration the campaign's runs are made at.

    `given` (a folder) is used whatever its confirmation point says (a warning when it does
    not hold). Else root's calibrations are tried in turn, those made at this machine's
    probe first, newest first: the first whose knee a confirmation point holds, of at most
    MAX_CONFIRMS (~100 s each). Else a new one, swept now into root/DATE-TIME (~15 min).
    Without `confirm` (smoke tests) the newest made at this probe is taken unconfirmed.
    Each confirmation joins its calibration's machine.json.
    """
    if given:
        cal = calibration.read(Path(given))
        if cal.speed is not None and not speed.matches(cal.speed):
            say(
                f"warning: this machine ({speed.text()}) is not the calibration's "
                f"({cal.speed.text()}, {cal.folder})"
            )
        if confirm:
            check = calibration.confirm(cal, say=say)
            say(f"  {check.text()}")
            if not check.holds:
                say(f"warning: the knee of {cal.folder} does not hold on this machine")
            cal = calibration.confirmed(cal, check)
        return cal
    tried: list[calibration.Calibration] = []
    if not confirm:
        found = calibration.find(root, speed)
        if found is not None:
            return found
    else:
        tried = calibration.candidates(root, speed)[:MAX_CONFIRMS]
    for cal in tried:
        check = calibration.confirm(cal, say=say)
        say(f"  {check.text()}")
        cal = calibration.confirmed(cal, check)
        if check.holds:
            return cal
    folder = root / time.strftime("%Y-%m-%d-%H%M")
    why = "none holds" if tried else "none"
    say(
        f"calibrations under {root} for this machine ({speed.text()}): {why}; "
        f"sweeping into {folder}"
    )
    return calibration.calibrate(folder, say=say)


def run_record(path: Path) -> dict[str, object] | None:
    """The `run` record of a finished run's JSON, None if there is none (no file, an
    unreadable or interrupted one)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        record = data[0]["run"]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None
    return record if isinstance(record, dict) else None


def is_done(run: Run, out: Path, duration_s: float) -> bool:
    """Finished before at this duration (a smoke run's shorter one does not count)."""
    record = run_record(run.json_path(out))
    return record is not None and record.get("duration_s") == duration_s


def pending(runs: Iterable[Run], out: Path, duration_s: float) -> list[Run]:
    return [r for r in runs if not is_done(r, out, duration_s)]


def estimate_s(n_runs: int, duration_s: float, overhead_s: float = RUN_OVERHEAD_S) -> float:
    return n_runs * (duration_s + overhead_s)


def hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = round(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s"


def progress_line(
    k: int, total: int, run: Run, summary: Summary, elapsed_s: float, eta_s: float
) -> str:
    return (
        f"[{k}/{total}] {run.label()}: SLO {summary.slo_obedience:.2f}, "
        f"mRT {summary.mean_mrt_s:.3f} s, web {summary.usage_pct['web']:.1f}/"
        f"{summary.allocation_pct['web']:.1f} %, db {summary.usage_pct['db']:.1f}/"
        f"{summary.allocation_pct['db']:.1f} %; elapsed {hms(elapsed_s)}, ETA {hms(eta_s)}"
    )


# ------------------------------------------------------------------------ aggregation


def load_summary(path: Path) -> Summary | None:
    """A run's Summary from its JSON (the fields Summary has; None if unreadable)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))[0]
    except (OSError, ValueError, KeyError, IndexError):
        return None
    names = {f.name for f in fields(Summary)}
    return Summary(**{k: v for k, v in data.items() if k in names})


def collect(
    runs: Iterable[Run], out: Path, duration_s: float
) -> tuple[dict[Cell, list[Summary]], list[tuple[Run, dict[str, object]]]]:
    """The finished runs' summaries per table cell, and the (run, record) of each."""
    cells: dict[Cell, list[Summary]] = {}
    records = []
    for run in runs:
        if not is_done(run, out, duration_s):
            continue
        summary = load_summary(run.json_path(out))
        record = run_record(run.json_path(out))
        if summary is None or record is None:
            continue
        cells.setdefault(run.cell, []).append(summary)
        records.append((run, record))
    return cells, records


def beyond_spread(a: Sequence[float], b: Sequence[float]) -> bool:
    """The seed ranges [min, max] of a and b do not overlap (each needs two seeds)."""
    a = [x for x in a if math.isfinite(x)]
    b = [x for x in b if math.isfinite(x)]
    if len(a) < 2 or len(b) < 2:
        return False
    return min(a) > max(b) or min(b) > max(a)


def cell_name(cell: Cell) -> str:
    return cell.controller + ("" if cell.equations == "printed" else " (code)")


def spread_lines(
    cells: dict[Cell, list[Summary]],
    metrics: Sequence[tuple[str, Callable[[Summary], float]]] = SPREAD_METRICS,
) -> list[str]:
    """Per table (mode, workload) and metric: the pairs of controllers whose difference
    exceeds the seed spread, written `a > b` (a's mean larger)."""
    lines = []
    tables = dict.fromkeys((c.mode, c.workload) for c in cells)
    for mode, wl in tables:
        group = [(c, runs) for c, runs in cells.items() if (c.mode, c.workload) == (mode, wl)]
        lines += [
            f"**{mode.upper()}, {wl.upper()}**: differences beyond the seed spread "
            "(the seed ranges do not overlap)",
            "",
            "| metric | pairs | pairs within the spread | pairs with < 2 seeds |",
            "|---|---|---:|---:|",
        ]
        for name, get in metrics:
            beyond, within, unknown = [], 0, 0
            for (ca, ra), (cb, rb) in itertools.combinations(group, 2):
                va, vb = [get(s) for s in ra], [get(s) for s in rb]
                if min(sum(map(math.isfinite, va)), sum(map(math.isfinite, vb))) < 2:
                    unknown += 1
                elif beyond_spread(va, vb):
                    hi, lo = (ca, cb) if np.mean(va) > np.mean(vb) else (cb, ca)
                    beyond.append(f"{cell_name(hi)} > {cell_name(lo)}")
                else:
                    within += 1
            lines.append(f"| {name} | {', '.join(beyond) or '-'} | {within} | {unknown} |")
        lines.append("")
    return lines


def calibration_lines(records: Sequence[tuple[Run, dict[str, object]]]) -> list[str]:
    """Which calibration (the machine's knee) each run's clients came from, with the speed
    probes of its runs; runs whose probe did not match their calibration's, by name."""
    groups: dict[tuple[str, float, float, str], list[tuple[Run, dict[str, object]]]] = {}
    for run, rec in records:
        knee_clients = float(rec.get("knee_clients") or math.nan)  # type: ignore[arg-type]
        key = (
            str(rec.get("calibration") or "docs/testbed/calibration (before machine.json)"),
            knee_clients,
            # the scale the run was made at (records before it was kept: from the knee)
            float(rec.get("scale") or knee_clients / PAPER_KNEE_CLIENTS),  # type: ignore[arg-type]
            str(rec.get("machine", "?")),
        )
        groups.setdefault(key, []).append((run, rec))
    if not groups:
        return []
    lines = [
        "Calibrations (the knee of the machine each run was made on; clients = the paper's x "
        "knee / 1,350):",
        "",
        "| calibration | knee | scale | runs | db ms/request | app ms/request | machine |",
        "|---|---:|---:|---:|---|---|---|",
    ]
    moved = []
    for (folder, knee_clients, scale, where), members in groups.items():
        speeds = [rec["speed"] for _, rec in members if isinstance(rec.get("speed"), dict)]
        db = [float(sp["db_ms"]) for sp in speeds]  # type: ignore[index]
        app = [float(sp["app_ms"]) for sp in speeds]  # type: ignore[index]
        lines.append(
            f"| {folder} | {knee_clients:.0f} | {scale:.3f} | "
            f"{len(members)} | "
            f"{_span(db)} | {_span(app)} | {where} |"
        )
        moved += [run.label() for run, rec in members if rec.get("speed_matches") is False]
    lines.append("")
    if moved:
        lines += [
            f"Runs whose speed probe did not match their calibration's: {', '.join(moved)}.",
            "",
        ]
    return lines


def speed_lines(records: Sequence[tuple[Run, dict[str, object]]], out: Path) -> list[str]:
    """Per run, in the order made: the probe before it and the CPU per request the run's
    own tiers spent (mean usage x duration / completed requests), beside its SLO
    obedience: how much the machine's speed moved, and whether the results moved with it."""
    rows = []
    for run, rec in sorted(records, key=lambda rr: str(rr[1].get("started", ""))):
        s = load_summary(run.json_path(out))
        if s is None or not s.completed_requests:
            continue
        dur = float(rec.get("duration_s") or DEFAULT_DURATION_S)  # type: ignore[arg-type]
        per = {t: 10 * s.usage_pct[t] * dur / s.completed_requests for t in ("web", "db")}
        sp = rec.get("speed") if isinstance(rec.get("speed"), dict) else {}
        probe = f"{sp['db_ms']:.2f}" if sp else "-"  # type: ignore[index]
        rows.append(
            f"| {run.label()} | {str(rec.get('started', '?'))[:16]} | {probe} | "
            f"{per['db']:.2f} | {per['web']:.2f} | {s.slo_obedience:.2f} |"
        )
    if not rows:
        return []
    return [
        "The machine's speed, run by run (ms of CPU per request; the probe: "
        "viresad.lab.testbed.calibration.probe, before the run):",
        "",
        "| run | started | probe: db | run: db | run: web | SLO obedience |",
        "|---|---|---:|---:|---:|---:|",
        *rows,
        "",
    ]


def _span(values: Sequence[float]) -> str:
    return f"{min(values):.2f}-{max(values):.2f}" if values else "-"


def report(runs: Sequence[Run], out: Path, duration_s: float) -> str:
    """The campaign's report (module docstring) as Markdown; also the Fig. 13 bars."""
    cells, records = collect(runs, out, duration_s)
    busy = [(r, rec) for r, rec in records if not (rec.get("quiet") or {}).get("quiet", False)]
    seeds = sorted({r.seed for r, _ in records})
    lines = [
        "# Testbed campaign report",
        "",
        f"{len(records)} of {len(runs)} planned runs done ({duration_s:g} s each), "
        f"seeds {', '.join(map(str, seeds)) or '-'}; made by "
        "`python -m viresad.lab.testbed.campaign --report`.",
        "",
    ]
    if records:
        commits = sorted({str(rec.get("commit", "?")) for _, rec in records})
        lines += [
            f"Commits {', '.join(commits)}; the machines are in the calibrations' table; "
            f"first run {min(str(rec.get('started')) for _, rec in records)}, "
            f"last {max(str(rec.get('started')) for _, rec in records)}.",
            "",
        ]
    lines += calibration_lines(records)
    lines += [markdown_tables(cells), *spread_lines(cells)]
    lines += [f"Runs started on a busy machine: {len(busy)} of {len(records)}.", ""]
    for run, rec in busy:
        warn = "; ".join((rec.get("quiet") or {}).get("warnings", ()))  # type: ignore[union-attr]
        lines.append(f"- {run.label()}: {warn}")
    lines += ["", *speed_lines(records, out)] if busy else speed_lines(records, out)
    for wl in WORKLOADS_RUN:
        tables = {
            mode.upper(): {
                cell_name(c): s for c, s in cells.items() if (c.mode, c.workload) == (mode, wl)
            }
            for mode in ("siso", "mimo")
        }
        if any(tables.values()):
            title = f"{wl.upper()}, testbed, seeds {', '.join(map(str, seeds))}"
            plot_summary(out / f"fig13-{wl}.png", tables, title)
    return "\n".join(lines).rstrip() + "\n"


# ------------------------------------------------------------------------ running


def _commit() -> str:
    repo = Path(__file__).resolve().parents[3]
    try:
        rev = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "viresad"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def wait_quiet(wait_s: float, say: Callable[[str], None]) -> quiet.Quiet:
    """Check until quiet or `wait_s` has passed; the last check."""
    deadline = time.monotonic() + wait_s
    while True:
        q = quiet.check()
        if q.quiet or time.monotonic() >= deadline:
            return q
        say(f"  machine busy ({'; '.join(q.warnings)}); waiting")
        time.sleep(min(30.0, max(0.0, deadline - time.monotonic())))


def execute(
    run: Run,
    out: Path,
    duration_s: float,
    q: quiet.Quiet,
    cal: calibration.Calibration,
    speed: calibration.Speed | None = None,
    cpu_shares: int | None = None,
    cal_warning: str | None = None,
) -> Summary:
    """One run at the calibration's scale: the testbed, its outputs, then its `run` record
    in the JSON (last, so an interruption before it leaves the run pending). `speed`: the
    probe made before it; `cal_warning`: calibration_warning's, found once at the start."""
    from .run import RENDER_CPU_MS, run_testbed

    started = quiet.timestamp()
    t0 = time.monotonic()
    res = run_testbed(
        run.controller,
        run.workload,
        run.seed,
        run.params(),
        duration_s=duration_s,
        scale=cal.scale,
        cpu_shares=cpu_shares,
        mimo=run.mode == "mimo",
    )
    assert res.summary is not None
    folder = out / run.folder
    title = f"{run.label()}, the testbed"
    write_outputs(folder, run.stem, [res.rows], [res.summary], title=title)
    path = run.json_path(out)
    data = json.loads(path.read_text(encoding="utf-8"))
    data[0]["run"] = {
        **asdict(run),
        "duration_s": duration_s,
        "started": started,
        "wall_s": round(time.monotonic() - t0, 1),
        "setup_s": round(res.setup_s, 2),
        "teardown_s": round(res.teardown_s, 2),
        "failed_requests": res.failed_requests,
        "pinned": res.pinned,
        "cpu_shares": cpu_shares,
        "db_prepare": res.db_prepare,
        "scale": cal.scale,
        "knee_clients": cal.knee_clients,
        "calibration": cal.folder,
        "speed": asdict(speed) if speed is not None else None,
        "speed_matches": None if speed is None or cal.speed is None else speed.matches(cal.speed),
        "render_cpu_ms": RENDER_CPU_MS,
        "calibration_warning": cal_warning,
        "quiet": q.record(),
        "commit": _commit(),
        "machine": calibration.machine(),
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)
    return res.summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m viresad.lab.testbed.campaign", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--out", default="docs/testbed/campaign")
    ap.add_argument("--seeds", type=int, default=3, help="SISO seeds per controller")
    ap.add_argument("--mimo-seeds", type=int, default=2, help="MIMO seeds per controller")
    ap.add_argument(
        "--duration-s",
        type=float,
        default=DEFAULT_DURATION_S,
        help="workload seconds per run (the paper's 250; shorter for a smoke test only)",
    )
    ap.add_argument("--wait-quiet-s", type=float, default=60.0, help="wait for a quiet machine")
    ap.add_argument("--cpu-shares", type=int, default=None, help="the tier groups' cpu.shares")
    ap.add_argument("--max-runs", type=int, default=None, help="stop after N runs (smoke)")
    ap.add_argument(
        "--calibration",
        default=None,
        help="a calibration folder (knee.csv, machine.json); default: the newest under "
        "--calibrations made on a machine of this one's speed, else a new sweep there",
    )
    ap.add_argument("--calibrations", default="docs/testbed/calibration")
    ap.add_argument(
        "--no-probe", action="store_true", help="no speed probe before each run (smoke tests)"
    )
    ap.add_argument(
        "--no-confirm",
        action="store_true",
        help="take the calibration without a confirmation point at its knee (smoke tests)",
    )
    ap.add_argument("--dry-run", action="store_true", help="list the plan and its duration")
    ap.add_argument("--report", action="store_true", help="aggregate into OUT/report.md")
    args = ap.parse_args(argv)
    out = Path(args.out)
    runs = plan(args.seeds, args.mimo_seeds)
    todo = pending(runs, out, args.duration_s)
    if args.max_runs is not None:
        todo = todo[: args.max_runs]

    def say(msg: str) -> None:
        print(msg, flush=True)

    if args.dry_run:
        for run in runs:
            mark = "todo" if run in todo else "done" if is_done(run, out, args.duration_s) else ""
            say(f"{mark:>4}  {run.folder}/{run.stem}")
        say(
            f"{len(runs)} runs planned, {len(todo)} to run: about "
            f"{hms(estimate_s(len(todo), args.duration_s))} "
            f"({args.duration_s:g} s + {RUN_OVERHEAD_S:g} s each)"
        )
        return 0
    if args.report:
        text = report(runs, out, args.duration_s)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text(text, encoding="utf-8")
        say(text)
        return 0
    from .run import Interrupted, signals_raise, testbed_unavailable_reason

    reason = testbed_unavailable_reason()
    if reason:
        say(f"testbed unavailable: {reason}")
        return 2
    skipped = len(runs) - len(pending(runs, out, args.duration_s))
    finished, run = 0, None
    try:
        # SIGTERM between runs too (while waiting for quiet, probing, writing the outputs)
        with signals_raise():
            speed = None if args.no_probe else calibration.probe()
            if speed is not None:
                say(f"this machine: {speed.text()}")
            try:
                cal = choose_calibration(
                    args.calibration,
                    Path(args.calibrations),
                    speed or calibration.Speed(math.nan, math.nan),
                    say,
                    confirm=not args.no_confirm,
                )
            except (ValueError, OSError, KeyError, TypeError) as exc:
                say(f"no calibration: {exc}")
                return 2
            say(
                f"calibration {cal.folder}: knee {cal.knee_clients:.0f} clients, scale "
                f"{cal.scale:.3f}" + (f" ({cal.speed.text()})" if cal.speed else "")
            )
            warning = calibration_warning(Path(cal.folder))
            if warning:
                say(f"warning: {warning}")
            say(
                f"{len(todo)} runs to go ({skipped} done before, skipped): about "
                f"{hms(estimate_s(len(todo), args.duration_s))}"
            )
            t_start = time.monotonic()  # the ETA: runs only, not a calibration sweep
            for k, run in enumerate(todo, 1):
                q = wait_quiet(args.wait_quiet_s, say)
                if not q.quiet:
                    warnings = "; ".join(q.warnings)
                    say(f"  warning: {run.label()} starts on a busy machine: {warnings}")
                if k > 1 and not args.no_probe:  # the first run's probe is the one above
                    speed = calibration.probe()
                if speed is not None and cal.speed is not None and not speed.matches(cal.speed):
                    say(
                        f"  warning: {run.label()}: this machine's speed moved ({speed.text()}; "
                        f"the calibration's {cal.speed.text()})"
                    )
                summary = execute(
                    run, out, args.duration_s, q, cal, speed, args.cpu_shares, warning
                )
                finished = k
                elapsed = time.monotonic() - t_start
                eta = elapsed / k * (len(todo) - k)
                say(progress_line(k, len(todo), run, summary, elapsed, eta))
    except (Interrupted, KeyboardInterrupt) as exc:
        # run_testbed has stopped and removed everything; a run's JSON record is written
        # last, so an interrupted run stays pending and the next invocation redoes it
        where = f"during {run.label()}" if run is not None else "at the start"
        say(
            f"interrupted ({exc or 'Ctrl-C'}) {where}: {finished} of {len(todo)} runs "
            "finished; the same command resumes"
        )
        return 143 if isinstance(exc, Interrupted) else 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
