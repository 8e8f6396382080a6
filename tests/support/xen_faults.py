"""Every fault the Xen tools can produce, injected into the mocks under the real daemon.

Shared by tests/test_reliability_xen.py and benchmarks/reliability.py. For each case the
guest's demand moves to a new level at the moment the fault starts; after the fault clears
the daemon must put the right cap in force again. Every cap call in the mock's log is then
checked against the invariants.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from support.daemon_proc import DaemonProcess
from support.mock_xen import mockxen
from support.paths import MOCK_XEN
from viresad.caps import to_cap

MOCK_DIR = MOCK_XEN

INTERVAL_S = 2
MIN_CAP_CHANGE = 3
WEB = "web 1"
EVIL = "evil $(touch PWNED); 'q' \"x\" ĸ"
LONG = "db;rm -rf ~;" + "x" * 60  # 72 characters
NO_XEN = mockxen.NO_XEN_STDERR
SET = ["-c"]

# (label, faults dict, or a callable that edits the state)
CASES: list[tuple[str, dict]] = [
    ("xl list: exit 1 (no Xen), persistent", {"list": {"exit_code": 1, "stderr": NO_XEN}}),
    ("xl list: garbage", {"list": {"garbage": True}}),
    ("xl list: truncated table", {"list": {"truncate": True}}),
    ("xl list: hangs past its timeout", {"list": {"hang_s": 30}}),
    ("xl list: every 2nd call fails", {"list": {"exit_code": 1, "stderr": NO_XEN, "every": 2}}),
    ("xl cpupool-list: garbage", {"cpupool-list": {"garbage": True}}),
    ("xl cpupool-list: exit 1", {"cpupool-list": {"exit_code": 1, "stderr": NO_XEN}}),
    (
        "xl sched-credit2 -c: exit 1",
        {
            "sched-credit2": {
                "exit_code": 1,
                "stderr": "libxl_domain_sched_params_set failed.\n",
                "match": SET,
            }
        },
    ),
    ("xl sched-credit2 -c: hangs", {"sched-credit2": {"hang_s": 30, "match": SET}}),
    (
        "xl sched-credit2 -c: every 2nd call fails",
        {"sched-credit2": {"exit_code": 1, "stderr": "x\n", "match": SET, "every": 2}},
    ),
    ("xl sched-credit2 -c: garbage, exit 0", {"sched-credit2": {"garbage": True, "match": SET}}),
    ("xl: every subcommand fails", {"*": {"exit_code": 1, "stderr": NO_XEN}}),
    ("xentop: dies", {"xentop": {"die_after_frames": 1, "exit_code": 1}}),
    ("xentop: stalls", {"xentop": {"stall_after_frames": 1, "stall_s": 3600}}),
    ("xentop: partial frame then dies", {"xentop": {"partial_frame_at": 1, "partial_then": "die"}}),
    ("xentop: unparseable row", {"xentop": {"bad_row": True}}),
    ("xentop: garbage row", {"xentop": {"garbage_row": True}}),
    ("xentop: duplicated rows", {"xentop": {"duplicate_rows": True}}),
    ("xentop: row for a domain xl does not know", {"xentop": {"unknown_domain": "ghost"}}),
    ("scheduler: pool switched credit2 -> credit", {"__sched__": {"Pool-0": "credit"}}),
    (
        "scheduler: pools switched to credit2",
        {"__sched__": {"Pool-0": "credit2", "old": "credit2"}},
    ),
]


@dataclass
class CaseResult:
    label: str
    alive: bool
    recovered: bool
    recovery_s: float | None


@dataclass
class FaultRun:
    cases: list[CaseResult] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    cap_calls: int = 0
    log: list[str] = field(default_factory=list)
    metrics_text: str = ""
    exit_code: int | None = None


def _state(tmp: Path) -> dict:
    return {
        "pools": {"Pool-0": {"sched": "credit2", "cpus": 4}, "old": {"sched": "credit", "cpus": 2}},
        "calls_log": str(tmp / "calls.jsonl"),
        "xentop": {"delay_s": 0.25},
        "domains": [
            {"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 30},
            {"name": WEB, "domid": 3, "vcpus": 1, "demand_pct": 40, "cpu_seconds": 10},
            {"name": EVIL, "domid": 4, "vcpus": 1, "demand_pct": 20, "pool": "old"},
            {"name": "backup", "domid": 5, "vcpus": 1, "demand_pct": 50},
            {"name": LONG, "domid": 6, "vcpus": 2, "demand_pct": 25},
            {"name": None, "domid": 9, "demand_pct": 5},
        ],
    }


def _config(tmp: Path) -> Path:
    cfg = tmp / "host.yaml"
    cfg.write_text(
        f"backend: xen\nxen: {{xl: {MOCK_DIR / 'xl'}, xentop: {MOCK_DIR / 'xentop'}, "
        "timeout_s: 2}\n"
        f"sample_period: 1\ninterval: {INTERVAL_S}\n"
        "controller: {filter: last, c: 0.8, a_min: 20, a_max: 100}\n"
        f"exclude: [backup]\nmin_cap_change: {MIN_CAP_CHANGE}\n"
        "metrics: {listen: '127.0.0.1:0'}\n"
    )
    return cfg


def _cap_right(cap: int | None, want: int) -> bool:
    """Right within the configured deadband (min_cap_change: 3)."""
    return cap is not None and abs(cap - want) < MIN_CAP_CHANGE


def _web_cap_in_force(d: DaemonProcess) -> int | None:
    m = re.search(r'viresad_domain_cap_cpus\{domain="web 1"\} ([\d.]+)', d.metrics())
    return None if m is None else round(float(m.group(1)) * 100)


def run_faults(tmp: Path, fault_s: float = 4.0, recover_timeout_s: float = 20.0) -> FaultRun:
    state_path = tmp / "state.json"
    state = _state(tmp)
    mockxen.write_state(str(state_path), state)
    d = DaemonProcess(_config(tmp), env={mockxen.STATE_ENV: str(state_path)})
    run = FaultRun()
    try:
        d.wait_metrics_port()
        web = next(x for x in state["domains"] if x["name"] == WEB)
        _wait(lambda: _cap_right(_web_cap_in_force(d), 50), 20, "initial cap")
        levels = (60, 30, 70, 40)
        for i, (label, faults) in enumerate(CASES):
            level = levels[i % len(levels)]
            want = to_cap(level / 0.8, 20, 100)
            web["demand_pct"] = level
            if "__sched__" in faults:  # the scheduler changes under the daemon's feet
                for pool, sched in faults["__sched__"].items():
                    state["pools"][pool]["sched"] = sched
                state.pop("faults", None)
            else:
                state["faults"] = faults
            mockxen.write_state(str(state_path), state)
            time.sleep(fault_s)
            alive = d.proc.poll() is None
            state.pop("faults", None)
            mockxen.write_state(str(state_path), state)
            t_clear = time.monotonic()
            recovered = _wait(lambda w=want: _cap_right(_web_cap_in_force(d), w), recover_timeout_s)
            took = time.monotonic() - t_clear if recovered else None
            run.cases.append(CaseResult(label, alive, recovered, took))
        run.metrics_text = d.metrics()
    finally:
        run.exit_code = d.stop()
        run.log = d.lines + _drain(d)
    run.violations += _check_calls(state["calls_log"])
    if Path("PWNED").exists() or (tmp / "PWNED").exists():
        run.violations.append("a domain name was executed by a shell")
    return run


def _drain(d: DaemonProcess) -> list[str]:
    lines = []
    while not d._queue.empty():
        lines.append(d._queue.get())
    return lines


def _wait(predicate, timeout_s: float, what: str = "") -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if predicate():
                return True
        except OSError:
            pass
        time.sleep(0.2)
    if what:
        raise AssertionError(f"timed out waiting for {what}")
    return False


def _check_calls(calls_log: str) -> list[str]:
    """Invariants over every cap call the daemon made."""
    bad = []
    allowed = {3, 4, 6}  # never 0 (Domain-0), 5 (excluded) or 9 (no name)
    for argv in mockxen.sched_set_calls(calls_log):
        shape = (
            len(argv) == 6 and argv[1] in ("sched-credit", "sched-credit2")
            and argv[2] == "-d" and argv[4] == "-c"
        )  # fmt: skip
        if not shape or not argv[3].isdigit() or not argv[5].isdigit():
            bad.append(f"malformed call {argv}")
            continue
        domid, cap = int(argv[3]), int(argv[5])
        if domid not in allowed:
            bad.append(f"cap written to domid {domid}: {argv}")
        if not 20 <= cap <= 100:
            bad.append(f"cap {cap} outside [20, 100]: {argv}")
    return bad
