"""The real viresad process on the mock xl/xentop: the exact cap calls it makes."""

from __future__ import annotations

import re
import signal
from pathlib import Path

import psutil
import pytest
from support.daemon_proc import DaemonProcess, wait_until
from support.xen_host import CONTROLLED_DOMIDS, EVIL_CAP_AT_START, WEB, MockXenHost, config_text


class Host(MockXenHost):
    def __init__(self, tmp: Path) -> None:
        super().__init__(tmp)
        self.procs: list[DaemonProcess] = []

    def start(self, dry_run: bool = False, on_exit: str = "leave") -> DaemonProcess:
        d = self.daemon(config_text(dry_run=dry_run, on_exit=on_exit))
        self.procs.append(d)
        d.wait_metrics_port()
        return d


@pytest.fixture
def xen_host(tmp_path):
    host = Host(tmp_path)
    yield host
    for d in host.procs:
        d.stop()


# (scheduler command, domid, cap) the daemon writes for the demands of host_state()
CONVERGED = {("sched-credit2", 3, 50), ("sched-credit", 4, 25), ("sched-credit2", 6, 31)}


def cap_calls(sets: list[list[str]]) -> list[tuple[str, int, int]]:
    out = []
    for argv in sets:
        assert argv[0] == "xl" and argv[2] == "-d" and argv[4] == "-c", argv
        out.append((argv[1], int(argv[3]), int(argv[5])))
    return out


def test_daemon_writes_exact_caps_and_follows_domains(xen_host, tmp_path):
    d = xen_host.start()
    wait_until(lambda: set(cap_calls(xen_host.set_calls())) >= CONVERGED, what=f"{CONVERGED}")
    calls = cap_calls(xen_host.set_calls())
    # Domain-0, the excluded and the nameless domain are never touched; domids not names
    assert {domid for _, domid, _ in calls} <= CONTROLLED_DOMIDS
    assert all(20 <= cap <= 100 for _, _, cap in calls)
    assert not (tmp_path / "PWNED").exists() and not Path("PWNED").exists()

    # Converged: no further writes while usage is steady.
    n = len(calls)
    d.wait_for(r"interval \d+: ")
    d.wait_for(r"interval \d+: ")
    d.wait_for(r"interval \d+: ")
    assert len(xen_host.set_calls()) == n

    text = d.metrics()
    assert 'viresad_domain_cap_cpus{domain="web 1"} 0.5' in text
    assert 'viresad_domain_cap_cpus{domain="backup"}' not in text
    assert 'viresad_domain_cap_cpus{domain="Domain-0"}' not in text

    # Reboot: same name, new domid, counter from 0 -> controlled afresh under the new domid.
    web = xen_host.domain(WEB)
    web.update(domid=7, cpu_seconds=0, cap=0)
    xen_host.write()
    wait_until(lambda: ("sched-credit2", 7, 50) in cap_calls(xen_host.set_calls()), what="reboot")
    assert [c for c in cap_calls(xen_host.set_calls()) if c[1] == 3][-1] == ("sched-credit2", 3, 50)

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
    exported = 'viresad_domain_cap_cpus{domain="web 1"} 0.5'
    wait_until(lambda: exported in d.metrics(), what="dry-run cap exported")
    assert xen_host.set_calls() == []
    assert re.search(r'viresad_cap_writes_total\{result="dry_run"\} [1-9]', d.metrics())


def test_on_exit_restore_puts_back_caps_found_at_start(xen_host):
    d = xen_host.start(on_exit="restore")
    wait_until(lambda: set(cap_calls(xen_host.set_calls())) >= CONVERGED, what=f"{CONVERGED}")
    assert d.stop() == 0
    calls = cap_calls(xen_host.set_calls())
    # web 1 and the long name were uncapped at start (cap 0 again), evil had its cap
    assert sorted(calls[-3:]) == [
        ("sched-credit", 4, EVIL_CAP_AT_START),
        ("sched-credit2", 3, 0),
        ("sched-credit2", 6, 0),
    ]
