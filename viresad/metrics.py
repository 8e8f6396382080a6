"""Prometheus exposition: per-domain series from the last published snapshot, plus counters.

Per-domain state is rendered by a custom collector from an immutable snapshot the control
loop publishes once per interval, so a scrape never sees half an update and a vanished
domain simply disappears. The daemon's own events use ordinary Counter/Histogram objects.
A backend with series of its own (cgroup: the CFS counters) adds its collector with
`Metrics.add_collector`. `ErrorLog` counts backend errors and keeps their logging quiet.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import psutil
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from viresad import __version__
from viresad.exposition import ExpositionServer, start_server
from viresad.params import ADAPTIVE

if TYPE_CHECKING:
    from collections.abc import Sequence

    from viresad.backends.base import BackendError, DomainInfo
    from viresad.filters.bank import BankStep
    from viresad.params import FilterParams

try:
    from prometheus_client import disable_created_metrics
except ImportError:  # prometheus-client < 0.17 (Debian 12 ships 0.16): the same switch, by hand
    import prometheus_client.metrics as _client_metrics

    def disable_created_metrics() -> None:
        _client_metrics._use_created = False


log = logging.getLogger(__name__)

ERROR_LOG_EVERY_S = 60.0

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
    c: float | None = None  # of allocation = prediction / c (adaptive: chosen per interval)
    saturated: bool | None = None  # adaptive or guard on: usage was at the cap in force
    probing: bool | None = None  # the saturation guard is raising the cap (guard on)
    pinned_ratio: float | None = None  # guard: learned usage / cap of a pinned interval


def domain_statuses(
    step: BankStep,
    infos: Sequence[DomainInfo],
    params: Sequence[FilterParams],
    cap_pct: Callable[[DomainInfo], int],
    response_time_s: Callable[[str], float | None],
) -> list[DomainStatus]:
    """One status per domain of the step (aligned with step.names): what /metrics shows."""
    out = []
    for i, (info, p) in enumerate(zip(infos, params, strict=True)):
        watched = p.filter == ADAPTIVE or p.guard == "probe"  # saturated is known
        ratio = None if step.pinned_ratio is None else float(step.pinned_ratio[i])
        out.append(
            DomainStatus(
                name=info.ref.name,
                domid=info.ref.domid,
                filter=p.filter,
                usage_pct=float(step.usage[i]),
                prediction_pct=float(step.prediction[i]),
                cap_pct=cap_pct(info),
                gain=float(step.gain[i]),
                response_time_s=response_time_s(info.ref.name),
                c=float(step.c[i]),
                saturated=bool(step.saturated[i]) if watched else None,
                probing=None if step.probing is None else bool(step.probing[i]),
                pinned_ratio=ratio if ratio is not None and math.isfinite(ratio) else None,
            )
        )
    return out


@dataclass(frozen=True)
class Snapshot:
    interval: int
    time_s: float
    domains: tuple[DomainStatus, ...] = ()  # every controlled domain, last known values
    stepped: int = 0  # domains whose filter consumed a measurement in this interval
    host_cpus: float | None = None  # physical CPUs the guests share (None: unknown)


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
            "(filter adaptive, or the saturation guard on: its usage is then a lower bound "
            "on demand).",
            labels=["domain"],
        )
        probing = GaugeMetricFamily(
            "viresad_domain_guard_probing",
            "1 while the saturation guard raises the domain's cap to find its demand.",
            labels=["domain"],
        )
        ratio = GaugeMetricFamily(
            "viresad_domain_pinned_ratio",
            "Saturation guard: usage / cap the domain reads when pinned at its cap (learned).",
            labels=["domain"],
        )
        rt = GaugeMetricFamily(
            "viresad_domain_response_time_seconds",
            "Modelled mean response time over the last interval (fake backend only).",
            labels=["domain"],
        )
        for d in snap.domains:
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
            if d.probing is not None:
                probing.add_metric([d.name], 1.0 if d.probing else 0.0)
            if d.pinned_ratio is not None:
                ratio.add_metric([d.name], d.pinned_ratio)
        yield from fams.values()
        yield from (f for f in (c, sat, probing, ratio) if f.samples)
        if rt.samples:
            yield rt
        yield GaugeMetricFamily(
            "viresad_domains",
            "Domains under control in the last interval.",
            value=len(snap.domains),
        )
        yield GaugeMetricFamily(
            "viresad_domains_stepped",
            "Domains with a measurement (filter stepped) in the last interval.",
            value=snap.stepped,
        )
        if snap.host_cpus is not None:
            yield GaugeMetricFamily(
                "viresad_host_cpus",
                "Physical CPUs the guests share, as the backend reads them (1.0 = one pCPU).",
                value=snap.host_cpus,
            )


class _ProcessCollector(Collector):
    """The daemon's own CPU time and memory, children excluded (psutil)."""

    def __init__(self) -> None:
        self._proc = psutil.Process()

    def collect(self) -> Iterator[CounterMetricFamily | GaugeMetricFamily]:
        t = self._proc.cpu_times()
        yield CounterMetricFamily(
            "viresad_process_cpu_seconds",
            "CPU time of the daemon itself (user + system).",
            value=t.user + t.system,
        )
        yield GaugeMetricFamily(
            "viresad_process_resident_memory_bytes",
            "Resident memory of the daemon.",
            value=self._proc.memory_info().rss,
        )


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
        self.samples_rejected = Counter(
            "viresad_samples_rejected",
            "Per-domain CPU samples dropped at the boundary, by reason (not_finite, "
            "negative, above_vcpus).",
            ["reason"],
            registry=r,
        )
        self.intervals = Counter("viresad_control_intervals", "Control steps run.", registry=r)
        self.cap_writes = Counter(
            "viresad_cap_writes",
            "Cap writes by result (ok, error, refused, dry_run).",
            ["result"],
            registry=r,
        )
        self.cap_mismatches = Counter(
            "viresad_cap_mismatches",
            "Caps read back that differ from the cap viresad wrote (then written again).",
            registry=r,
        )
        self.backend_errors = Counter(
            "viresad_backend_errors",
            "Backend (xl/xentop) errors by operation and kind.",
            ["operation", "kind"],
            registry=r,
        )
        self.late_ticks = Counter(
            "viresad_late_ticks",
            "Sampling deadlines missed because the loop ran late.",
            registry=r,
        )
        self.step_duration = Histogram(
            "viresad_control_step_duration_seconds",
            "Duration of one control step.",
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
            registry=r,
        )
        self.subsystem_duration = Gauge(
            "viresad_subsystem_duration_seconds",
            "Duration of the subsystem's last run.",
            ["subsystem"],
            registry=r,
        )
        self.subsystem_success = Gauge(
            "viresad_subsystem_success",
            "Whether the subsystem's last run succeeded (1) or not.",
            ["subsystem"],
            registry=r,
        )
        self.interval = Gauge(
            "viresad_interval_seconds",
            "The control interval (config key interval): one control step per interval.",
            registry=r,
        )
        self.last_control = Gauge(
            "viresad_last_control_timestamp_seconds",
            "Unix time of the last completed control step.",
            registry=r,
        )
        self.config_reloads = Counter(
            "viresad_config_reloads",
            "SIGHUP reloads by result (ok, invalid).",
            ["result"],
            registry=r,
        )

    def add_collector(self, collector: Collector) -> None:
        """Register a backend's own series (e.g. the cgroup backend's CFS counters)."""
        self.registry.register(collector)

    _listeners: tuple[Callable[[Snapshot], None], ...] = ()

    def on_publish(self, listener: Callable[[Snapshot], None]) -> None:
        """Call `listener` after each publish (the /metrics page: stale from now)."""
        self._listeners = (*self._listeners, listener)

    def publish(self, snapshot: Snapshot) -> None:
        self._snapshots.publish(snapshot)
        for listener in self._listeners:
            listener(snapshot)

    def subsystem(self, name: str, ok: bool, duration_s: float) -> None:
        self.subsystem_success.labels(name).set(1.0 if ok else 0.0)
        self.subsystem_duration.labels(name).set(duration_s)


