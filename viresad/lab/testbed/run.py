"""The paper's experiment on a real two-tier application under real CPU caps.

`run_testbed_controller(controller, workload, seed, params)` is the testbed's twin of
`viresad.lab.experiment.run_controller`: same per-interval rows, same Summary
(viresad.lab.results). One run:

1. cgroups `viresad-testbed-PID/web` and `.../db` under the cpu and cpuacct controllers
   (`managed_groups`; v2 works too), plus, where the v1 cpuset controller exists, one
   cpuset group holding both tiers on CPU 0 (a 1-core "host"); without it the tiers are
   pinned with sched_setaffinity.
2. The db tier: a private PostgreSQL cluster (`db.PostgresCluster`) started inside the db
   group (its backends inherit it), data generated (`db.generate`).
3. The web tier: gunicorn with `WORKERS` sync workers serving `viresad.lab.testbed.app`, its
   master placed in the web group before it forks the workers.
4. Both caps set to a_max, then the ControlLoop (the daemon's loop, in a thread of this
   process, CgroupBackend, real clock, 1-s samples, 5-s intervals) and the client
   emulator (asyncio, this process's main thread) start together; this process runs on
   CPU 1. The run lasts `duration_s` (by default the workload's period: 50 intervals
   for 250 s).
5. Whatever happens (an error, Ctrl-C, SIGTERM): clients cancelled, loop stopped, gunicorn
   and PostgreSQL stopped (then killed), every process of the groups gone, the groups and
   the cluster's directory removed, this process's CPU affinity and signal handlers
   restored.

Client schedule: the workload's (viresad.workloads; the paper's 700 clients, +500 during
samples 10-25 and 30-45), times `scale` (see DEFAULT_SCALE and README.md here), think time
by the workload's `think_model` (viresad.workloads; client.THINK_SAMPLERS): WL1 TPC-W's,
min(Exp(7 s), 70 s); WL2 the RUBiS transition table's per-page waiting times.

Metrics exactly as the simulated experiment: per 5-s control interval, the mean response
time of the requests completed in it (status 200; nan if none completed: such a window
fails the SLO), CR = completed requests; per tier the interval's mean usage and the cap in
force during it (viresad.lab.results); per-tier RT is not measured on the testbed (nan).
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import importlib
import math
import os
import pwd
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from viresad.backends.base import BackendError
from viresad.backends.cgroup import (
    CgroupBackend,
    CgroupConfig,
    detect_layout,
    managed_groups,
    move_pid,
)
from viresad.clock import RealClock
from viresad.config import Config
from viresad.lab.experiment import controller_params
from viresad.lab.results import INTERVAL_S, TIERS, Summary, summarize, tier_columns
from viresad.loop import ControlLoop
from viresad.metrics import Metrics, Snapshot
from viresad.params import FILTERS, FilterParams
from viresad.workloads import WORKLOADS

from .client import ClientEmulator, Request, window_metrics
from .db import PostgresCluster, Sizes, find_pg_bin, free_port, generate

CONTROLLERS = (*FILTERS, "static")
CGROUP_ROOT = "/sys/fs/cgroup"
# Paper clients x DEFAULT_SCALE = emulated clients (README.md here, "Workload and scaling").
DEFAULT_SCALE = 0.5
# CPU per page of the web tier (app.py, "Render cost"): with DEFAULT_SCALE, 350 clients load
# the web tier to ~40 % of a CPU and 600 to ~70 %, as the simulated host's 700 and 1,200.
RENDER_CPU_MS = 7.0
WORKERS = 8  # gunicorn sync workers: enough to overlap web CPU with database waits
TIER_CPU, CLIENT_CPU = 0, 1
REQUEST_TIMEOUT_S = 60.0


class Interrupted(Exception):
    """SIGTERM (or SIGINT) arrived during a run."""


@dataclass
class TestbedResult:
    rows: list[dict[str, float]]
    summary: Summary | None = None
    requests: list[Request] = field(default_factory=list)
    failed_requests: int = 0
    pids: set[int] = field(default_factory=set)  # every process seen in the tier groups
    group_dirs: tuple[Path, ...] = ()  # the cgroup directories it created (all removed)
    pinned: str = ""  # "cpuset", "affinity" or "none"
    scale: float = DEFAULT_SCALE


# ------------------------------------------------------------------------ availability


def testbed_unavailable_reason(root: str = CGROUP_ROOT) -> str | None:
    """None when the testbed can run here, else why not."""
    if not sys.platform.startswith("linux"):
        return "the testbed needs Linux cgroups"
    if os.geteuid() != 0:
        return "the testbed needs root (cgroups, running PostgreSQL as postgres)"
    for mod in ("psycopg", "gunicorn"):
        try:
            importlib.import_module(mod)
        except Exception as exc:
            return f"Python package {mod} unavailable ({exc}); pip install '.[testbed]'"
    if find_pg_bin() is None:
        return (
            "no PostgreSQL server binaries (initdb, postgres); run viresad/lab/testbed/install.sh"
        )
    try:
        pwd.getpwnam("postgres")
    except KeyError:
        return "no 'postgres' user (install the postgresql package: viresad/lab/testbed/install.sh)"
    try:
        layout = detect_layout(root)
    except BackendError as exc:
        return f"no cgroup cpu controller at {root}: {exc}"
    probe = CgroupConfig(root=root, domains=(("probe", f"viresad-probe-{os.getpid()}"),))
    try:
        with managed_groups(probe):
            rel = probe.domains[0][1]
            if layout.version == 1:
                (layout.cpu / rel / "cpu.cfs_quota_us").write_text("50000")
            else:
                (layout.cpu / rel / "cpu.max").write_text("50000 100000")
    except (BackendError, OSError) as exc:
        return f"cannot create a capped cgroup at {root}: {exc}"
    return None


# ------------------------------------------------------------------------ processes


@contextlib.contextmanager
def _signals_raise() -> Iterator[None]:
    """SIGTERM raises Interrupted in the main thread for the duration (SIGINT stays
    KeyboardInterrupt); the previous handlers come back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: object) -> None:
        raise Interrupted(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


class _Cpuset:
    """A v1 cpuset group holding both tiers on one CPU (removed by `remove`)."""

    def __init__(self, rel: str, cpu: int) -> None:
        self.dir: Path | None = None
        mount = Path(CGROUP_ROOT, "cpuset")
        if not (mount / "cpuset.cpus").exists() or os.cpu_count() is None:
            return
        if (os.cpu_count() or 1) < 2:
            return
        d = mount / rel
        try:
            d.mkdir()
        except OSError:
            return
        self.dir = d
        try:
            (d / "cpuset.cpus").write_text(str(cpu))
            mems = (mount / "cpuset.mems").read_text().strip() or "0"
            (d / "cpuset.mems").write_text(mems)
        except OSError:
            self.remove()

    @property
    def procs(self) -> Path | None:
        return None if self.dir is None else self.dir / "cgroup.procs"

    def remove(self) -> None:
        d, self.dir = self.dir, None
        if d is None:
            return
        parent = d.parent / "cgroup.procs"
        for _ in range(50):
            try:
                pids = (d / "cgroup.procs").read_text().split()
            except OSError:
                break
            if not pids:
                break
            for pid in pids:
                with contextlib.suppress(OSError):
                    parent.write_text(pid)
        deadline = time.monotonic() + 2.0
        while True:
            try:
                d.rmdir()
                return
            except FileNotFoundError:
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)


