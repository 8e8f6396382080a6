"""Prometheus exposition: per-domain series from the last published snapshot, plus counters.

Per-domain state is rendered by a custom collector from an immutable snapshot the control
loop publishes once per interval, so a scrape never sees half an update and a vanished
domain simply disappears. The daemon's own events use ordinary Counter/Histogram objects.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import psutil
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from viresad import __version__

# `*_created` series add a timestamp per counter and nothing a dashboard of this daemon needs.
disable_created_metrics()


@dataclass(frozen=True)
class DomainStatus:
    name: str
    domid: int
    filter: str
    usage_pct: float  # mean of the last interval
    prediction_pct: float  # x(k+1|k)
    cap_pct: int  # in force (dry run: the cap that would be written)
    gain: float
    response_time_s: float | None = None  # the fake backend's model only
    # CFS bandwidth counters, cumulative (cgroup backend only): periods, throttled, seconds
    throttling: tuple[int, int, float] | None = None
    c: float | None = None  # of allocation = prediction / c (adaptive: chosen per interval)
    saturated: bool | None = None  # adaptive only: usage was at the cap in force


@dataclass(frozen=True)
class Snapshot:
    interval: int
    time_s: float
    domains: tuple[DomainStatus, ...] = ()  # every controlled domain, last known values
    stepped: int = 0  # domains whose filter consumed a measurement in this interval


class _SnapshotCollector(Collector):
    def __init__(self) -> None:
        self._snapshot = Snapshot(0, 0.0)

    def publish(self, snapshot: Snapshot) -> None:
        self._snapshot = snapshot  # one reference swap: atomic for readers

    def collect(self) -> Iterator[GaugeMetricFamily]:
        snap = self._snapshot
        fams = {
            "usage": GaugeMetricFamily(
                "viresad_domain_usage_cpus",
                "Mean CPU usage of the domain over the last control interval (1.0 = one pCPU).",
                labels=["domain"],
            ),
            "pred": GaugeMetricFamily(
                "viresad_domain_predicted_usage_cpus",
                "Filter prediction of the domain's CPU usage for the next interval.",
                labels=["domain"],
            ),
            "cap": GaugeMetricFamily(
                "viresad_domain_cap_cpus",
                "CPU cap in force for the domain (dry run: the cap that would be set).",
                labels=["domain"],
            ),
            "gain": GaugeMetricFamily(
                "viresad_domain_filter_gain",
                "Filter gain K of the last update (diagonal element for MIMO groups).",
                labels=["domain"],
            ),
            "info": GaugeMetricFamily(
                "viresad_domain_info",
                "Identity of each controlled domain.",
                labels=["domain", "domid", "filter"],
            ),
        }
        c = GaugeMetricFamily(
            "viresad_domain_utilisation_target_ratio",
            "c of allocation = prediction / c for the next interval (adaptive: chosen from "
            "recent prediction errors).",
            labels=["domain"],
        )
        sat = GaugeMetricFamily(
            "viresad_domain_saturated",
            "1 when the domain's usage was at its cap in force in the last interval "
            "(filter adaptive only: its usage is then a lower bound on demand).",
            labels=["domain"],
        )
        rt = GaugeMetricFamily(
            "viresad_domain_response_time_seconds",
            "Modelled mean response time over the last interval (fake backend only).",
            labels=["domain"],
        )
        thr = {
            "periods": CounterMetricFamily(
                "viresad_domain_cfs_periods", "CFS enforcement periods (cgroup backend).",
                labels=["domain"],
            ),
            "throttled": CounterMetricFamily(
                "viresad_domain_cfs_throttled_periods",
                "CFS periods in which the domain was throttled (cgroup backend).",
                labels=["domain"],
            ),
            "seconds": CounterMetricFamily(
                "viresad_domain_cfs_throttled_seconds",
                "Time the domain's tasks spent throttled (cgroup backend).", labels=["domain"],
            ),
        }  # fmt: skip
        for d in snap.domains:
            if d.throttling is not None:
                thr["periods"].add_metric([d.name], d.throttling[0])
                thr["throttled"].add_metric([d.name], d.throttling[1])
                thr["seconds"].add_metric([d.name], d.throttling[2])
            fams["usage"].add_metric([d.name], d.usage_pct / 100.0)
            fams["pred"].add_metric([d.name], d.prediction_pct / 100.0)
            fams["cap"].add_metric([d.name], d.cap_pct / 100.0)
            fams["gain"].add_metric([d.name], d.gain)
            fams["info"].add_metric([d.name, str(d.domid), d.filter], 1.0)
            if d.response_time_s is not None:
                rt.add_metric([d.name], d.response_time_s)
            if d.c is not None:
                c.add_metric([d.name], d.c)
            if d.saturated is not None:
                sat.add_metric([d.name], 1.0 if d.saturated else 0.0)
        yield from fams.values()
        yield from (f for f in (c, sat) if f.samples)
        if rt.samples:
            yield rt
        yield from (f for f in thr.values() if f.samples)
        yield GaugeMetricFamily(
            "viresad_domains", "Domains under control in the last interval.",
            value=len(snap.domains),
        )  # fmt: skip
        yield GaugeMetricFamily(
            "viresad_domains_stepped",
            "Domains with a measurement (filter stepped) in the last interval.",
            value=snap.stepped,
        )


class _ProcessCollector(Collector):
    """The daemon's own CPU time and memory, children excluded (psutil)."""

    def __init__(self) -> None:
        self._proc = psutil.Process()

    def collect(self) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
        t = self._proc.cpu_times()
        yield CounterMetricFamily(
            "viresad_process_cpu_seconds", "CPU time of the daemon itself (user + system).",
            value=t.user + t.system,
        )  # fmt: skip
        yield GaugeMetricFamily(
            "viresad_process_resident_memory_bytes", "Resident memory of the daemon.",
            value=self._proc.memory_info().rss,
        )  # fmt: skip


