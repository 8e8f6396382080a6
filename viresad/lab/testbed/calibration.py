"""The testbed's calibration: the knee (Fig. 3) of the machine it runs on, and that machine's
speed, so that a campaign's client schedule sits where the paper's sits relative to its knee
on whichever machine it runs (issue 15).

A calibration is a folder: `knee.csv` (the static-client sweep, one row per point), `knee.png`
and `machine.json` (the machine, the speed probe made with the sweep, the knee, the scale).

- `sweep`: each point is one testbed run (controller `static`, both caps at a_max) with N
  clients throughout, WL1's think time; the first `warmup_s` are left out (sessions start at
  Home and reach the database-heavy searches after a few pages). The knee is where the
  request-weighted mRT crosses the 0.5-s SLO (linear between the points around it), as the
  paper's 1,350 clients; scale = knee / 1,350.
- `probe`: the browsing mix walked in-process against the testbed's PostgreSQL (no cgroups,
  no clients; the app's render cost off), the server backend's CPU per request from /proc
  and the app's own. Two machines of the same kind here differed by 2x in the database's
  figure (2026-12-18: 1.44 ms per request; 2026-12-24: 2.90 ms), and a run's SLO obedience
  with them (0.84 and 0.27, same run, same seed). But on a third machine the probe moved
  by up to 1.9x from one probe to the next while two sweeps found the same knee: the probe
  says which calibration to try first, it does not decide (docs/testbed/README.md).
- `confirm`: one static point at the calibration's knee. The calibration holds when its
  mRT lies within the sweep's own mRT at (1 - CONFIRM_SHARE) and (1 + CONFIRM_SHARE) x the
  knee, i.e. the knee has not moved by more than that share. A sweep is confirmed at its end
  (the machine's speed did not move during it) and a campaign confirms its calibration
  before the first run.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from viresad.lab.reproduction import paper_params
from viresad.lab.results import INTERVAL_S, SLO_S, knee, pyplot, save_figure

from . import quiet
from .run import PAPER_KNEE_CLIENTS

SWEEP_CLIENTS = (500, 600, 700, 800, 900, 1000, 1100, 1200, 1300, 1400)
SWEEP_DURATION_S = 90.0
SWEEP_WARMUP_S = 30.0
PROBE_REQUESTS = 1000
# The sweep stops once this many counts in a row miss the SLO (the knee is behind them).
PAST_KNEE_POINTS = 2
# A probe within this share of the calibration's (each figure) is tried first; the probe
# repeated to a few % on one machine and moved by up to 1.9x on another
# (docs/testbed/README.md, "Calibration").
SPEED_TOLERANCE = 0.15
# The confirmation point at the knee holds when the knee has moved by at most this share:
# its mRT within the sweep's at 0.9 and 1.1 x the knee (0.056-1.243 s for
# calibration/2026-12-24-1710, whose knee is steep; 0.318-1.173 s for 2026-12-24-1056).
CONFIRM_SHARE = 0.1
MEASURE_ARGS = ("duration_s", "warmup_s", "seed", "cpu_shares")  # sweep's, for `measure`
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


def machine() -> str:
    """The machine, as a run's record and a calibration name it."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}, {os.cpu_count()} CPUs {model}, {platform.platform()}"


# ------------------------------------------------------------------------ speed


@dataclass(frozen=True)
class Speed:
    """CPU milliseconds per request of the browsing mix: the database server's and the app's."""

    db_ms: float
    app_ms: float
    requests: int = PROBE_REQUESTS
    time: str = ""

    def matches(self, other: Speed, tolerance: float = SPEED_TOLERANCE) -> bool:
        """Both figures within `tolerance` of `other`'s (relative)."""
        return all(
            math.isfinite(a) and b > 0 and abs(a / b - 1.0) <= tolerance
            for a, b in ((self.db_ms, other.db_ms), (self.app_ms, other.app_ms))
        )

    def text(self) -> str:
        return f"db {self.db_ms:.2f} ms, app {self.app_ms:.2f} ms per request"