class ErrorLog:
    """Counts backend errors and logs each (operation, kind) at most once a minute, so a
    failing tool does not flood the journal while the counters keep every occurrence."""

    def __init__(self, metrics: Metrics) -> None:
        self._metrics = metrics
        self._logged_at: dict[tuple[str, str], float] = {}

    def backend_error(self, err: BackendError) -> None:
        self._metrics.backend_errors.labels(err.operation, err.kind).inc()
        self.rate_limited(err.operation, err.kind, str(err))

    def rate_limited(self, operation: str, kind: str, message: str) -> bool:
        """Log once per operation and kind per minute; True when this one was logged."""
        now = time.monotonic()
        key = (operation, kind)
        last = self._logged_at.get(key)
        if last is None or now - last >= ERROR_LOG_EVERY_S:
            self._logged_at[key] = now
            log.error("%s", message)
            return True
        return False


DETAIL_DOMAINS = 4  # up to this many domains, the interval log line lists each one


def describe_interval(snap: Snapshot, measured: int, duration_s: float) -> str:
    """The body of the loop's per-interval log line: each domain, or a summary of many."""
    if len(snap.domains) > DETAIL_DOMAINS:
        mean = sum(d.usage_pct for d in snap.domains) / len(snap.domains)
        return (
            f"{len(snap.domains)} domains, {measured} stepped, "
            f"mean usage {mean:.1f}%, step {duration_s * 1e3:.1f} ms"
        )
    parts = []
    for d in snap.domains:
        rt = f" mRT {d.response_time_s:.2f}s" if d.response_time_s is not None else ""
        parts.append(
            f"{d.name} usage {d.usage_pct:5.1f}% pred {d.prediction_pct:5.1f}% "
            f"cap {d.cap_pct:3d}{rt}"
        )
    return " | ".join(parts) or "no domains with samples"


def serve(metrics: Metrics, host: str, port: int) -> tuple[ExpositionServer, threading.Thread]:
    """Start the /metrics endpoint on the configured address only: a bounded server of a
    pre-rendered page, renewed for a new snapshot or after a second (viresad/exposition.py)."""
    server = start_server(metrics.registry, host, port)
    metrics.on_publish(server.renderer.poke)
    return server, server.thread
