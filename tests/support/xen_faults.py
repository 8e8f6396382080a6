"""Every fault the Xen tools can produce, injected into the mocks under the real daemon.

Shared by tests/integration/test_reliability_xen.py and benchmarks/reliability.py. For each
case the guest's demand moves to a new level at the moment the fault starts; after the fault
clears the daemon must put the right cap in force again. Every cap call in the mock's log is
then checked against the invariants (support.xen_host.check_calls).
"""

from __future__ import annotations

import math
import os
import re
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from support.daemon_proc import DaemonProcess, wait_until
from support.mock_xen import mockxen
from support.xen_host import A_MAX, A_MIN, LONG, WEB, MockXenHost, check_calls, config_text
from viresad.caps import to_cap

__all__ = [
    "BAD_RELOADS",
    "CASES",
    "INTERVAL_S",
    "LONG",
    "NEWLINE_DOMAIN",
    "BadInputRun",
    "CaseResult",
    "FaultRun",
    "run_bad_inputs",
    "run_faults",
]

INTERVAL_S = 2
MIN_CAP_CHANGE = 3  # config_text()'s min_cap_change
NO_XEN = mockxen.NO_XEN_STDERR
SET = ["-c"]

# A guest whose name holds a newline (xl prints it verbatim: two lines, one malformed),
# domid 7: never controlled (check_calls refuses any write to it)
NEWLINE_DOMAIN = {"name": "odd\nrow", "domid": 7, "vcpus": 1, "demand_pct": 30}
ABSURD_PCT = "1" * 400 + ".0"  # xentop's CPU(%) cell: float() makes it inf

# (label, the state's "faults"; "__sched__" switches pool schedulers instead, "__domains__"
# adds those domains while the fault lasts)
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
    (
        "xentop: a 400-digit CPU% for another guest",
        {"xentop": {"cpu_pct_text": {"name": LONG, "text": ABSURD_PCT}}},
    ),
    ("xl list: a guest's name holds a newline", {"__domains__": [NEWLINE_DOMAIN]}),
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


def _errors_counted(d: DaemonProcess) -> float:
    """Every viresad_backend_errors_total series added up (0 before the first error; NaN,
    which compares false, while /metrics does not answer)."""
    try:
        text = d.metrics()
    except OSError:
        return math.nan
    series = re.findall(r"^viresad_backend_errors_total\{[^}]*\} (\S+)$", text, re.M)
    return sum(float(v) for v in series)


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
            errors_before = _errors_counted(d)
            web["demand_pct"] = level
            added = [dict(dom) for dom in faults.get("__domains__", [])]
            state["domains"] += added
            if "__sched__" in faults:  # the scheduler changes under the daemon's feet
                for pool, sched in faults["__sched__"].items():
                    state["pools"][pool]["sched"] = sched
                state.pop("faults", None)
            elif not added:
                state["faults"] = faults
            host.write()
            time.sleep(fault_s)
            if "faults" in state:  # a loaded machine may take longer to meet the fault once
                wait_until(lambda before=errors_before: _errors_counted(d) > before, 2 * fault_s)
            alive = d.proc.poll() is None
            state.pop("faults", None)
            state["domains"] = [dom for dom in state["domains"] if dom not in added]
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


# --- one bad input never stops control of the others (issue 12) ---------------------------

_BOMB = "a: &a ['lol','lol','lol','lol','lol','lol','lol','lol','lol']\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{','.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(8)
)
# config files a SIGHUP once ended the daemon on (or could hang it with): label, contents
# (None: a FIFO in the file's place)
BAD_RELOADS: list[tuple[str, bytes | None]] = [
    ("alias bomb", _BOMB.encode()),
    ("!!int of an empty string", b"controller: {p0: !!int ''}\n"),
    ("a number of 400 digits", b"controller: {p0: " + b"9" * 400 + b"}\n"),
    ("a string where the port belongs", "metrics: {listen: 'x:\u00b2'}\n".encode()),
    ("a timestamp that is no date", b"interval: 2020-13-45\n"),
    ("nesting 10000 deep", b"a: " + b"[" * 10000 + b"]" * 10000 + b"\n"),
    ("binary garbage", bytes(range(256)) * 8),
    ("a FIFO", None),
]