def probe(requests: int = PROBE_REQUESTS, seed: int = 1, per_page: dict | None = None) -> Speed:
    """The speed probe (module docstring). `per_page`, when given, gets per page
    [requests, db CPU s, app CPU s]."""
    from viresad.lab.testbed import app as app_mod
    from viresad.lab.testbed.client import Session, TransitionTable
    from viresad.lab.testbed.db import PostgresCluster, Sizes, database, ids, prepare

    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")

    def cpu_s(pid: int) -> float:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            return quiet.parse_proc_stat(fh.read())[1] * tick_s

    sizes = Sizes()
    per = per_page if per_page is not None else {}
    with database(sizes) as data:
        cluster = PostgresCluster(data=data)
        try:
            cluster.start()
            with cluster.connect() as conn:
                prepare(conn)
            conn = cluster.connect()
            backend = conn.execute("SELECT pg_backend_pid()").fetchone()[0]
            app = app_mod.make_app(lambda: conn)
            session = Session(TransitionTable.packaged(), random.Random(seed), ids(sizes))
            db0, own0 = cpu_s(backend), time.process_time()
            for _ in range(requests):
                state = session.next_state()
                path, _, query = session.url(state).partition("?")
                env = {"PATH_INFO": path, "QUERY_STRING": query, "REQUEST_METHOD": "GET"}
                c0, p0 = cpu_s(backend), time.process_time()
                app(env, lambda _status, _headers: None)
                entry = per.setdefault(state, [0, 0.0, 0.0])
                entry[0] += 1
                entry[1] += cpu_s(backend) - c0
                entry[2] += time.process_time() - p0
            db_s, own_s = cpu_s(backend) - db0, time.process_time() - own0
            conn.close()
        finally:
            cluster.cleanup()
    return Speed(1000 * db_s / requests, 1000 * own_s / requests, requests, quiet.timestamp())


# ------------------------------------------------------------------------ the knee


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


def knee_of(points: Sequence[dict[str, object]]) -> float:
    return knee([(float(p["clients"]), float(p["mrt_s"])) for p in points])  # type: ignore[arg-type]


def plot(path: Path, points: list[dict[str, object]], knee_clients: float, title: str) -> bool:
    plt = pyplot()
    if plt is None:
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
    save_figure(fig, path, title)
    return True


def measure(
    clients: int,
    duration_s: float = SWEEP_DURATION_S,
    warmup_s: float = SWEEP_WARMUP_S,
    seed: int = 1,
    cpu_shares: int | None = None,
    say: Callable[[str], None] = print,
) -> dict[str, object]:
    """One point of the sweep: a static testbed run with `clients` throughout, its figures
    after the warm-up and the machine's quiet check before it (knee.csv's FIELDS)."""
    from viresad.lab.testbed.run import run_testbed

    q = quiet.check()
    if not q.quiet:
        say(f"  warning: machine not quiet: {'; '.join(q.warnings)}")
    started = quiet.timestamp()
    res = run_testbed(
        "static",
        "wl1",
        seed,
        paper_params(),
        duration_s=duration_s,
        static_clients=clients,
        cpu_shares=cpu_shares,
    )
    return {
        "clients": clients,
        **point(res.rows, warmup_s),
        "failed_requests": res.failed_requests,
        "duration_s": duration_s,
        "warmup_s": warmup_s,
        "seed": seed,
        "cpu_shares": cpu_shares or "",
        "load_1m": q.load_avg[0],
        "load_5m": q.load_avg[1],
        "quiet": q.quiet,
        "warnings": "; ".join(q.warnings),
        "started": started,
    }


def point_text(p: dict[str, object]) -> str:
    return (
        f"{p['clients']} clients: mRT {p['mrt_s']:.3f} s, {p['throughput_rps']:.1f} req/s, "
        f"web {p['web_usage_pct']:.1f} %, db {p['db_usage_pct']:.1f} %, load {p['load_1m']:.2f}"
    )


