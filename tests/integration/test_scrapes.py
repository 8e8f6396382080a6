"""/metrics of the real daemon process under slow clients, many scrapers, and a stop."""

import contextlib
import gzip
import signal
import socket
import threading
import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families
from support.daemon_proc import DaemonProcess

CONFIG = """\
backend: fake
fake:
  speedup: 20
  domains:
    web: {vcpus: 1, demand: {model: constant, pct: 40}, noise_pct: 0}
metrics: {listen: "127.0.0.1:0"}
"""


@pytest.fixture
def daemon(tmp_path):
    cfg = tmp_path / "host.yaml"
    cfg.write_text(CONFIG)
    d = DaemonProcess(cfg)
    d.wait_metrics_port()
    d.wait_for(r"interval 2: ")
    yield d
    d.stop()


def slow_clients(port: int, n: int) -> list[socket.socket]:
    """Connections that send half a request head and then nothing (slowloris)."""
    out = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=10)
        s.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        out.append(s)
    return out


def test_slowloris_does_not_block_scrapes(daemon):
    slow = slow_clients(daemon.port, 20)
    try:
        for _ in range(5):
            assert 'viresad_domain_cap_cpus{domain="web"}' in daemon.metrics()
        req = urllib.request.Request(
            f"http://127.0.0.1:{daemon.port}/metrics", headers={"Accept-Encoding": "gzip"}
        )
        with urllib.request.urlopen(req, timeout=10) as resp:
            assert resp.headers["Content-Encoding"] == "gzip"
            assert b"viresad_control_intervals_total" in gzip.decompress(resp.read())
    finally:
        for s in slow:
            s.close()


def test_two_hundred_parallel_scrapes_all_get_the_whole_page(daemon):
    results: list[str] = []
    errors: list[BaseException] = []

    def scrape() -> None:
        try:
            results.append(daemon.metrics())
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=scrape) for _ in range(200)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert errors == []
    assert len(results) == 200
    names = [{f.name for f in text_string_to_metric_families(r)} for r in results]
    assert all(n == names[0] for n in names)  # every one the whole page, none cut short
    assert {"viresad_domain_cap_cpus", "viresad_build_info", "viresad_late_ticks"} <= names[0]


def test_sigterm_with_slow_clients_connected_stops_cleanly(daemon):
    slow = slow_clients(daemon.port, 10)
    try:
        daemon.signal(signal.SIGTERM)
        assert daemon.proc.wait(15) == 0
        daemon.wait_for(r"stopped")
        for s in slow:
            s.settimeout(10)
            with contextlib.suppress(ConnectionResetError):  # closed by the server either way
                assert s.recv(1) == b""
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", daemon.port), timeout=10)
    finally:
        for s in slow:
            s.close()
