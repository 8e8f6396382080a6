"""The daemon's own CPU (children excluded) and RSS at 10, 100 and 1,000 domains.

    python benchmarks/bench_daemon.py [--warmup 20] [--measure 60]

Runs the real `viresad` process with the xen backend on the mock xl/xentop of
tests/support/mock_xen (sample_period 1 s, interval 5 s, mcckf), lets it converge, then
measures. Targets (issue: daemon): at 1,000 domains under 2 % of one core and under
150 MB RSS.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from support.mock_xen import mockxen
from support.paths import MOCK_XEN as MOCK_DIR


def run(n: int, warmup_s: float, measure_s: float) -> tuple[float, float, float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        state_path = os.path.join(tmp, "state.json")
        domains = [{"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 20}]
        for i in range(n):
            domains.append(
                {
                    "name": f"guest-{i:04d}",
                    "domid": i + 1,
                    "vcpus": 1,
                    "demand_pct": 10 + (i * 37) % 70,
                    "cpu_seconds": 0,
                }
            )
        mockxen.write_state(
            state_path,
            {
                "pools": {"Pool-0": {"sched": "credit2", "cpus": 64}},
                "calls_log": os.path.join(tmp, "calls.jsonl"),
                "domains": domains,
            },
        )
        cfg = Path(tmp) / "host.yaml"
        cfg.write_text(
            f"backend: xen\nxen: {{xl: {MOCK_DIR / 'xl'}, xentop: {MOCK_DIR / 'xentop'}}}\n"
            "sample_period: 1\ninterval: 5\ncontroller: {filter: mcckf}\n"
            "metrics: {listen: '127.0.0.1:0'}\nlog_level: warning\n"
        )
        env = {**os.environ, mockxen.STATE_ENV: state_path}
        proc = subprocess.Popen(
            [sys.executable, "-m", "viresad", "--config", str(cfg)],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            p = psutil.Process(proc.pid)
            time.sleep(warmup_s)
            writes0 = _count_lines(os.path.join(tmp, "calls.jsonl"))
            t0, c0 = time.monotonic(), p.cpu_times()
            time.sleep(measure_s)
            t1, c1 = time.monotonic(), p.cpu_times()
            rss = p.memory_info().rss
            writes = _count_lines(os.path.join(tmp, "calls.jsonl")) - writes0
            if proc.poll() is not None:
                raise RuntimeError(f"daemon exited with {proc.returncode}")
        finally:
            proc.terminate()
            proc.wait(10)
        cpu = (c1.user + c1.system) - (c0.user + c0.system)
        wall = t1 - t0
        return cpu / wall * 100, cpu / (wall / 5) * 1e3, rss / 2**20, writes


def _count_lines(path: str) -> int:
    try:
        with open(path, "rb") as fh:
            return sum(1 for _ in fh)
    except FileNotFoundError:
        return 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warmup", type=float, default=20.0)
    ap.add_argument("--measure", type=float, default=60.0)
    ap.add_argument("--sizes", default="10,100,1000")
    args = ap.parse_args()
    print(
        f"{'domains':>8} {'CPU % of a core':>16} {'CPU ms/interval':>16} {'RSS MB':>8} "
        f"{'xl calls':>9}"
    )
    for n in (int(s) for s in args.sizes.split(",")):
        pct, ms, rss, writes = run(n, args.warmup, args.measure)
        print(f"{n:>8} {pct:>16.2f} {ms:>16.1f} {rss:>8.1f} {writes:>9}")


if __name__ == "__main__":
    main()