def sweep(
    out: Path,
    clients: Sequence[int] = SWEEP_CLIENTS,
    *,
    duration_s: float = SWEEP_DURATION_S,
    warmup_s: float = SWEEP_WARMUP_S,
    seed: int = 1,
    cpu_shares: int | None = None,
    resume: bool = False,
    say: Callable[[str], None] = print,
) -> list[dict[str, object]]:
    """The static-client sweep into OUT/knee.csv (rewritten after each point, so an
    interrupted sweep keeps its points; `resume` runs only the counts not there yet)."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "knee.csv"
    points = read_points(csv_path) if resume else []
    have = {int(float(p["clients"])) for p in points}  # type: ignore[arg-type]
    todo = [n for n in clients if n not in have]
    t_start = time.monotonic()
    for k, n in enumerate(todo):
        p = measure(n, duration_s, warmup_s, seed, cpu_shares, say)
        points.append(p)
        write_points(csv_path, points)
        elapsed = time.monotonic() - t_start
        eta = elapsed / (k + 1) * (len(todo) - k - 1)
        say(f"[{k + 1}/{len(todo)}] {point_text(p)}, elapsed {elapsed:.0f} s, ETA {eta:.0f} s")
        if past_knee(points, n):
            say(f"  the SLO is missed at {PAST_KNEE_POINTS} counts up to {n}: the knee is found")
            break
    return points


def past_knee(points: Sequence[dict[str, object]], upto: float) -> bool:
    """The last PAST_KNEE_POINTS points up to `upto` clients all miss the SLO, after one
    that met it: more clients only overload the machine for nothing."""
    curve = sorted((float(p["clients"]), float(p["mrt_s"])) for p in points)  # type: ignore[arg-type]
    mrt = [m for n, m in curve if n <= upto]
    tail = mrt[-PAST_KNEE_POINTS:]
    return (
        len(mrt) > PAST_KNEE_POINTS
        and all(m > SLO_S for m in tail)
        and any(m <= SLO_S for m in mrt[:-PAST_KNEE_POINTS])
    )


# ------------------------------------------------------------------------ a calibration


@dataclass(frozen=True)
class Confirmation:
    """One static point at a calibration's knee (`confirm`), against the sweep's band."""

    clients: int
    mrt_s: float
    low_s: float  # the sweep's mRT at (1 - CONFIRM_SHARE) x the knee
    high_s: float  # and at (1 + CONFIRM_SHARE) x the knee
    time: str = ""
    quiet: bool = True

    @property
    def holds(self) -> bool:
        return self.low_s <= self.mrt_s <= self.high_s

    def text(self) -> str:
        verdict = "holds" if self.holds else "does not hold"
        return (
            f"mRT {self.mrt_s:.3f} s at {self.clients} clients; the sweep's "
            f"{self.low_s:.3f}-{self.high_s:.3f} s within {CONFIRM_SHARE:.0%} of its knee: "
            f"{verdict}"
        )


@dataclass(frozen=True)
class Calibration:
    """A calibration folder's figures (module docstring)."""

    folder: str
    knee_clients: float
    machine: str = ""
    speed: Speed | None = None  # None: made before the probe existed (any machine's)
    made: str = ""
    confirmations: tuple[Confirmation, ...] = ()  # oldest first

    @property
    def scale(self) -> float:
        return self.knee_clients / PAPER_KNEE_CLIENTS

    def write(self) -> None:
        data = {**asdict(self), "scale": self.scale}
        path = Path(self.folder) / "machine.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        tmp.replace(path)


def read(folder: Path) -> Calibration:
    """The calibration in `folder`: machine.json where there is one, else knee.csv alone
    (the knee; no machine, no speed). ValueError when neither gives a knee."""
    meta = folder / "machine.json"
    if meta.exists():
        data = json.loads(meta.read_text(encoding="utf-8"))
        speed = Speed(**data["speed"]) if data.get("speed") else None
        knee_clients = float(data["knee_clients"])
        confirmations = tuple(Confirmation(**c) for c in data.get("confirmations", ()))
        return Calibration(
            str(folder),
            knee_clients,
            data.get("machine", ""),
            speed,
            data["made"],
            confirmations,
        )
    points = read_points(folder / "knee.csv")
    knee_clients = knee_of(points) if points else math.nan
    if not math.isfinite(knee_clients):
        raise ValueError(f"{folder}: no knee (knee.csv missing, or its mRT never crosses 0.5 s)")
    made = min(str(p.get("started", "")) for p in points)
    return Calibration(str(folder), knee_clients, made=made)