def _placer(cg: CgroupConfig, tier: str, cpuset: _Cpuset, pin: set[int] | None):
    """preexec_fn: put the child (as root, before exec) into its tier's groups."""
    procs = cpuset.procs

    def setup() -> None:
        move_pid(cg, tier, os.getpid())
        if procs is not None:
            procs.write_text(str(os.getpid()))
        if pin:
            os.sched_setaffinity(0, pin)

    return setup


def _set_weight(cg: CgroupConfig, shares: int) -> None:
    """Give the tier groups `shares` (v1 cpu.shares; v2 cpu.weight = shares / 1024 * 100):
    on a busy machine, so that the caps and not other processes limit the tiers."""
    layout = detect_layout(cg.root)
    for _, rel in cg.domains:
        if layout.version == 1:
            (layout.cpu / rel / "cpu.shares").write_text(str(int(shares)))
        else:
            weight = min(10000, max(1, round(shares * 100 / 1024)))
            (layout.cpu / rel / "cpu.weight").write_text(str(weight))


def _group_pids(cg: CgroupConfig) -> set[int]:
    layout = detect_layout(cg.root)
    out: set[int] = set()
    for _, rel in cg.domains:
        for mount in layout.mounts:
            with contextlib.suppress(OSError):
                out |= {int(p) for p in (mount / rel / "cgroup.procs").read_text().split()}
    return out


def _stop_process(proc: subprocess.Popen[bytes] | None, sig: int, timeout_s: float) -> None:
    if proc is None:
        return
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout_s)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