@dataclass
class BadInputRun:
    cases: list[CaseResult] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    long_caps: list[int | None] = field(default_factory=list)  # LONG's cap after each case
    metrics_text: str = ""
    log: list[str] = field(default_factory=list)
    exit_code: int | None = None


def _cap_in_force(d: DaemonProcess, name: str) -> int | None:
    label = re.escape(name)  # a name without quotes or backslashes (LONG)
    m = re.search(rf'viresad_domain_cap_cpus\{{domain="{label}"\}} ([\d.]+)', d.metrics())
    return None if m is None else round(float(m.group(1)) * 100)


def _counted(d: DaemonProcess, series: str) -> bool:
    m = re.search(re.escape(series) + r" ([\d.e+]+)", d.metrics())
    return m is not None and float(m.group(1)) > 0


def _reloads(d: DaemonProcess, result: str) -> float:
    m = re.search(rf'viresad_config_reloads_total\{{result="{result}"\}} ([\d.]+)', d.metrics())
    return 0.0 if m is None else float(m.group(1))


def run_bad_inputs(tmp: Path, timeout_s: float = 20.0) -> BadInputRun:
    """While one input is bad (one guest's absurd CPU%, an `xl list` row that does not
    parse, a reload of a file that crashed the validator), the OTHER guests stay
    controlled: web's demand moves and its cap must follow *during* the fault."""
    host = MockXenHost(tmp)
    state = host.state
    text = config_text(timeout_s=2, interval=INTERVAL_S)
    d = host.daemon(text)
    config = tmp / "host.yaml"
    run = BadInputRun()
    levels = iter([60, 30, 70, 40] * 8)

    def controlled(label: str, during: Callable[[], None], seen: str = "") -> None:
        """Make the input bad (`during`), wait until the daemon has met it (the series
        `seen` counts), then move web's demand: its cap must follow."""
        during()
        host.write()
        if seen:
            wait_until(lambda: _counted(d, seen), timeout_s, f"{label}: {seen} counted")
        level = next(levels)
        want = to_cap(level / 0.8, A_MIN, A_MAX)
        host.domain(WEB)["demand_pct"] = level
        host.write()
        t0 = time.monotonic()
        ok = wait_until(lambda: _cap_right(_web_cap_in_force(d), want), timeout_s)
        took = time.monotonic() - t0 if ok else None
        run.cases.append(CaseResult(label, d.proc.poll() is None, bool(ok), took))
        run.long_caps.append(_cap_in_force(d, LONG))

    try:
        d.wait_metrics_port()
        wait_until(lambda: _cap_right(_web_cap_in_force(d), 50), 20, "initial cap")
        wait_until(lambda: _cap_in_force(d, LONG), 20, "LONG capped")
        run.long_caps.append(_cap_in_force(d, LONG))

        absurd = {"xentop": {"cpu_pct_text": {"name": LONG, "text": ABSURD_PCT}}}
        controlled(
            "xentop: a 400-digit CPU% for another guest",
            lambda: state.update(faults=absurd),
            'viresad_samples_rejected_total{reason="not_finite"}',
        )
        state.pop("faults")

        controlled(
            "xl list: a guest's name holds a newline",
            lambda: state["domains"].append(dict(NEWLINE_DOMAIN)),
            'viresad_backend_errors_total{kind="bad_row",operation="list"}',
        )
        state["domains"].remove(NEWLINE_DOMAIN)

        for label, data in BAD_RELOADS:
            before = _reloads(d, "invalid")

            def reload(data: bytes | None = data, before: float = before) -> None:
                config.unlink()
                if data is None:
                    os.mkfifo(config)
                else:
                    config.write_bytes(data)
                d.signal(signal.SIGHUP)
                wait_until(lambda: _reloads(d, "invalid") > before, timeout_s, "invalid reload")

            controlled(f"reload: {label}", reload)

        def good_again() -> None:
            config.unlink()
            config.write_text(text)
            d.signal(signal.SIGHUP)
            wait_until(lambda: _reloads(d, "ok") >= 1, timeout_s, "the good file reloaded")

        controlled("reload: the good file again", good_again)
        run.metrics_text = d.metrics()
    finally:
        run.exit_code = d.stop()
        run.log = d.lines + d.drain()
    run.violations += check_calls(host.calls_log)
    return run
