"""The config loader's time and memory on hostile and large files (issue 12: 1 s, 200 MB).

    python benchmarks/bench_loader.py [--fuzz 20] [--seed 0] [--work DIR] [--quiet]

Every input is checked by a real `python -m viresad --config FILE --check` process, so
the times include the interpreter and the imports (the first row, a one-line valid file,
shows that floor). Per input: the exit code, the wall time, the CPU time, the peak RSS of
that process (os.wait4 in a small parent of its own) and the first line of stderr. On a
busy machine the CPU time is the closer guess of a quiet run's wall time. The inputs:

- the invalid configs of tests/support/bad_inputs.py, by family (INVALID_FAMILIES: rules,
  ranges, huge integers and long strings, odd YAML, alias bombs, deep nesting, long lists),
  and its NOT_CONFIGS (a FIFO, /dev/zero, a directory, 50 MB, 1 MiB + 1 byte, not UTF-8);
- `--fuzz` files of each family of tests/support/config_fuzz.py (the unit test's
  hypothesis strategies), drawn with `--seed`;
- large valid files: 1,000, 5,000 and 12,400 `domains:` entries (12,400 x 4 values is
  the most under the loader's 50,000), once with one body for every domain and once with
  a body of its own each, and `exclude:` of 49,000 names.

Last, the worst time and RSS of each family against the goal. No assertion: a figure.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"
sys.path.insert(0, str(TESTS))

from hypothesis import HealthCheck, Phase, given, seed, settings  # noqa: E402
from support.bad_inputs import INVALID_FAMILIES, NOT_CONFIGS  # noqa: E402
from support.config_fuzz import FILES  # noqa: E402

from viresad.config import MAX_NODES  # noqa: E402

GOAL_S = 1.0
GOAL_MB = 200.0
TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Case:
    family: str
    label: str
    make: Callable[[Path], object]  # creates the input at the path
    expect: tuple[int, ...]  # the exit codes that are right


@dataclass(frozen=True)
class Run:
    code: int
    wall_s: float
    cpu_s: float  # user + system: what a quiet machine's wall time would be, about
    rss_mb: float
    first_line: str
    traceback: bool


# The measuring parent: a fresh small interpreter per input, since Linux keeps a process's
# peak RSS across fork and exec (a child of this process, grown by hypothesis, would start
# at this one's size). It prints the exit code, wall s, CPU s and peak RSS KiB of its child.
_MEASURE = """
import os, subprocess, sys, threading, time
t0 = time.perf_counter()
child = subprocess.Popen(sys.argv[2:], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
threading.Timer(float(sys.argv[1]), child.kill).start()  # a hang is a figure too
_, status, use = os.wait4(child.pid, 0)
wall_s = time.perf_counter() - t0
child.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
print(child.returncode, wall_s, use.ru_utime + use.ru_stime, use.ru_maxrss, flush=True)
os._exit(0)  # not waiting for the timer
"""


def check(path: Path) -> Run:
    """One `viresad --config path --check` process, measured by a parent of its own."""
    cmd = [sys.executable, "-m", "viresad", "--config", str(path), "--check"]
    proc = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(TIMEOUT_S), *cmd],
        capture_output=True,
        text=True,
        errors="replace",
        timeout=TIMEOUT_S + 60,
    )
    code, wall_s, cpu_s, rss_kib = proc.stdout.split()
    err = proc.stderr
    first = err.splitlines()[0] if err else ""
    return Run(
        int(code), float(wall_s), float(cpu_s), int(rss_kib) / 1024, first, "Traceback" in err
    )


def _text(text: str | bytes) -> Callable[[Path], object]:
    data = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    return lambda path: path.write_bytes(data)


def _label(text: str) -> str:
    shown = repr(text)
    return shown if len(shown) <= 44 else f"{shown[:32]}... ({len(text):,} chars)"


def _domains(n: int, own_body: bool) -> str:
    def body(i: int) -> str:
        return f"{{c: 0.5, a_max: {100 + i if own_body else 200}, p0: 10}}"

    return "domains:\n" + "".join(f"  vm-{i:05d}: {body(i)}\n" for i in range(n))


def fuzzed(family: str, n: int, draw_seed: int) -> list[bytes]:
    """n files drawn from a config_fuzz strategy (generation only, no shrinking)."""
    drawn: list[bytes] = []

    @seed(draw_seed)
    @settings(
        max_examples=n,
        phases=[Phase.generate],
        database=None,
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(FILES[family])
    def keep(data: bytes) -> None:
        drawn.append(data)

    keep()
    return drawn[:n]


def cases(fuzz: int, draw_seed: int) -> Iterator[Case]:
    yield Case("floor: a one-line valid file", "backend: fake", _text("backend: fake\n"), (0,))
    for family, invalid in INVALID_FAMILIES.items():
        for text, _ in invalid:
            yield Case(f"invalid: {family}", _label(text), _text(text), (2,))
    for label, make, _ in NOT_CONFIGS:
        yield Case("invalid: no config file", label, make, (2,))
    for family in FILES:
        for i, data in enumerate(fuzzed(family, fuzz, draw_seed)):
            yield Case(f"fuzz: {family}", f"#{i} ({len(data)} bytes)", _text(data), (0, 2))
    for n in (1000, 5000, (MAX_NODES - 400) // 4):
        for own in (False, True):
            text = _domains(n, own)
            what = "a body each" if own else "one body"
            label = f"{n:,} domains, {what} ({len(text) / 1e6:.2f} MB)"
            yield Case("valid: large", label, _text(text), (0,))
    names = "exclude:\n" + "".join(f"  - vm-{i:05d}\n" for i in range(49_000))
    label = f"exclude: 49,000 names ({len(names) / 1e6:.2f} MB)"
    yield Case("valid: large", label, _text(names), (0,))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fuzz", type=int, default=20, help="files per fuzz family")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default=None, help="folder for the inputs (default: a temp one)")
    ap.add_argument("--quiet", action="store_true", help="the per-family summary only")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start")
    print(f"goal (issue 12): exit 0 or 2, no traceback, within {GOAL_S:g} s and {GOAL_MB:g} MB")

    runs: list[tuple[Case, Run]] = []
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        for i, case in enumerate(cases(args.fuzz, args.seed)):
            path = Path(tmp) / f"c{i}.yaml"
            case.make(path)
            run = check(path)
            runs.append((case, run))
            if not args.quiet:
                wrong = "" if run.code in case.expect and not run.traceback else "  <-- WRONG"
                print(
                    f"{case.family[:28]:28} {case.label[:52]:52} exit {run.code:3} "
                    f"{run.wall_s:6.2f} s {run.cpu_s:5.2f} cpu s {run.rss_mb:6.1f} MB  "
                    f"{run.first_line[:100]}{wrong}"
                )

    print(f"\nload average {os.getloadavg()[0]:.1f} at the end")
    print(
        f"{'family':48} {'n':>4} {'right exit':>10} {'tracebacks':>10} {'worst s':>8} "
        f"{'cpu s':>6} {'worst MB':>8} {'within goal':>11} (wall; cpu)"
    )
    for family in dict.fromkeys(case.family for case, _ in runs):
        mine = [(c, r) for c, r in runs if c.family == family]
        right = sum(r.code in c.expect for c, r in mine)
        wall_ok = sum(r.wall_s <= GOAL_S and r.rss_mb <= GOAL_MB for _, r in mine)
        cpu_ok = sum(r.cpu_s <= GOAL_S and r.rss_mb <= GOAL_MB for _, r in mine)
        slowest = max(mine, key=lambda cr: cr[1].cpu_s)
        print(
            f"{family:48} {len(mine):4} {right:10} {sum(r.traceback for _, r in mine):10} "
            f"{max(r.wall_s for _, r in mine):8.2f} {slowest[1].cpu_s:6.2f} "
            f"{max(r.rss_mb for _, r in mine):8.1f} {wall_ok:5}; {cpu_ok:<5} "
            f"most cpu: {slowest[0].label[:50]}"
        )


if __name__ == "__main__":
    main()