def pid_alive(pid: int) -> bool:
    """True if `pid` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _kill_groups(cg: CgroupConfig, timeout_s: float = 5.0) -> None:
    """SIGKILL whatever is still in the tier groups and wait for it to go."""
    deadline = time.monotonic() + timeout_s
    while True:
        alive = [p for p in _group_pids(cg) if pid_alive(p)]
        if not alive or time.monotonic() > deadline:
            return
        for p in alive:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        time.sleep(0.05)


def _http_ok(port: int, path: str = "/", timeout_s: float = 5.0) -> bool:
    try:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s)
        try:
            conn.request("GET", path)
            return conn.getresponse().status == 200
        finally:
            conn.close()
    except OSError:
        return False


def _start_web(
    cg: CgroupConfig,
    cpuset: _Cpuset,
    pin: set[int] | None,
    dsn: str,
    workers: int,
    log_path: Path,
    render_cpu_ms: float,
) -> tuple[subprocess.Popen[bytes], int]:
    port = free_port()
    flags = {
        "--workers": str(workers),
        "--worker-class": "sync",
        "--bind": f"127.0.0.1:{port}",
        "--backlog": "2048",
        "--timeout": "300",
        "--graceful-timeout": "5",
        "--worker-tmp-dir": "/dev/shm",
        "--log-level": "warning",
    }
    app = "viresad.lab.testbed.app:application"
    cmd = [sys.executable, "-m", "gunicorn", *[x for kv in flags.items() for x in kv], app]
    env = {
        **os.environ,
        "VIRESAD_TESTBED_DSN": dsn,
        "VIRESAD_TESTBED_RENDER_CPU_MS": str(render_cpu_ms),
    }
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(
            cmd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=log,
            preexec_fn=_placer(cg, "web", cpuset, pin),
            start_new_session=True,
        )
    deadline = time.monotonic() + 30
    while not _http_ok(port):
        if proc.poll() is not None or time.monotonic() > deadline:
            tail = log_path.read_text(errors="replace")[-2000:] if log_path.exists() else ""
            _stop_process(proc, signal.SIGTERM, 5)
            raise RuntimeError(f"gunicorn did not come up: {tail}")
        time.sleep(0.2)
    return proc, port


# ------------------------------------------------------------------------ the run


def schedule(workload: str, scale: float) -> Callable[[float], int]:
    """Client count at t seconds since the start (the workload's, times `scale`)."""
    wl = WORKLOADS[workload]
    base, step = wl.base_clients * scale, wl.step_clients * scale

    def target(t: float) -> int:
        return round(float(wl.clients(np.array([t + 0.5]), base, step)[0]))

    return target


def run_testbed(
    controller: str,
    workload: str,
    seed: int,
    params: FilterParams,
    duration_s: float | None = None,
    scale: float = DEFAULT_SCALE,
    workers: int = WORKERS,
    sizes: Sizes | None = None,
    render_cpu_ms: float = RENDER_CPU_MS,
    cpu_shares: int | None = None,
    log: Callable[[str], None] | None = None,
) -> TestbedResult:
    """One run on the real testbed; see the module docstring."""
    if controller == "oracle":
        raise ValueError(
            "controller 'oracle' needs the coming interval's true demand: it "
            "exists only on the simulated host (--backend fake)"
        )
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose from {', '.join(CONTROLLERS)}")
    if workload not in WORKLOADS:
        raise ValueError(f"unknown workload {workload!r}; choose from {', '.join(WORKLOADS)}")
    wl = WORKLOADS[workload]
    duration_s = wl.period_s if duration_s is None else duration_s
    if not (duration_s >= INTERVAL_S and scale > 0):
        raise ValueError("duration_s must be >= one interval (5 s) and scale > 0")
    reason = testbed_unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"testbed not available: {reason}")
    say = log or (lambda _m: None)
    p = controller_params(controller, params)
    tag = f"viresad-testbed-{os.getpid()}-{int(time.time() * 1000) % 100000}"
    cg = CgroupConfig(root=CGROUP_ROOT, domains=tuple((n, f"{tag}/{n}") for n in TIERS))
    two_cpus = (os.cpu_count() or 1) >= 2
    old_affinity = os.sched_getaffinity(0)
    result = TestbedResult([], scale=scale)
    procs: list[subprocess.Popen[bytes]] = []
    cluster: PostgresCluster | None = None
    cpuset: _Cpuset | None = None
    stop = threading.Event()
    loop_thread: threading.Thread | None = None
    snaps: list[Snapshot] = []
    with _signals_raise(), managed_groups(cg) as created:
        result.group_dirs = created
        try:
            if cpu_shares is not None:
                _set_weight(cg, cpu_shares)
            cpuset = _Cpuset(tag, TIER_CPU) if two_cpus else _Cpuset("", 0)
            if cpuset.dir is not None:
                result.pinned, pin = "cpuset", {TIER_CPU}
            elif two_cpus:
                result.pinned, pin = "affinity", {TIER_CPU}
            else:
                result.pinned, pin = "none", None
            cluster = PostgresCluster()
            cluster.init()
            db_pid = cluster.start(preexec=_placer(cg, "db", cpuset, pin))
            say(f"postgres pid {db_pid} port {cluster.port}; generating data")
            with cluster.connect() as conn:
                ids = generate(conn, sizes or Sizes(), seed)
            web, port = _start_web(
                cg, cpuset, pin, cluster.dsn, workers, cluster.base / "gunicorn.log", render_cpu_ms
            )
            procs.append(web)
            say(f"gunicorn pid {web.pid} port {port}, {workers} workers")
            for path in (
                "/BrowseCategories",
                "/SearchItemsInCategory?category=1",
                "/ViewItem?itemId=1",
                "/ViewUserInfo?userId=1",
                "/ViewBidHistory?itemId=1",
                "/BrowseRegions",
            ):
                for _ in range(workers):
                    _http_ok(port, path)
            result.pids |= _group_pids(cg)
            if two_cpus:
                os.sched_setaffinity(0, {CLIENT_CPU})

            config = Config(
                backend="cgroup",
                sections={"cgroup": cg},
                controller=p,
                sample_period=1.0,
                interval=INTERVAL_S,
            )
            backend = CgroupBackend(cg, sample_period_s=1.0)
            backend.start()
            for d in backend.poll().domains:
                backend.set_cap(d.ref, round(p.a_max))
            loop = ControlLoop(config, backend, RealClock(), Metrics(process=False))
            loop.start()
            n_intervals = int(duration_s // INTERVAL_S)
            done = threading.Event()

            def loop_main() -> None:
                try:
                    loop.run(stop, snaps.append, max_intervals=n_intervals)
                finally:
                    done.set()

            client = ClientEmulator(
                "127.0.0.1",
                port,
                schedule(workload, scale),
                ids,
                seed=seed,
                timeout_s=REQUEST_TIMEOUT_S,
                think_mean_s=wl.think_s,
                think_max_s=wl.think_max_s,
                think_model=wl.think_model,
            )
            t0 = time.monotonic()
            loop_thread = threading.Thread(
                target=loop_main, name="viresad-testbed-loop", daemon=True
            )
            loop_thread.start()
            say(f"running {controller} {workload} for {n_intervals} intervals")
            asyncio.run(client.run(stop=done.is_set, t0=t0, max_s=n_intervals * INTERVAL_S + 10))
            result.pids |= _group_pids(cg)
            backend.close()
            result.requests = client.requests
            result.rows = _rows(snaps, client, t0, p.a_max)
        finally:
            stop.set()
            if loop_thread is not None:
                loop_thread.join(15)
            with contextlib.suppress(Exception):
                result.pids |= _group_pids(cg)
            for proc in procs:
                _stop_process(proc, signal.SIGTERM, 10)
            if cluster is not None:
                cluster.stop()
            _kill_groups(cg)
            if cpuset is not None:
                cpuset.remove()
            if cluster is not None:
                cluster.cleanup()
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, old_affinity)
    result.failed_requests = sum(1 for r in result.requests if r.status != 200)
    result.summary = summarize(controller, result.rows)
    return result


