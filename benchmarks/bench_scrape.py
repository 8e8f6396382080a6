"""/metrics under many parallel scrapers, and what it costs the control loop.

    python benchmarks/bench_scrape.py [--scrapers 200] [--seconds 20] [--domains 100]

Starts the real `viresad` process with `--domains` guests (`--backend fake`, the default, in
real time: its ticks are pure computation, so the loop's lateness is the scrapers' doing; or
`--backend xen` on the mock xl/xentop of tests/support/mock_xen, whose own xl calls and xentop
frames move the interval lines by a few hundred ms even idle), sample_period 1 s and interval
1 s so that every tick logs a line; waits
`--warmup` seconds, then runs `--scrapers` scrapers on loopback for `--seconds`: each one
connects, sends a GET of /metrics as Prometheus does (Accept-Encoding: gzip), reads the whole
response, closes, and starts again (after `--pause` seconds). A scrape fails when it is refused,
reset, not complete within `--timeout` (Prometheus' default scrape_timeout, 10 s) or not a 200
with its whole Content-Length. Prints the success share, latency percentiles, scrapes per
second, and the control loop's lateness during the run: viresad_late_ticks (deadlines missed
by more than a sampling period), the mean control step duration
(viresad_control_step_duration_seconds) and, from the interval log lines, how late each one
was against the schedule of the earliest.

The daemon imports viresad from the environment's PYTHONPATH, so another checkout is
measured with `PYTHONPATH=/that/checkout python benchmarks/bench_scrape.py`; the first line
printed names the viresad the daemon ran. Bounded: the scrapers stop after `--seconds`, each
request after `--timeout`, and the daemon is killed if it does not stop within 10 s.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from support.mock_xen import mockxen
from support.paths import MOCK_XEN

REQUEST = (
    b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nUser-Agent: bench_scrape\r\n"
    b"Accept: text/plain;version=0.0.4\r\nAccept-Encoding: gzip\r\n\r\n"
)
INTERVAL_LINE = re.compile(r"(\d\d):(\d\d):(\d\d),(\d{3}) INFO interval (\d+)")


@dataclass
class Results:
    latencies_s: list[float] = field(default_factory=list)  # successful scrapes
    failures: dict[str, int] = field(default_factory=dict)

    def fail(self, kind: str) -> None:
        self.failures[kind] = self.failures.get(kind, 0) + 1


async def scrape_once(port: int, timeout_s: float) -> None:
    reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), timeout_s)
    try:
        writer.write(REQUEST)
        data = await reader.read()  # the server closes after the response
    finally:
        writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    if not head.startswith(b"HTTP/1.") or head.split(b" ", 2)[1] != b"200":
        raise ValueError(f"status {head[:40]!r}")
    m = re.search(rb"(?im)^content-length:\s*(\d+)", head)
    if m and int(m.group(1)) != len(body):
        raise ValueError("short body")


async def scraper(port: int, until: float, args: argparse.Namespace, res: Results) -> None:
    while time.monotonic() < until:
        t0 = time.monotonic()
        try:
            await asyncio.wait_for(scrape_once(port, args.timeout), args.timeout)
        except TimeoutError:
            res.fail("timeout")
        except ConnectionRefusedError:
            res.fail("refused")
        except ConnectionResetError:
            res.fail("reset")
        except (OSError, ValueError) as exc:
            res.fail(type(exc).__name__)
        else:
            res.latencies_s.append(time.monotonic() - t0)
        if args.pause:
            await asyncio.sleep(args.pause)


async def run_scrapers(port: int, args: argparse.Namespace) -> tuple[Results, float]:
    res = Results()
    t0 = time.monotonic()
    until = t0 + args.seconds
    await asyncio.gather(*(scraper(port, until, args, res) for _ in range(args.scrapers)))
    return res, time.monotonic() - t0


def write_host(tmp: Path, n: int, backend: str) -> tuple[Path, dict[str, str]]:
    common = (
        "sample_period: 1\ninterval: 1\ncontroller: {filter: mcckf}\n"
        "metrics: {listen: '127.0.0.1:0'}\nlog_level: info\n"
    )
    cfg = tmp / "host.yaml"
    if backend == "fake":
        doms = "".join(
            f"    guest-{i:04d}: {{vcpus: 1, demand: {{model: constant, pct: {pct}}}}}\n"
            for i, pct in enumerate(10 + i * 37 % 70 for i in range(n))
        )
        cfg.write_text(f"backend: fake\nfake:\n  speedup: 1\n  domains:\n{doms}{common}")
        return cfg, dict(os.environ)
    state = tmp / "state.json"
    domains: list[dict[str, object]] = [
        {"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 20}
    ]
    for i in range(n):
        domains.append(
            {"name": f"guest-{i:04d}", "domid": i + 1, "vcpus": 1, "demand_pct": 10 + i * 37 % 70}
        )
    mockxen.write_state(
        str(state),
        {
            "pools": {"Pool-0": {"sched": "credit2", "cpus": 64}},
            "calls_log": str(tmp / "calls.jsonl"),
            "domains": domains,
        },
    )
    cfg.write_text(
        f"backend: xen\nxen: {{xl: {MOCK_XEN / 'xl'}, xentop: {MOCK_XEN / 'xentop'}}}\n{common}"
    )
    return cfg, {**os.environ, mockxen.STATE_ENV: str(state)}


COUNTERS = (
    "viresad_late_ticks_total",
    "viresad_control_step_duration_seconds_sum",
    "viresad_control_step_duration_seconds_count",
)


def counters(port: int) -> dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as resp:
        text = resp.read().decode()
    out = {}
    for name in COUNTERS:
        m = re.search(rf"^{name} (\S+)$", text, re.M)
        out[name] = float(m.group(1)) if m else float("nan")
    return out


def interval_times(lines: list[str]) -> list[tuple[int, float]]:
    out = []
    for line in lines:
        m = INTERVAL_LINE.search(line)
        if m:
            h, mi, s, ms, k = (int(g) for g in m.groups())
            out.append((k, h * 3600 + mi * 60 + s + ms / 1000))
    return out


def lateness_ms(points: list[tuple[int, float]], interval_s: float) -> list[float]:
    """How late each interval line was against the schedule of the earliest of them."""
    offsets = [t - k * interval_s for k, t in points]
    base = min(offsets)
    return [(o - base) * 1e3 for o in offsets]


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scrapers", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--domains", type=int, default=100)
    ap.add_argument("--backend", choices=("fake", "xen"), default="fake")
    ap.add_argument("--warmup", type=float, default=5.0)
    ap.add_argument("--timeout", type=float, default=10.0)
    ap.add_argument("--pause", type=float, default=0.0, help="seconds between one's scrapes")
    args = ap.parse_args()
    if not (1 <= args.scrapers <= 2000 and 0 < args.seconds <= 600):
        ap.error("--scrapers 1..2000, --seconds up to 600")

    with tempfile.TemporaryDirectory() as tmp_name:
        cfg, env = write_host(Path(tmp_name), args.domains, args.backend)
        where = subprocess.run(
            [sys.executable, "-c", "import viresad; print(viresad.__file__)"],
            env=env,
            cwd=tmp_name,  # not this checkout: the daemon imports viresad from PYTHONPATH
            capture_output=True,
            text=True,
            timeout=30,
        ).stdout.strip()
        print(f"daemon's viresad: {where}")
        proc = subprocess.Popen(
            [sys.executable, "-m", "viresad", "--config", str(cfg)],
            env=env,
            cwd=tmp_name,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        lines: queue.Queue[tuple[float, str]] = queue.Queue()

        def read() -> None:
            assert proc.stderr is not None
            for line in proc.stderr:
                lines.put((time.monotonic(), line.rstrip("\n")))

        threading.Thread(target=read, daemon=True).start()
        try:
            port = None
            deadline = time.monotonic() + 30
            log: list[tuple[float, str]] = []
            while port is None and time.monotonic() < deadline:
                with_time = lines.get(timeout=30)
                log.append(with_time)
                m = re.search(r"metrics on http://[^:]+:(\d+)/metrics", with_time[1])
                port = int(m.group(1)) if m else None
            if port is None:
                raise RuntimeError("the daemon did not start its metrics endpoint")
            time.sleep(args.warmup)
            before = counters(port)
            t_start = time.monotonic()
            res, took_s = asyncio.run(run_scrapers(port, args))
            t_end = time.monotonic()
            time.sleep(1.5)  # the next interval's page carries the counters of the run
            after = counters(port)
            if proc.poll() is not None:
                raise RuntimeError(f"daemon exited with {proc.returncode}")
        finally:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        while not lines.empty():
            log.append(lines.get())

    during = [line for t, line in log if t_start <= t <= t_end]
    late_ms = lateness_ms(interval_times(during), 1.0)
    ok = len(res.latencies_s)
    total = ok + sum(res.failures.values())
    lat = res.latencies_s
    delta = {k: after[k] - before[k] for k in COUNTERS}
    steps = delta["viresad_control_step_duration_seconds_count"]
    step_ms = delta["viresad_control_step_duration_seconds_sum"] / max(steps, 1) * 1e3
    print(
        f"{args.scrapers} scrapers for {took_s:.1f} s, {args.domains} domains "
        f"({args.backend} backend), "
        f"pause {args.pause:g} s, timeout {args.timeout:g} s"
    )
    print(
        f"  scrapes: {total} ({total / took_s:.0f}/s); succeeded {ok} = "
        f"{100 * ok / max(total, 1):.2f} %; failed by kind: {res.failures or 'none'}"
    )
    print(
        f"  latency of successful scrapes ms: p50 {pct(lat, 0.5) * 1e3:.1f}, p90 "
        f"{pct(lat, 0.9) * 1e3:.1f}, p99 {pct(lat, 0.99) * 1e3:.1f}, max {max(lat) * 1e3:.1f}"
        if lat
        else "  no successful scrape"
    )
    print(
        f"  control loop: viresad_late_ticks during the run "
        f"{delta['viresad_late_ticks_total']:g}; mean step {step_ms:.1f} ms over {steps:g} "
        f"steps; interval lines {len(late_ms)}, lateness vs schedule ms p50 "
        f"{pct(late_ms, 0.5):.0f}, max {max(late_ms, default=float('nan')):.0f}"
    )


if __name__ == "__main__":
    main()
