"""The real daemon process on the fake backend: demo, metrics, signals, reload."""

import re
import signal
import time

import pytest
from support.daemon_proc import DaemonProcess

CONFIG = """\
backend: fake
sample_period: {sample_period}
interval: {interval}
fake:
  speedup: {speedup}
  domains:
    web: {{vcpus: 1, demand: {{model: constant, pct: 40}}, noise_pct: 0}}
    db: {{vcpus: 1, demand: {{model: constant, pct: 20}}, noise_pct: 0}}
controller: {{filter: {filter}, c: {c}, guard: "off"}}
metrics: {{listen: "127.0.0.1:0"}}
"""


def config(
    speedup: float, filter: str, c: float, sample_period: float = 1, interval: float = 5
) -> str:
    return CONFIG.format(
        speedup=speedup, filter=filter, c=c, sample_period=sample_period, interval=interval
    )


@pytest.fixture
def daemon(tmp_path):
    started = []

    def start(speedup=20, filter="kalman", c=0.8, sample_period=1, interval=5):
        cfg = tmp_path / "host.yaml"
        cfg.write_text(config(speedup, filter, c, sample_period, interval))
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


def test_sigterm_interrupts_the_sleep(daemon):
    # Real time, 10 s between samples: after "started" the loop sleeps to its first sample.
    d = daemon(speedup=1, sample_period=10, interval=10)
    d.wait_for(r"started")
    t0 = time.monotonic()
    d.signal(signal.SIGTERM)
    assert d.proc.wait(15) == 0
    # Half the sleep: a busy machine's slow exit passes, sleeping it out does not.
    assert time.monotonic() - t0 < 5.0
    d.wait_for(r"stopped")


def test_sighup_reload_invalid_keeps_running_then_valid_applies(daemon):
    d = daemon()
    d.wait_for(r"interval 2: ")
    d.config_path.write_text("controller: {c: 7}\n")
    d.signal(signal.SIGHUP)
    d.wait_for(r"reload rejected, keeping the running config: .*controller\.c")
    d.wait_for(r"interval \d+: .*web usage +40\.0% pred +40\.0% cap +50")
    d.config_path.write_text(config(20, "kalman", 0.5))
    d.signal(signal.SIGHUP)
    d.wait_for(r"configuration reloaded")
    d.wait_for(r"web usage +40\.0% pred +40\.0% cap +80")  # 40 / 0.5
    assert d.proc.poll() is None
    assert d.stop() == 0
