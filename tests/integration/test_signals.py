"""Signals at any moment (mid-write included), bad configs at start, and what is written."""

import os
import random
import signal
import subprocess
import sys
import time

from support.daemon_proc import DaemonProcess
from support.mock_xen import mockxen
from support.xen_host import WEB, MockXenHost, check_calls, config_text

from viresad.config import Config

CONFIG = config_text(timeout_s=2)


def test_sighup_and_sigterm_at_random_moments_even_mid_write(tmp_path):
    host = MockXenHost(tmp_path)
    # Every cap write takes effect, then xl lingers 0.7 s: signals land mid-write.
    host.state["faults"] = {"sched-credit2": {"hang_after_s": 0.7, "match": ["-c"]}}
    host.write()
    d = host.daemon(CONFIG)
    rng = random.Random(5)
    web = host.domain(WEB)
    try:
        d.wait_metrics_port()
        d.wait_for(r"interval 2: ")
        for i in range(6):
            web["demand_pct"] = 30 + 10 * i  # a new cap to write every time
            host.write()
            time.sleep(rng.uniform(0.2, 1.2))
            d.signal(signal.SIGHUP)
        d.wait_for(r"configuration reloaded")
        d.wait_for(r"interval \d+: ")
        assert d.proc.poll() is None
        time.sleep(rng.uniform(0.1, 0.9))
        t0 = time.monotonic()
        d.signal(signal.SIGTERM)
        assert d.proc.wait(10) == 0
        # Bounded by the write in flight (xl's 0.7 s here, at most its timeout) plus exit.
        assert time.monotonic() - t0 < 2.0 + 2.0
    finally:
        d.stop()
    assert check_calls(host.calls_log) == []
    assert len(host.set_calls()) >= 3


def test_invalid_config_starts_nothing(tmp_path):
    host = MockXenHost(tmp_path)
    cfg = host.write_config(CONFIG + "controller: {c: 2}\nbogus: 1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "viresad", "--config", str(cfg)],
        capture_output=True,
        text=True,
        timeout=30,
        env={**os.environ, **host.env},
    )
    assert proc.returncode == 2
    assert f"{cfg}:" in proc.stderr and "duplicate key" in proc.stderr
    assert "bogus: unknown key" in proc.stderr
    assert mockxen.read_calls(host.calls_log) == []  # no xl was ever run
    assert "started" not in proc.stderr


def test_metrics_listen_on_loopback_by_default():
    host, _port = Config().metrics.address
    assert host == "127.0.0.1"


def test_daemon_writes_nothing_but_caps(tmp_path):
    work = tmp_path / "cwd"
    work.mkdir()
    cfg = tmp_path / "host.yaml"
    cfg.write_text("backend: fake\nfake: {speedup: 20}\nmetrics: {listen: '127.0.0.1:0'}\n")
    before = (cfg.read_bytes(), cfg.stat().st_mtime_ns)
    proc = subprocess.Popen(
        [sys.executable, "-m", "viresad", "--config", str(cfg)],
        cwd=work,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "TMPDIR": str(work), "HOME": str(work)},
    )
    time.sleep(3)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 0
    assert list(work.iterdir()) == []
    assert (cfg.read_bytes(), cfg.stat().st_mtime_ns) == before


def test_missing_xen_tools_do_not_crash_the_daemon(tmp_path):
    cfg = tmp_path / "host.yaml"
    cfg.write_text(
        f"backend: xen\nxen: {{xl: {tmp_path / 'no-xl'}, xentop: {tmp_path / 'no-xentop'}}}\n"
        "metrics: {listen: '127.0.0.1:0'}\n"
    )
    d = DaemonProcess(cfg)
    try:
        d.wait_metrics_port()
        d.wait_for(r"ERROR list/spawn")
        time.sleep(2.5)
        assert d.proc.poll() is None
        assert 'viresad_backend_errors_total{kind="spawn",operation="list"}' in d.metrics()
    finally:
        assert d.stop() == 0
