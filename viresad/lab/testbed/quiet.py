"""Is the machine quiet enough for a testbed run? (the campaign and the knee sweep ask)

The testbed's caps only bind when the tiers can have their CPU: another process busy on
CPU 0 (the tiers') takes what the cap would have given, one on CPU 1 delays the clients
and the control loop. `check()` samples /proc for `window_s` seconds and reports:

- the load averages (/proc/loadavg; recorded only: a run that just ended leaves the 1-min
  average above 1 for a minute or two, so it cannot say whether anything else runs now);
- the mean count of runnable tasks besides the checker (loadavg's 4th field, sampled);
- each CPU's busy share over the window (/proc/stat);
- every other process that used more than `limits.process_pct` of a CPU in the window, with
  the CPU it last ran on (/proc/PID/stat), the tiers' CPU named when it is that one.

`Quiet.warnings` says what exceeded `limits`; empty means quiet. The parsing is pure
(`parse_loadavg`, `parse_cpu_times`, `parse_proc_stat`) and tested on fixed texts.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .run import CLIENT_CPU, TIER_CPU


def timestamp() -> str:
    """Local time as the campaign's records and the calibration write it."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


@dataclass(frozen=True)
class Limits:
    cpu_busy_pct: float = 10.0  # a CPU busier than this (all processes) is not quiet
    process_pct: float = 5.0  # another process using more than this of a CPU is named
    running: float = 0.5  # mean runnable tasks besides the checker


@dataclass(frozen=True)
class Busy:
    pid: int
    name: str
    cpu_pct: float  # of one CPU, over the window
    last_cpu: int


@dataclass(frozen=True)
class Quiet:
    load_avg: tuple[float, float, float]
    running: float
    cpu_busy_pct: dict[int, float]
    busy: tuple[Busy, ...]
    warnings: tuple[str, ...]
    window_s: float
    time: str = field(default_factory=lambda: timestamp())

    @property
    def quiet(self) -> bool:
        return not self.warnings

    def record(self) -> dict[str, object]:
        """For a run's JSON."""
        out = asdict(self)
        out["quiet"] = self.quiet
        out["cpu_busy_pct"] = {str(k): round(v, 1) for k, v in self.cpu_busy_pct.items()}
        return out


def parse_loadavg(text: str) -> tuple[tuple[float, float, float], int]:
    """/proc/loadavg -> ((1, 5, 15-min averages), runnable tasks now)."""
    parts = text.split()
    running = int(parts[3].split("/")[0])
    return (float(parts[0]), float(parts[1]), float(parts[2])), running


def parse_cpu_times(text: str) -> dict[int, tuple[int, int]]:
    """/proc/stat -> {cpu: (busy jiffies, total jiffies)} (idle and iowait are not busy)."""
    out = {}
    for line in text.splitlines():
        name, *values = line.split()
        if not name.startswith("cpu") or name == "cpu":
            continue
        ticks = [int(v) for v in values]
        idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)
        total = sum(ticks[:8])  # guest time is already in user
        out[int(name[3:])] = (total - idle, total)
    return out


def parse_proc_stat(text: str) -> tuple[str, int, int]:
    """/proc/PID/stat -> (command name, utime + stime jiffies, CPU it last ran on)."""
    head, _, rest = text.rpartition(")")
    name = head.partition("(")[2]
    f = rest.split()
    # fields after the name start at field 3 (state): utime 14, stime 15, processor 39
    return name, int(f[11]) + int(f[12]), int(f[36])


def _processes() -> dict[int, tuple[str, int, int]]:
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            out[int(d.name)] = parse_proc_stat((d / "stat").read_text(errors="replace"))
        except (OSError, IndexError, ValueError):
            continue
    return out


def judge(
    load_avg: tuple[float, float, float],
    running: float,
    cpu_busy_pct: dict[int, float],
    busy: Iterable[Busy],
    limits: Limits = Limits(),
) -> tuple[str, ...]:
    """The warnings for these measurements (empty: quiet)."""
    out = []
    if running > limits.running:
        out.append(f"{running:.1f} other runnable tasks on average (load {load_avg[0]:.2f})")
    for cpu, pct in sorted(cpu_busy_pct.items()):
        if pct > limits.cpu_busy_pct:
            role = {TIER_CPU: " (the tiers' CPU)", CLIENT_CPU: " (the clients' CPU)"}.get(cpu, "")
            out.append(f"CPU {cpu}{role} {pct:.0f} % busy")
    for b in busy:
        where = " on the tiers' CPU" if b.last_cpu == TIER_CPU else f" on CPU {b.last_cpu}"
        out.append(f"process {b.pid} ({b.name}) at {b.cpu_pct:.0f} %{where}")
    return tuple(out)


def check(
    window_s: float = 3.0,
    limits: Limits = Limits(),
    exclude: Callable[[int], bool] | None = None,
) -> Quiet:
    """Sample the machine for `window_s` seconds (module docstring). `exclude(pid)`: not
    another process (default: this one)."""
    me = os.getpid()
    skip = exclude or (lambda pid: pid == me)
    hz = os.sysconf("SC_CLK_TCK")
    cpu0, procs0 = parse_cpu_times(Path("/proc/stat").read_text()), _processes()
    t0 = time.monotonic()
    runs = []
    while time.monotonic() - t0 < window_s:
        runs.append(parse_loadavg(Path("/proc/loadavg").read_text())[1] - 1)
        time.sleep(min(0.25, window_s / 4))
    elapsed = time.monotonic() - t0
    load, n = parse_loadavg(Path("/proc/loadavg").read_text())
    runs.append(n - 1)
    cpu1, procs1 = parse_cpu_times(Path("/proc/stat").read_text()), _processes()
    busy_pct = {
        c: 100.0 * (cpu1[c][0] - b0) / max(1, cpu1[c][1] - t)
        for c, (b0, t) in cpu0.items()
        if c in cpu1
    }
    busy = []
    for pid, (name, ticks, last) in procs1.items():
        if pid in procs0 and not skip(pid):
            pct = 100.0 * (ticks - procs0[pid][1]) / hz / elapsed
            if pct > limits.process_pct:
                busy.append(Busy(pid, name, round(pct, 1), last))
    busy.sort(key=lambda b: -b.cpu_pct)
    running = sum(runs) / len(runs)
    return Quiet(
        load_avg=load,
        running=running,
        cpu_busy_pct=busy_pct,
        busy=tuple(busy),
        warnings=judge(load, running, busy_pct, busy, limits),
        window_s=elapsed,
    )
