"""The /metrics server: the pre-rendered page, the request handling, and the bounds."""

from __future__ import annotations

import gzip
import logging
import socket
import threading
import time
from collections.abc import Iterator

import pytest
import test_metrics
from prometheus_client import CollectorRegistry
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from support.daemon_proc import wait_until

from viresad import __version__
from viresad.exposition import (
    MAX_AGE_S,
    ExpositionServer,
    Limits,
    Renderer,
    parse_head,
    start_server,
)
from viresad.metrics import DomainStatus, Metrics, Snapshot, serve


def http(port: int, request: bytes, timeout_s: float = 10.0) -> tuple[bytes, bytes]:
    """Send a raw request, read to EOF: (head, body)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(request)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return head, body


def get(port: int, path: str = "/metrics", *headers: str, method: str = "GET"):
    lines = [f"{method} {path} HTTP/1.1", "Host: localhost", *headers]
    return http(port, ("\r\n".join(lines) + "\r\n\r\n").encode())


def header(head: bytes, name: str) -> str | None:
    for line in head.decode().split("\r\n")[1:]:
        key, _, value = line.partition(":")
        if key.lower() == name.lower():
            return value.strip()
    return None


class Counting(Collector):
    def __init__(self) -> None:
        self.calls = 0
        self.fail = False

    def collect(self) -> Iterator[GaugeMetricFamily]:
        self.calls += 1
        if self.fail:
            raise RuntimeError("collector broke")
        yield GaugeMetricFamily("viresad_test_collects", "Times collected.", value=self.calls)


@pytest.fixture
def server():
    started: list[ExpositionServer] = []

    def start(
        registry: CollectorRegistry | None = None, max_age_s: float = MAX_AGE_S, **limits: float
    ) -> ExpositionServer:
        srv = start_server(
            registry or CollectorRegistry(), "127.0.0.1", 0, max_age_s, Limits(**limits)
        )
        started.append(srv)
        return srv

    yield start
    for srv in started:
        srv.shutdown()


def test_served_page_is_the_golden_text(monkeypatch):
    """test_metrics.render() builds the golden registry; here its text comes over HTTP."""

    def over_http(registry: CollectorRegistry) -> bytes:
        srv = start_server(registry, "127.0.0.1", 0)
        try:
            head, body = get(srv.server_port)
            zhead, zbody = get(srv.server_port, "/metrics", "Accept-Encoding: gzip")
        finally:
            srv.shutdown()
        assert head.startswith(b"HTTP/1.1 200 ")
        assert header(head, "Content-Type") == "text/plain; version=0.0.4; charset=utf-8"
        assert header(head, "Content-Encoding") is None
        assert header(zhead, "Content-Encoding") == "gzip"
        assert gzip.decompress(zbody) == body
        return body

    monkeypatch.setattr(test_metrics, "generate_latest", over_http)
    assert test_metrics.render() == test_metrics.GOLDEN.read_text()


def test_scrapes_share_one_render_and_never_walk_the_collectors(server):
    counting = Counting()
    registry = CollectorRegistry()
    registry.register(counting)
    srv = server(registry, max_age_s=3600)
    collects = counting.calls
    for _ in range(20):
        assert get(srv.server_port)[0].startswith(b"HTTP/1.1 200")
    assert counting.calls == collects  # 20 scrapes of a fresh page: no walk of the collectors
    srv.renderer.poke()  # a snapshot published: the page is stale
    pages: list[bytes] = []
    scrapers = [
        threading.Thread(target=lambda: pages.append(get(srv.server_port)[1])) for _ in range(20)
    ]
    for t in scrapers:
        t.start()
    for t in scrapers:
        t.join(30)
    assert counting.calls == collects + 1  # 20 parallel scrapes, one render
    assert len(pages) == 20 and all(b"viresad_test_collects 2.0" in p for p in pages)


def test_a_page_older_than_max_age_is_rendered_anew(server):
    counting = Counting()
    registry = CollectorRegistry()
    registry.register(counting)
    srv = server(registry, max_age_s=0.05)
    wait_until(lambda: not srv.renderer.fresh(), 10, "the page to age")
    assert b"viresad_test_collects 2.0" in get(srv.server_port)[1]


def test_a_published_snapshot_is_served():
    metrics = Metrics(process=False)
    srv, thread = serve(metrics, "127.0.0.1", 0)
    try:
        assert thread is srv.thread and thread.is_alive()
        assert b'domain="web"' not in get(srv.server_port)[1]
        metrics.publish(Snapshot(1, 5.0, (DomainStatus("web", 3, "kalman", 40.0, 41.0, 51, 0.9),)))
        wait_until(lambda: b'cap_cpus{domain="web"} 0.51' in get(srv.server_port)[1], 10, "page")
    finally:
        srv.shutdown()


def test_a_failing_collector_keeps_the_last_good_page(caplog):
    counting = Counting()
    registry = CollectorRegistry()
    registry.register(counting)
    renderer = Renderer(registry)
    good = renderer.page
    counting.fail = True
    with caplog.at_level(logging.ERROR, "viresad.exposition"):
        assert renderer.render_now() is good
        assert renderer.render_now() is good
    assert [r.message for r in caplog.records].count(
        "rendering /metrics failed; serving the last good page"
    ) == 1  # once a minute


def test_a_collector_failing_from_the_start_gives_503_until_it_renders(caplog):
    counting = Counting()
    counting.fail = True
    registry = CollectorRegistry()
    registry.register(counting)
    with caplog.at_level(logging.ERROR, "viresad.exposition"):
        srv = start_server(registry, "127.0.0.1", 0)  # the daemon starts all the same
    try:
        head, body = get(srv.server_port)
        assert head.startswith(b"HTTP/1.1 503 ") and b"rendering them failed" in body
        head, body = get(srv.server_port, "/metrics", "Accept-Encoding: gzip")
        assert head.startswith(b"HTTP/1.1 503 ") and header(head, "Content-Encoding") is None
        counting.fail = False
        srv.renderer.poke()  # as at the next published snapshot
        head, body = get(srv.server_port)
        assert head.startswith(b"HTTP/1.1 200 ") and b"viresad_test_" in body
    finally:
        srv.shutdown()


def test_head_index_404_405_400_and_query_string(server):
    srv = server()
    port = srv.server_port
    head, body = get(port, method="HEAD")
    assert head.startswith(b"HTTP/1.1 200") and body == b""
    assert int(header(head, "Content-Length")) == len(get(port)[1])
    head, body = get(port, "/")
    assert head.startswith(b"HTTP/1.1 200") and b'href="/metrics"' in body
    assert get(port, "/metrics?name[]=x")[1] == get(port)[1]
    assert get(port, "/nothing")[0].startswith(b"HTTP/1.1 404")
    assert get(port, "/metricsx")[0].startswith(b"HTTP/1.1 404")
    head, _ = get(port, method="POST")
    assert head.startswith(b"HTTP/1.1 405") and header(head, "Allow") == "GET, HEAD"
    assert http(port, b"garbage\r\n\r\n")[0].startswith(b"HTTP/1.1 400")
    assert http(port, b"GET /metrics SPDY/3\r\n\r\n")[0].startswith(b"HTTP/1.1 505")
    huge = b"GET /metrics HTTP/1.1\r\nX-Pad: " + b"a" * 20000 + b"\r\n\r\n"
    assert http(port, huge)[0].startswith(b"HTTP/1.1 431")


@pytest.mark.parametrize(
    ("value", "gzipped"),
    [
        ("gzip", True),
        ("deflate, gzip;q=1.0, *;q=0.5", True),
        ("GZIP", True),
        ("gzip;q=0", False),
        ("identity", False),
        ("", False),
    ],
)
def test_accept_encoding(value, gzipped):
    assert parse_head(f"GET /metrics HTTP/1.1\r\nAccept-Encoding: {value}".encode()).gzip is gzipped


def test_a_slow_client_does_not_block_a_scrape(server):
    srv = server(request_timeout_s=60)
    with socket.create_connection(("127.0.0.1", srv.server_port), timeout=10) as slow:
        slow.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n")  # ... and never the end
        for _ in range(3):
            assert get(srv.server_port)[0].startswith(b"HTTP/1.1 200")
        slow.settimeout(0.2)
        with pytest.raises(TimeoutError):  # still connected, still waited for: not served
            slow.recv(1)


def test_slowloris_is_dropped_at_the_request_deadline(server):
    srv = server(request_timeout_s=0.5)
    with socket.create_connection(("127.0.0.1", srv.server_port), timeout=10) as s:
        s.sendall(b"GET /metrics HTTP/1.1\r\nX-Slow: ")
        closed = False
        for _ in range(300):  # one byte per 0.1 s keeps an idle timeout alive for ever
            try:
                s.sendall(b"a")
                s.settimeout(0.1)
                closed = s.recv(1) == b""
            except TimeoutError:
                continue
            except OSError:  # reset: closed as well
                closed = True
            if closed:
                break
        assert closed


def test_connections_over_the_limit_wait_and_the_accepted_are_not_hurt(server):
    srv = server(max_connections=2, request_timeout_s=60)
    port = srv.server_port
    a = socket.create_connection(("127.0.0.1", port), timeout=10)
    b = socket.create_connection(("127.0.0.1", port), timeout=10)
    a.sendall(b"GET /metrics HTTP/1.1\r\n")
    b.sendall(b"GET /metrics HTTP/1.1\r\n")
    wait_until(lambda: srv.connections == 2, 10, "both accepted")
    queued: list[tuple[bytes, bytes]] = []
    third = threading.Thread(target=lambda: queued.append(get(port)), daemon=True)
    third.start()
    third.join(0.3)
    assert queued == [] and srv.connections == 2  # waits in the backlog, not served
    a.sendall(b"Host: x\r\n\r\n")  # an accepted one finishes its request: served in full
    data = b""
    while chunk := a.recv(65536):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200") and int(header(head, "Content-Length")) == len(body)
    a.close()
    third.join(10)  # a's slot went to the queued one
    assert queued and queued[0][0].startswith(b"HTTP/1.1 200")
    b.close()


def test_shutdown_with_clients_connected_stops_the_threads_and_frees_the_port():
    srv = start_server(CollectorRegistry(), "127.0.0.1", 0, limits=Limits(request_timeout_s=60))
    port = srv.server_port
    idle = socket.create_connection(("127.0.0.1", port), timeout=10)
    wait_until(lambda: srv.connections == 1, 10, "accepted")
    srv.shutdown()
    assert not srv.thread.is_alive()
    idle.settimeout(10)
    assert idle.recv(1) == b""  # dropped, not left open
    idle.close()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=10)
    srv.shutdown()  # twice is harmless


def test_listens_on_the_configured_address_only(server):
    srv = server()
    assert srv.server_address[0] == "127.0.0.1"
    if socket.has_ipv6:
        try:
            v6 = start_server(CollectorRegistry(), "::1", 0)
        except OSError:
            pytest.skip("no IPv6 loopback")
        try:
            assert v6.server_address[0] == "::1"
            with socket.create_connection(("::1", v6.server_port), timeout=10) as s:
                s.sendall(b"GET /metrics HTTP/1.1\r\n\r\n")
                assert s.recv(12) == b"HTTP/1.1 200"
        finally:
            v6.shutdown()


def test_process_series_are_refreshed_at_render_time():
    metrics = Metrics()
    srv, _ = serve(metrics, "127.0.0.1", 0)
    try:
        first = srv.renderer.page.body
        assert b"viresad_process_resident_memory_bytes" in first
        assert __version__.encode() in first
        sum(range(2_000_000))  # CPU time moves on
        metrics.publish(Snapshot(1, 5.0))
        assert get(srv.server_port)[1] != first
    finally:
        srv.shutdown()


class Big(Collector):
    def collect(self) -> Iterator[GaugeMetricFamily]:
        fam = GaugeMetricFamily(
            "viresad_test_big", "A page larger than the socket buffers.", labels=["i"]
        )
        for i in range(40_000):
            fam.add_metric([f"{i:064d}"], float(i))
        yield fam


def test_bytes_after_the_head_do_not_cut_the_page_short(server):
    registry = CollectorRegistry()
    registry.register(Big())
    srv = server(registry, max_age_s=3600)
    with socket.create_connection(("127.0.0.1", srv.server_port), timeout=10) as s:
        s.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
        assert s.recv(12, socket.MSG_PEEK) == b"HTTP/1.1 200"  # the head was read
        s.sendall(b"\r\nstray bytes the server never reads")
        time.sleep(0.5)  # a slow reader: the end of the page waits in the server's buffer
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    assert len(body) == int(header(head, "Content-Length")) > 3_000_000