class Metrics:
    """The daemon's registry. Thread-safe: counters are, and snapshots are swapped whole."""

    def __init__(self, process: bool = True) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self._snapshots = _SnapshotCollector()
        self.registry.register(self._snapshots)
        if process:
            self.registry.register(_ProcessCollector())
        r = self.registry
        Gauge("viresad_build_info", "viresad version.", ["version"], registry=r).labels(
            __version__
        ).set(1)
        self.samples = Counter(
            "viresad_samples", "Per-domain CPU samples received from the backend.", registry=r
        )
        self.intervals = Counter("viresad_control_intervals", "Control steps run.", registry=r)
        self.cap_writes = Counter(
            "viresad_cap_writes", "Cap writes by result (ok, error, refused, dry_run).",
            ["result"], registry=r,
        )  # fmt: skip
        self.backend_errors = Counter(
            "viresad_backend_errors", "Backend (xl/xentop) errors by operation and kind.",
            ["operation", "kind"], registry=r,
        )  # fmt: skip
        self.late_ticks = Counter(
            "viresad_late_ticks", "Sampling deadlines missed because the loop ran late.",
            registry=r,
        )  # fmt: skip
        self.step_duration = Histogram(
            "viresad_control_step_duration_seconds", "Duration of one control step.",
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
            registry=r,
        )  # fmt: skip
        self.subsystem_duration = Gauge(
            "viresad_subsystem_duration_seconds", "Duration of the subsystem's last run.",
            ["subsystem"], registry=r,
        )  # fmt: skip
        self.subsystem_success = Gauge(
            "viresad_subsystem_success", "Whether the subsystem's last run succeeded (1) or not.",
            ["subsystem"], registry=r,
        )  # fmt: skip
        self.last_control = Gauge(
            "viresad_last_control_timestamp_seconds",
            "Unix time of the last completed control step.", registry=r,
        )  # fmt: skip
        self.config_reloads = Counter(
            "viresad_config_reloads", "SIGHUP reloads by result (ok, invalid).", ["result"],
            registry=r,
        )  # fmt: skip

    def publish(self, snapshot: Snapshot) -> None:
        self._snapshots.publish(snapshot)

    def subsystem(self, name: str, ok: bool, duration_s: float) -> None:
        self.subsystem_success.labels(name).set(1.0 if ok else 0.0)
        self.subsystem_duration.labels(name).set(duration_s)


def serve(metrics: Metrics, host: str, port: int):  # -> (server, thread)
    """Start the /metrics endpoint on the configured address only."""
    from prometheus_client import start_http_server

    started = start_http_server(port, addr=host, registry=metrics.registry)
    if started is None:  # prometheus-client < 0.20 returns nothing
        raise RuntimeError("prometheus-client >= 0.20 is required")
    return started
