"""Stop latency: SIGTERM to process exit of the real daemon on the mock xl/xentop.

Scenarios: an idle host; SIGTERM while a control write hangs in xl; on_exit: restore of 150
domains (left capped by a first instance killed with SIGKILL: their originals in the state
file) with xl at its normal speed, slow (0.3 s per write) and hanging (30 s). Prints, per
scenario, p50 and max of the latency over --repeat runs and how many domains on_exit
restored or left in the state file (finished by the next start or `viresad restore`).

    python benchmarks/bench_stop.py [--repeat 3] [--domains 150]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"
sys.path.insert(0, str(TESTS))

from support.daemon_proc import wait_until  # noqa: E402
from support.mock_xen import mockxen  # noqa: E402
from support.xen_host import MockXenHost, config_text  # noqa: E402

from viresad.state import Entry, Identity, StateStore  # noqa: E402


def _host(tmp: Path) -> tuple[MockXenHost, Path]:
    host = MockXenHost(tmp)
    state_file = tmp / "lib" / "state.json"
    state_file.parent.mkdir()
    return host, state_file


def _seed(host: MockXenHost, state_file: Path, n: int) -> None:
    """n guests capped at 40 by viresad, their originals (0 or 50..89) in the state file."""
    doms = [d for d in host.state["domains"] if d["domid"] == 0]
    entries = []
    for i in range(n):
        doms.append({"name": f"g{i:03d}", "domid": 10 + i, "demand_pct": 20, "cap": 40})
        entries.append(Entry(f"g{i:03d}", 10 + i, 0 if i % 3 == 0 else 50 + i % 40, True))
    host.state["domains"] = doms
    host.write()
    store = StateStore(state_file, Identity.here("xen"))
    store.put(entries)
    store.save()


def _fault(host: MockXenHost, fault: dict) -> None:
    host.state["domains"] = mockxen.read_state(str(host.path))["domains"]  # caps as written
    host.state["faults"] = {"*": {**fault, "match": ["-c"]}}
    host.write()


def _entries(state_file: Path) -> int:
    return len(json.loads(state_file.read_text())["domains"]) if state_file.exists() else 0


def _restore_cli(host: MockXenHost, cfg: str) -> float:
    """`viresad restore` for what on_exit left: seconds it took (it must finish all)."""
    path = host.write_config(cfg)
    env = {**os.environ, **host.env}
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "viresad", "restore", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    if out.returncode != 0:
        raise SystemExit(f"viresad restore failed:\n{out.stderr}")
    return time.monotonic() - t0


def run_once(scenario: str, domains: int) -> tuple[float, int, int, float | None]:
    """One run: (SIGTERM-to-exit seconds, domains restored, domains left in the state,
    seconds `viresad restore` took to finish them, for the plain 150-domain case)."""
    with tempfile.TemporaryDirectory(prefix="bench-stop-") as tmpdir:
        host, state_file = _host(Path(tmpdir))
        many = scenario.startswith("150")
        if many:
            _seed(host, state_file, domains)
        cfg = config_text(timeout_s=5, state_file=str(state_file), on_exit="restore")
        d = host.daemon(cfg)
        try:
            d.wait_for(r"interval 1", timeout_s=120)
            if scenario == "write hangs":
                wait_until(lambda: len(host.set_calls()) >= 3, 60, "caps written")
                _fault(host, {"hang_s": 30})
                host.state["domains"][1]["demand_pct"] = 90  # a new cap to write: it hangs
                host.write()
                time.sleep(2.5)
            elif scenario.endswith("slow xl"):
                _fault(host, {"hang_s": 0.3})
            elif scenario.endswith("hanging xl"):
                _fault(host, {"hang_s": 30})
            before = _entries(state_file)
            t0 = time.monotonic()
            d.signal(signal.SIGTERM)
            d.proc.wait(60)
            elapsed = time.monotonic() - t0
        finally:
            d.stop()
        left = _entries(state_file)
        cli_s = _restore_cli(host, cfg) if scenario == "150 domains" else None
        if cli_s is not None and _entries(state_file):
            raise SystemExit("viresad restore left entries in the state file")
        return elapsed, before - left, left, cli_s


SCENARIOS = (
    "idle, 3 guests",
    "write hangs",
    "150 domains",
    "150 domains, slow xl",
    "150 domains, hanging xl",
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--domains", type=int, default=150)
    ap.add_argument("--only", help="run the scenarios whose name contains this")
    args = ap.parse_args()
    print(f"{'scenario':28} {'p50 s':>7} {'max s':>7} {'restored':>14} {'left':>20}  restore CLI")
    worst = 0.0
    for name in SCENARIOS:
        if args.only and args.only not in name:
            continue
        runs = [run_once(name, args.domains) for _ in range(args.repeat)]
        lat = [r[0] for r in runs]
        worst = max(worst, *lat)
        restored = "/".join(str(r[1]) for r in runs)
        left = "/".join(str(r[2]) for r in runs)
        cli = "/".join(f"{r[3]:.1f} s" for r in runs if r[3] is not None)
        label = name.replace("150", str(args.domains))
        p50, top = statistics.median(lat), max(lat)
        print(f"{label:28} {p50:7.2f} {top:7.2f} {restored:>14} {left:>20}  {cli}", flush=True)
    print(f"worst stop latency: {worst:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