def _rows(
    snaps: list[Snapshot], client: ClientEmulator, t0: float, a_max: float
) -> list[dict[str, float]]:
    edges = [t0, *[s.time_s for s in snaps]]
    windows = window_metrics(client.requests, edges)
    rows = []
    for k, (snap, tiers) in enumerate(zip(snaps, tier_columns(snaps, a_max), strict=True)):
        lo, hi = edges[k], edges[k + 1]
        active = [c for t, c in client.active if lo <= t < hi]
        row: dict[str, float] = {
            "interval": snap.interval,
            "time_s": snap.time_s - t0,
            "clients": float(np.mean(active)) if active else math.nan,
        }
        row.update(tiers)
        mrt, completed, _failed = windows[k]
        row["mrt_s"] = mrt
        row["completed_requests"] = float(completed)
        rows.append(row)
    return rows


def run_testbed_controller(
    controller: str,
    workload: str,
    seed: int,
    params: FilterParams,
    duration_s: float | None = None,
    scale: float = DEFAULT_SCALE,
) -> tuple[list[dict[str, float]], Summary]:
    """`experiment.run_controller`'s twin on the real testbed: (rows, Summary)."""
    res = run_testbed(controller, workload, seed, params, duration_s=duration_s, scale=scale)
    assert res.summary is not None
    return res.rows, res.summary
