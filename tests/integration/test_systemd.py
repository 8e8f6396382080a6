"""sd_notify: READY, WATCHDOG after every interval, none while the loop is stuck, STOPPING."""

import itertools
import socket
import time

import pytest
from support.daemon_proc import DaemonProcess
from support.xen_host import MockXenHost, config_text

from viresad.sdnotify import Notifier


class NotifySocket:
    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []

    def collect(self, seconds: float) -> list[str]:
        end = time.monotonic() + seconds
        got = []
        while time.monotonic() < end:
            try:
                data = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            self.messages.append((time.monotonic(), data))
            got.append(data)
        return got

    def collect_until(self, message: str, count: int, timeout_s: float) -> int:
        """Collect until `count` copies of `message` arrived (or time ran out)."""
        end = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < end and seen < count:
            seen += self.collect(0.2).count(message)
        return seen

    def close(self):
        self.sock.close()


@pytest.fixture
def notify(tmp_path):
    ns = NotifySocket(tmp_path / "notify.sock")
    yield ns
    ns.close()


def test_notifier_protocol(notify):
    n = Notifier({"NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "4000000"})
    assert n.enabled and n.watchdog_s == 4.0
    assert n.ready("up") and n.watchdog() and n.stopping()
    assert notify.collect(0.3) == ["READY=1\nSTATUS=up", "WATCHDOG=1", "STOPPING=1"]
    assert Notifier({}).enabled is False and Notifier({}).ready() is False
    other = Notifier({"WATCHDOG_USEC": "10", "WATCHDOG_PID": "1"})  # not our pid
    assert other.watchdog_s is None


def test_daemon_notifies_and_watchdog_stops_while_stuck(tmp_path, notify):
    host = MockXenHost(tmp_path)
    cfg = host.write_config(config_text(timeout_s=8, metrics={"listen": ""}))
    env = {**host.env, "NOTIFY_SOCKET": notify.path, "WATCHDOG_USEC": "30000000"}
    d = DaemonProcess(cfg, env=env)
    try:
        assert notify.collect_until("WATCHDOG=1", 2, timeout_s=20) == 2
        assert notify.messages[0][1].startswith("READY=1")
        # Every xl call now hangs (up to its 8 s timeout): the loop is stuck in a call.
        host.state["faults"] = {"*": {"hang_s": 60}}
        host.write()
        t_fault = time.monotonic()
        notify.collect(12)  # the mapping refresh (every 5 s) runs into the 8-s hang
        t_end = time.monotonic()
        pings = [t for t, m in notify.messages if m == "WATCHDOG=1" and t >= t_fault]
        marks = [t_fault, *pings, t_end]
        gaps = [b - a for a, b in itertools.pairwise(marks)]
        assert max(gaps) >= 5.0, gaps  # no ping while the loop waited on xl
        host.state.pop("faults")
        host.write()
        # fed again once it recovered
        assert notify.collect_until("WATCHDOG=1", 3, timeout_s=20) == 3
        assert d.stop() == 0
        notify.collect(0.5)
        assert "STOPPING=1" in [m for _, m in notify.messages]
    finally:
        d.stop()
