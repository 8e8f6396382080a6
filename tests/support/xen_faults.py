"""Every fault the Xen tools can produce, injected into the mocks under the real daemon.

Shared by tests/integration/test_reliability_xen.py and benchmarks/reliability.py. For each
case the guest's demand moves to a new level at the moment the fault starts; after the fault
clears the daemon must put the right cap in force again. Every cap call in the mock's log is
then checked against the invariants (support.xen_host.check_calls).
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from support.daemon_proc import DaemonProcess, wait_until
from support.mock_xen import mockxen
from support.xen_host import A_MAX, A_MIN, LONG, WEB, MockXenHost, check_calls, config_text
from viresad.caps import to_cap

__all__ = ["CASES", "INTERVAL_S", "LONG", "CaseResult", "FaultRun", "run_faults"]

INTERVAL_S = 2
MIN_CAP_CHANGE = 3  # config_text()'s min_cap_change
NO_XEN = mockxen.NO_XEN_STDERR
SET = ["-c"]

# (label, the state's "faults"; "__sched__" switches pool schedulers instead)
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


def _cap_right(cap: int | None, want: int) -> bool:
    """Right within the configured deadband (min_cap_change)."""
    return cap is not None and abs(cap - want) < MIN_CAP_CHANGE


def _web_cap_in_force(d: DaemonProcess) -> int | None:
    m = re.search(r'viresad_domain_cap_cpus\{domain="web 1"\} ([\d.]+)', d.metrics())
    return None if m is None else round(float(m.group(1)) * 100)


def run_faults(tmp: Path, fault_s: float = 4.0, recover_timeout_s: float = 20.0) -> FaultRun:
    host = MockXenHost(tmp)
    state = host.state
    d = host.daemon(config_text(timeout_s=2, interval=INTERVAL_S))
    run = FaultRun()
    try:
        d.wait_metrics_port()
        web = host.domain(WEB)
        wait_until(lambda: _cap_right(_web_cap_in_force(d), 50), 20, "initial cap")
        levels = (60, 30, 70, 40)
        for i, (label, faults) in enumerate(CASES):
            level = levels[i % len(levels)]
            want = to_cap(level / 0.8, A_MIN, A_MAX)  # c: 0.8
            web["demand_pct"] = level
            if "__sched__" in faults:  # the scheduler changes under the daemon's feet
                for pool, sched in faults["__sched__"].items():
                    state["pools"][pool]["sched"] = sched
                state.pop("faults", None)
            else:
                state["faults"] = faults
            host.write()
            time.sleep(fault_s)
            alive = d.proc.poll() is None
            state.pop("faults", None)
            host.write()
            t_clear = time.monotonic()
            recovered = wait_until(
                lambda w=want: _cap_right(_web_cap_in_force(d), w), recover_timeout_s
            )
            took = time.monotonic() - t_clear if recovered else None
            run.cases.append(CaseResult(label, alive, bool(recovered), took))
        run.metrics_text = d.metrics()
    finally:
        run.exit_code = d.stop()
        run.log = d.lines + d.drain()
    run.violations += check_calls(host.calls_log)
    if Path("PWNED").exists() or (tmp / "PWNED").exists():
        run.violations.append("a domain name was executed by a shell")
    return run
