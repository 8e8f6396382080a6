"""The real daemon process on the fake backend: demo, metrics, signals, reload."""

import re
import signal
import time

import pytest
from support.daemon_proc import DaemonProcess

CONFIG = """\
backend: fake
fake:
  speedup: {speedup}
  domains:
    web: {{vcpus: 1, demand: {{model: constant, pct: 40}}, noise_pct: 0}}
    db: {{vcpus: 1, demand: {{model: constant, pct: 20}}, noise_pct: 0}}
controller: {{filter: {filter}, c: {c}}}
metrics: {{listen: "127.0.0.1:0"}}
"""


@pytest.fixture
def daemon(tmp_path):
    started = []

    def start(speedup=20, filter="kalman", c=0.8):
        cfg = tmp_path / "host.yaml"
        cfg.write_text(CONFIG.format(speedup=speedup, filter=filter, c=c))
        d = DaemonProcess(cfg)
        started.append(d)
        d.config_path = cfg
        d.wait_metrics_port()
        return d

    yield start
    for d in started:
        d.stop()


def test_interval_lines_and_metrics_agree(daemon):
    d = daemon()
    d.wait_for(r"interval 6: ")
    text = d.metrics()
    caps = dict(re.findall(r'viresad_domain_cap_cpus\{domain="(\w+)"\} ([\d.]+)', text))
    assert caps == {"db": "0.25", "web": "0.5"}  # 20 / 0.8 and 40 / 0.8, converged
    line = d.wait_for(r"interval \d+: ").string
    assert re.search(r"db usage +20\.0% pred +20\.0% cap +25", line), line
    assert re.search(r"web usage +40\.0% pred +40\.0% cap +50", line), line
    assert 'viresad_cap_writes_total{result="ok"}' in text


def test_sigterm_stops_within_two_seconds(daemon):
    d = daemon(speedup=1)  # real time: the loop sleeps a whole second between samples
    d.wait_for(r"started")
    t0 = time.monotonic()
    d.signal(signal.SIGTERM)
    assert d.proc.wait(5) == 0
    assert time.monotonic() - t0 < 2.0
    d.wait_for(r"stopped")


def test_sighup_reload_invalid_keeps_running_then_valid_applies(daemon):
    d = daemon()
    d.wait_for(r"interval 2: ")
    d.config_path.write_text("controller: {c: 7}\n")
    d.signal(signal.SIGHUP)
    d.wait_for(r"reload rejected, keeping the running config: .*controller\.c")
    d.wait_for(r"interval \d+: .*web usage +40\.0% pred +40\.0% cap +50")
    d.config_path.write_text(CONFIG.format(speedup=20, filter="kalman", c=0.5))
    d.signal(signal.SIGHUP)
    d.wait_for(r"configuration reloaded")
    d.wait_for(r"web usage +40\.0% pred +40\.0% cap +80")  # 40 / 0.5
    assert d.proc.poll() is None
    assert d.stop() == 0
