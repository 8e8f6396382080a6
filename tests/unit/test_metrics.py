"""/metrics against a golden file (node_exporter's end-to-end style)."""

import os

from prometheus_client import generate_latest
from prometheus_client.core import CounterMetricFamily
from prometheus_client.parser import text_string_to_metric_families
from prometheus_client.registry import Collector
from support.paths import DATA

from viresad import __version__
from viresad.backends.base import BackendError
from viresad.metrics import DomainStatus, ErrorLog, Metrics, Snapshot, describe_interval

GOLDEN = DATA / "metrics.golden"


def render() -> str:
    m = Metrics(process=False)
    m.publish(
        Snapshot(
            7,
            35.0,
            (
                DomainStatus(
                    "db", 4, "mcckf", 20.0, 21.5, 27, 0.8, None, probing=True, pinned_ratio=0.85
                ),
                DomainStatus("web", 3, "hinf", 40.0, 41.0, 51, 1.25, 0.25, c=0.8),
                DomainStatus("api", 5, "adaptive", 30.0, 30.5, 40, 0.4, c=0.875, saturated=True),
            ),
            stepped=2,
            host_cpus=8.0,
        )
    )
    m.interval.set(5.0)
    m.samples.inc(10)
    m.intervals.inc(2)
    m.cap_writes.labels("ok").inc(3)
    m.backend_errors.labels("set_cap", "timeout").inc()
    m.step_duration.observe(0.003)
    m.subsystem("poll", True, 0.5)
    return generate_latest(m.registry).decode().replace(__version__, "VERSION")


def test_metrics_match_golden_file():
    text = render()
    if os.environ.get("VIRESAD_UPDATE_GOLDEN"):
        GOLDEN.write_text(text)
    assert text == GOLDEN.read_text()


def test_metrics_parse_and_vanished_domain_disappears():
    m = Metrics(process=False)
    m.publish(Snapshot(1, 5.0, (DomainStatus("web", 3, "kalman", 40.0, 41.0, 51, 0.9),)))
    assert m.registry.get_sample_value("viresad_domain_cap_cpus", {"domain": "web"}) == 0.51
    m.publish(Snapshot(2, 10.0, ()))
    assert m.registry.get_sample_value("viresad_domain_cap_cpus", {"domain": "web"}) is None
    names = {f.name for f in text_string_to_metric_families(render())}
    assert {"viresad_domain_usage_cpus", "viresad_cap_writes", "viresad_build_info"} <= names


def test_host_cpus_exported_only_when_the_backend_knows_them():
    m = Metrics(process=False)
    m.publish(Snapshot(1, 5.0, host_cpus=12.0))
    assert m.registry.get_sample_value("viresad_host_cpus") == 12.0
    m.publish(Snapshot(2, 10.0))  # the backend's last read failed, or it cannot tell
    assert m.registry.get_sample_value("viresad_host_cpus") is None
    assert "viresad_host_cpus" not in generate_latest(m.registry).decode()


def test_process_metrics_present():
    m = Metrics()
    assert m.registry.get_sample_value("viresad_process_resident_memory_bytes") > 0
    assert m.registry.get_sample_value("viresad_process_cpu_seconds_total") > 0


def test_a_backend_adds_its_own_series():
    class Extra(Collector):
        def collect(self):
            fam = CounterMetricFamily("viresad_extra", "A backend's own.", labels=["domain"])
            fam.add_metric(["web"], 3.0)
            yield fam

    m = Metrics(process=False)
    m.add_collector(Extra())
    assert m.registry.get_sample_value("viresad_extra_total", {"domain": "web"}) == 3.0


def test_error_log_counts_every_error_and_logs_the_first(caplog):
    m = Metrics(process=False)
    errors = ErrorLog(m)
    with caplog.at_level("ERROR"):
        for _ in range(3):
            errors.backend_error(BackendError("poll", "timeout", "xentop timed out"))
    labels = {"operation": "poll", "kind": "timeout"}
    assert m.registry.get_sample_value("viresad_backend_errors_total", labels) == 3
    assert [r.getMessage() for r in caplog.records] == ["poll/timeout: xentop timed out"]


def test_interval_line_lists_few_domains_and_summarises_many():
    one = DomainStatus("web", 1, "kalman", 40.0, 42.5, 53, 0.6, response_time_s=0.25)
    assert describe_interval(Snapshot(3, 0.0, (one,)), 1, 0.002) == (
        "web usage  40.0% pred  42.5% cap  53 mRT 0.25s"
    )
    assert describe_interval(Snapshot(3, 0.0), 0, 0.002) == "no domains with samples"
    many = tuple(DomainStatus(f"d{i}", i + 1, "mcckf", 10.0 * i, 0.0, 20, 0.5) for i in range(5))
    assert describe_interval(Snapshot(4, 0.0, many), 3, 0.0123) == (
        "5 domains, 3 stepped, mean usage 20.0%, step 12.3 ms"
    )