def band(points: Sequence[dict[str, object]], knee_clients: float) -> tuple[float, float]:
    """The sweep's mRT at (1 -/+ CONFIRM_SHARE) x the knee, linear between its points as
    the knee is (np.interp: the end points beyond them)."""
    curve = sorted((float(p["clients"]), float(p["mrt_s"])) for p in points)  # type: ignore[arg-type]
    n, mrt = [c for c, _ in curve], [m for _, m in curve]
    low, high = ((1 - CONFIRM_SHARE) * knee_clients, (1 + CONFIRM_SHARE) * knee_clients)
    return float(np.interp(low, n, mrt)), float(np.interp(high, n, mrt))


def confirm(
    cal: Calibration,
    points: Sequence[dict[str, object]] | None = None,
    say: Callable[[str], None] = print,
    **measure_args: object,
) -> Confirmation:
    """One static point at the calibration's knee against its sweep's band (module
    docstring); `points`: the sweep, else its knee.csv (ValueError without one). Nothing
    is written."""
    if points is None:
        points = read_points(Path(cal.folder) / "knee.csv")
    if not points:
        raise ValueError(f"{cal.folder}: no knee.csv to confirm the knee against")
    low_s, high_s = band(points, cal.knee_clients)
    clients = round(cal.knee_clients)
    say(f"confirming the knee of {cal.folder}: {clients} clients")
    p = measure(clients, say=say, **measure_args)  # type: ignore[arg-type]
    say(f"  {point_text(p)}")
    return Confirmation(
        clients, float(p["mrt_s"]), low_s, high_s, str(p["started"]), bool(p["quiet"])
    )


def confirmed(cal: Calibration, check: Confirmation) -> Calibration:
    """The calibration with `check` added to its machine.json."""
    kept = replace(cal, confirmations=(*cal.confirmations, check))
    kept.write()
    return kept


def candidates(root: Path, speed: Speed) -> list[Calibration]:
    """Every calibration under `root` (its subfolders' machine.json), in the order to try
    them: those whose probe `speed` matches first, each group newest first."""
    found = []
    for meta in root.glob("*/machine.json"):
        try:
            found.append(read(meta.parent))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    found.sort(key=lambda c: c.made, reverse=True)
    return sorted(found, key=lambda c: not (c.speed is not None and speed.matches(c.speed)))


def find(root: Path, speed: Speed) -> Calibration | None:
    """The newest calibration under `root` whose probe `speed` matches."""
    first = next(iter(candidates(root, speed)), None)
    return first if first is not None and first.speed and speed.matches(first.speed) else None


def calibrate(
    out: Path,
    clients: Sequence[int] = SWEEP_CLIENTS,
    say: Callable[[str], None] = print,
    **sweep_args: object,
) -> Calibration:
    """Probe, sweep, confirm the knee, probe again; machine.json and knee.png in `out`.
    ValueError when the sweep finds no knee (widen `clients`) or the confirmation at its
    end does not hold (the machine's speed moved during the sweep): then no machine.json."""
    before = probe()
    say(f"speed before the sweep: {before.text()}")
    points = sweep(out, clients, say=say, **sweep_args)  # type: ignore[arg-type]
    knee_clients = knee_of(points)
    title = (
        f"testbed knee {knee_clients:.0f} clients (paper {PAPER_KNEE_CLIENTS}): scale "
        f"{knee_clients / PAPER_KNEE_CLIENTS:.3f}; {before.text()}; {time.strftime('%Y-%m-%d')}"
    )
    plot(out / "knee.png", points, knee_clients, title)
    if not math.isfinite(knee_clients):
        raise ValueError(f"{out}: the sweep's mRT never crosses 0.5 s: widen the client counts")
    cal = Calibration(
        str(out), knee_clients, machine(), before, min(str(p["started"]) for p in points)
    )
    measure_args = {k: v for k, v in sweep_args.items() if k in MEASURE_ARGS}
    check = confirm(cal, points, say=say, **measure_args)
    after = probe()
    say(f"speed after the sweep: {after.text()}")
    if not check.holds:
        raise ValueError(f"the knee moved during the sweep: {check.text()}")
    cal = confirmed(cal, check)
    say(title)
    return cal
