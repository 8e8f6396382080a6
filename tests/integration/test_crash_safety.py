"""What an operator had is never lost: the real daemon on the mock xl/xentop, killed with
SIGKILL and restarted, a corrupt state file, an xl that says yes and does nothing, a cap
changed by hand, a stop while xl hangs, and `viresad restore` for 150 domains."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from support.daemon_proc import DaemonProcess, wait_until
from support.mock_xen import mockxen
from support.xen_host import EVIL, LONG, WEB, MockXenHost, config_text

from viresad.state import Entry, Identity, StateStore

WEB_CAP_AT_START = 70  # web 1 is capped by the operator; the long name is uncapped (0)
DOMID = {WEB: 3, EVIL: 4, LONG: 6}


class Host(MockXenHost):
    def __init__(self, tmp: Path) -> None:
        super().__init__(tmp)
        self.domain(WEB)["cap"] = WEB_CAP_AT_START
        self.write()
        self.state_file = tmp / "lib" / "state.json"
        self.state_file.parent.mkdir()
        self.procs: list[DaemonProcess] = []

    def config(self, **settings: object) -> str:
        return config_text(timeout_s=2, state_file=str(self.state_file), **settings)

    def start(self, **settings: object) -> DaemonProcess:
        d = self.daemon(self.config(**settings))
        self.procs.append(d)
        d.wait_metrics_port()
        return d

    def caps(self) -> dict[str, int]:
        """The caps in force now (the mock's state file, as xl left it)."""
        state = mockxen.read_state(str(self.path))
        return {d["name"]: int(d.get("cap", 0)) for d in state["domains"] if d["name"]}

    def edit(self, name: str, **values: object) -> None:
        """Change one domain as an operator would, on the file xl writes (not a stale copy)."""
        lock = os.open(str(self.path) + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
            state = mockxen.read_state(str(self.path))
            next(d for d in state["domains"] if d["name"] == name).update(values)
            mockxen.write_state(str(self.path), state)
        finally:
            os.close(lock)

    def written(self, domid: int) -> list[int]:
        return [int(a[5]) for a in self.set_calls() if int(a[3]) == domid]

    def entries(self) -> dict[str, Entry]:
        doc = json.loads(self.state_file.read_text())
        return {e["name"]: Entry(**e) for e in doc["domains"]}


@pytest.fixture
def host(tmp_path):
    h = Host(tmp_path)
    yield h
    for d in h.procs:
        d.stop()


def log_lines(d: DaemonProcess) -> list[str]:
    d.lines.extend(d.drain())
    return d.lines


def mismatches(d: DaemonProcess) -> float:
    for line in d.metrics().splitlines():
        if line.startswith("viresad_cap_mismatches_total "):
            return float(line.split()[1])
    return 0.0


def test_kill_9_then_restart_then_restore_gives_back_the_original_caps(host):
    first = host.start(on_exit="restore")
    wait_until(lambda: all(host.written(DOMID[n]) for n in (WEB, LONG, EVIL)), what="caps written")
    # Saved before the first write: the operator's caps, not viresad's.
    entries = host.entries()
    assert entries[WEB].original_pct == WEB_CAP_AT_START
    assert entries[LONG].original_pct == 0 and entries[EVIL].original_pct == 70
    first.proc.kill()  # SIGKILL: no on_exit
    first.proc.wait(10)
    assert host.caps()[WEB] != WEB_CAP_AT_START  # viresad's cap is in force now
    second = host.start(on_exit="restore")
    second.wait_for(r"interval 2: ")
    assert second.stop() == 0
    caps = host.caps()
    assert (caps[WEB], caps[LONG], caps[EVIL]) == (WEB_CAP_AT_START, 0, 70)
    assert host.entries() == {}  # a complete restore clears the state
    assert any("on_exit restore: 3 of 3 domain(s) done" in line for line in log_lines(second))


def test_a_corrupt_state_file_is_set_aside_and_control_goes_on(host):
    host.state_file.write_text('{"schema": "viresad-state", "version": 1, "domains": [')
    d = host.start()
    rx = re.compile(r"state file .* is not trusted .*renamed to .*state\.json\.corrupt-")
    assert any(rx.search(line) for line in log_lines(d))  # logged before the metrics line
    wait_until(lambda: host.written(DOMID[WEB]), what="web capped")
    assert d.stop() == 0
    aside = list(host.state_file.parent.glob("state.json.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_text().endswith('"domains": [')
    assert host.entries()[WEB].original_pct == WEB_CAP_AT_START  # a fresh, valid file


def test_a_cap_xl_did_not_apply_is_read_back_counted_and_written_again(host):
    # The first cap write for web 1 exits 0 and changes nothing.
    host.state["faults"] = {
        "sched-credit2": {"exit_code": 0, "match": ["-d", "3", "-c"], "times": 1}
    }
    host.write()
    d = host.start()
    wait_until(lambda: len(host.written(DOMID[WEB])) >= 2, timeout_s=40, what="web re-written")
    assert host.caps()[WEB] == host.written(DOMID[WEB])[-1]  # in force at last
    assert mismatches(d) >= 1
    assert any("differ from viresad's writes: web 1 (domid 3)" in line for line in log_lines(d))


def test_with_respect_manual_caps_a_manual_uncap_wins(host):
    d = host.start(respect_manual_caps=True, on_exit="restore")
    wait_until(lambda: host.written(DOMID[WEB]), what="web capped")
    # An uncap before a read-back (every 5 s) confirmed viresad's write looks like a failed
    # write and is undone: the operator leaves viresad's cap for two read-back periods, then
    # uncaps, and insists if a loaded machine's read-back came late.
    deadline = time.monotonic() + 90
    while not any("web 1: cap changed to 0 by someone else" in x for x in log_lines(d)):
        assert time.monotonic() < deadline, "the manual uncap was never respected"
        if host.caps()[WEB] != 0:
            time.sleep(11)
            host.edit(WEB, cap=0)
        time.sleep(0.5)
    writes = len(host.written(DOMID[WEB]))
    host.edit(WEB, demand_pct=80)  # would move viresad's cap
    d.wait_for(r"interval \d+: ")
    d.wait_for(r"interval \d+: ")
    assert len(host.written(DOMID[WEB])) == writes and host.caps()[WEB] == 0
    assert d.stop() == 0
    assert host.caps()[WEB] == 0  # on_exit keeps the operator's cap
    assert host.caps()[LONG] == 0  # and restores the others


def test_sigterm_while_xl_hangs_exits_within_the_budget_and_keeps_the_state(host):
    d = host.start(on_exit="restore")
    wait_until(lambda: all(host.written(DOMID[n]) for n in (WEB, LONG)), what="caps written")
    d.wait_for(r"interval \d+: ")
    host.state["faults"] = {"*": {"hang_s": 30, "match": ["-c"]}}  # every cap write hangs
    host.state["domains"] = mockxen.read_state(str(host.path))["domains"]
    host.write()
    host.edit(WEB, demand_pct=90)  # a write to make, which hangs
    time.sleep(2.5)
    t0 = time.monotonic()
    d.signal(signal.SIGTERM)
    assert d.proc.wait(15) == 0
    elapsed = time.monotonic() - t0
    assert elapsed < 5.0, elapsed  # generous: benchmarks/bench_stop.py measures it
    assert {WEB, LONG} <= set(host.entries())  # not restored: left for the next start


def seeded_host(host: Host, n: int) -> dict[str, int]:
    """`n` guests with viresad's caps (40) in force and their originals in the state file,
    as a first instance killed with SIGKILL leaves them."""
    originals = {}
    doms = [d for d in host.state["domains"] if d["domid"] == 0]
    for i in range(n):
        name = f"g{i:03d}"
        originals[name] = 0 if i % 3 == 0 else 50 + i % 40
        doms.append({"name": name, "domid": 10 + i, "demand_pct": 20, "cap": 40})
    host.state["domains"] = doms
    host.write()
    store = StateStore(host.state_file, Identity.here("xen"))
    store.put(Entry(name, 10 + i, originals[name], True) for i, name in enumerate(originals))
    assert store.save()
    return originals


def run_cli(host: Host, *args: str) -> subprocess.CompletedProcess[str]:
    cfg = host.write_config(host.config(on_exit="restore"))
    return subprocess.run(
        [sys.executable, "-m", "viresad", *args, "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **host.env},
    )


def test_150_domains_stop_on_time_and_viresad_restore_finishes(host):
    originals = seeded_host(host, 150)
    d = host.start(on_exit="restore")
    d.wait_for(r"interval 1")
    t0 = time.monotonic()
    d.signal(signal.SIGTERM)
    assert d.proc.wait(15) == 0
    assert time.monotonic() - t0 < 5.0
    left = host.entries()
    caps = host.caps()
    restored = [n for n in originals if n not in left]
    assert all(caps[n] == originals[n] for n in restored)
    # What did not fit in the stop budget is finished from the command line.
    out = run_cli(host, "restore")
    assert out.returncode == 0, out.stderr
    assert host.entries() == {}
    caps = host.caps()
    assert {n: caps[n] for n in originals} == originals
    assert run_cli(host, "restore").stdout.strip().endswith("nothing to do")


def test_viresad_uncap_reports_each_domain_it_could_not_write(host):
    seeded_host(host, 3)
    host.state["faults"] = {"*": {"exit_code": 1, "stderr": "boom\n", "match": ["-d", "11"]}}
    host.write()
    out = run_cli(host, "uncap")
    assert out.returncode == 1
    assert "uncap: g001 (domid 11):" in out.stderr and "boom" in out.stderr
    assert set(host.entries()) == {"g001"}  # the one not done stays
    caps = host.caps()
    assert (caps["g000"], caps["g001"], caps["g002"]) == (0, 40, 0)


def test_viresad_restore_refuses_while_the_daemon_runs(host):
    seeded_host(host, 2)
    host.start(on_exit="leave")
    out = run_cli(host, "restore")
    assert out.returncode == 1 and "viresad is running" in out.stderr


def test_viresad_restore_on_a_corrupt_state_file_fails_and_sets_it_aside(host):
    host.state_file.write_text("{truncated")
    out = run_cli(host, "restore")
    assert out.returncode == 1 and "not trusted" in out.stderr and "nothing done" in out.stderr
    assert list(host.state_file.parent.glob("state.json.corrupt-*"))


def test_a_second_daemon_on_the_same_state_file_exits_1_and_the_first_keeps_control(host):
    first = host.start(on_exit="restore")
    first.wait_for(r"interval 1")
    second = host.daemon(host.config(on_exit="restore"))
    host.procs.append(second)
    assert second.proc.wait(30) == 1
    line = second.wait_for(r"locked by another viresad process \(pid (\d+)\)")
    assert int(line.group(1)) == first.proc.pid
    assert first.proc.poll() is None
