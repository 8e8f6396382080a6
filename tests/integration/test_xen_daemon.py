"""The real viresad process on the mock xl/xentop: the exact cap calls it makes."""

from __future__ import annotations

import re
import signal
import time
from pathlib import Path

import psutil
import pytest
from support.daemon_proc import DaemonProcess
from support.mock_xen import mockxen
from support.paths import MOCK_XEN

MOCK_DIR = MOCK_XEN

WEB = "web 1"  # a name with a space
EVIL = "evil $(touch PWNED); 'q'"


def config_text(dry_run: bool, on_exit: str) -> str:
    return f"""\
backend: xen
xen:
  xl: {MOCK_DIR / "xl"}
  xentop: {MOCK_DIR / "xentop"}
  timeout_s: 5
sample_period: 1
interval: 1
controller: {{filter: last, c: 0.8, a_min: 20, a_max: 100}}
exclude: [backup]
min_cap_change: 3
dry_run: {str(dry_run).lower()}
on_exit: {on_exit}
metrics: {{listen: "127.0.0.1:0"}}
"""


def state(tmp_path: Path) -> dict:
    return {
        "pools": {"Pool-0": {"sched": "credit2", "cpus": 4}, "old": {"sched": "credit", "cpus": 2}},
        "calls_log": str(tmp_path / "calls.jsonl"),
        "xentop": {"delay_s": 0.25},
        "domains": [
            {"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 30},
            {"name": WEB, "domid": 3, "vcpus": 1, "demand_pct": 40, "cpu_seconds": 10},
            {"name": EVIL, "domid": 4, "vcpus": 1, "demand_pct": 20, "pool": "old", "cap": 70},
            {"name": "backup", "domid": 5, "vcpus": 1, "demand_pct": 50},
            {"name": None, "domid": 9, "demand_pct": 5},
        ],
    }


@pytest.fixture
def xen_host(tmp_path, monkeypatch):
    path = tmp_path / "state.json"
    monkeypatch.setenv(mockxen.STATE_ENV, str(path))
    st = state(tmp_path)
    mockxen.write_state(str(path), st)

    def start(dry_run: bool = False, on_exit: str = "leave") -> DaemonProcess:
        cfg = tmp_path / "host.yaml"
        cfg.write_text(config_text(dry_run, on_exit))
        d = DaemonProcess(cfg, env={mockxen.STATE_ENV: str(path)})
        procs.append(d)
        d.wait_metrics_port()
        return d

    procs: list[DaemonProcess] = []
    host = type("Host", (), {})()
    host.path, host.state, host.start, host.tmp = path, st, start, tmp_path
    host.write = lambda: mockxen.write_state(str(path), st)
    host.sets = lambda: mockxen.sched_set_calls(st["calls_log"])
    yield host
    for d in procs:
        d.stop()


def wait_until(predicate, timeout_s: float = 20.0, what: str = ""):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def cap_calls(sets: list[list[str]]) -> list[tuple[str, int, int]]:
    out = []
    for argv in sets:
        assert argv[0] == "xl" and argv[2] == "-d" and argv[4] == "-c", argv
        out.append((argv[1], int(argv[3]), int(argv[5])))
    return out


def test_daemon_writes_exact_caps_and_follows_domains(xen_host, tmp_path):
    d = xen_host.start()
    want = {("sched-credit2", 3, 50), ("sched-credit", 4, 25)}
    wait_until(lambda: want <= set(cap_calls(xen_host.sets())), what=f"cap calls {want}")
    calls = cap_calls(xen_host.sets())
    # Domain-0, the excluded and the nameless domain are never touched; domids not names
    assert {domid for _, domid, _ in calls} <= {3, 4}
    assert all(20 <= cap <= 100 for _, _, cap in calls)
    assert not (tmp_path / "PWNED").exists() and not Path("PWNED").exists()

    # Converged: no further writes while usage is steady.
    n = len(calls)
    d.wait_for(r"interval \d+: ")
    d.wait_for(r"interval \d+: ")
    d.wait_for(r"interval \d+: ")
    assert len(xen_host.sets()) == n

    text = d.metrics()
    assert 'viresad_domain_cap_cpus{domain="web 1"} 0.5' in text
    assert 'viresad_domain_cap_cpus{domain="backup"}' not in text
    assert 'viresad_domain_cap_cpus{domain="Domain-0"}' not in text

    # Reboot: same name, new domid, counter from 0 -> controlled afresh under the new domid.
    web = next(x for x in xen_host.state["domains"] if x["name"] == WEB)
    web.update(domid=7, cpu_seconds=0, cap=0)
    xen_host.write()
    wait_until(lambda: ("sched-credit2", 7, 50) in cap_calls(xen_host.sets()), what="reboot")
    assert [c for c in cap_calls(xen_host.sets()) if c[1] == 3][-1] == ("sched-credit2", 3, 50)

    # Vanish: the domain's series disappear.
    xen_host.state["domains"] = [x for x in xen_host.state["domains"] if x["domid"] != 4]
    xen_host.write()
    wait_until(lambda: "evil" not in d.metrics(), what="vanished domain dropped from /metrics")

    children = psutil.Process(d.proc.pid).children(recursive=True)
    assert any("xentop" in " ".join(c.cmdline()) for c in children)
    d.signal(signal.SIGTERM)
    assert d.proc.wait(5) == 0
    assert not any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE for c in children)


def test_dry_run_writes_nothing_but_exports(xen_host):
    d = xen_host.start(dry_run=True)
    wait_until(lambda: 'viresad_domain_cap_cpus{domain="web 1"} 0.5' in d.metrics(),
               what="dry-run cap exported")  # fmt: skip
    assert xen_host.sets() == []
    assert re.search(r'viresad_cap_writes_total\{result="dry_run"\} [1-9]', d.metrics())


def test_on_exit_restore_puts_back_caps_found_at_start(xen_host):
    d = xen_host.start(on_exit="restore")
    wait_until(lambda: ("sched-credit", 4, 25) in cap_calls(xen_host.sets()), what="cap 25")
    assert d.stop() == 0
    calls = cap_calls(xen_host.sets())
    # web 1 was uncapped at start (cap 0 again), evil had 70
    assert sorted(calls[-2:]) == [("sched-credit", 4, 70), ("sched-credit2", 3, 0)]
