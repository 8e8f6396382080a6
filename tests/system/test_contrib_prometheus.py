"""contrib/ against a real Prometheus scraping the real daemon (config/demo.yaml, fake backend).

Every dashboard query (variables substituted as Grafana would) is run through Prometheus'
HTTP API and must succeed, and return data unless it only selects series the demo cannot
have. The alerting rules are loaded by that Prometheus: each must evaluate without error,
none may fire against a healthy daemon, and ViresadDown must go pending once the daemon
stops. Needs /usr/bin/prometheus (Debian's prometheus package, which
contrib/install-promtool.sh installs); skips with the reason without it.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from support.daemon_proc import DaemonProcess, wait_until
from support.paths import REPO
from support.promql import RULES, dashboard, dashboard_queries, grafana_to_promql, parse, rules

pytestmark = pytest.mark.slow

SCRAPE_S = 1
HTTP_TIMEOUT_S = 5
# Series the demo host cannot have: its fake backend has no faults, no cgroup and only
# valid samples (a labelled counter has no series before its first count), and its
# saturation guard probes only a domain pinned at its cap, which the demo may not have.
NOT_IN_DEMO = {
    "viresad_domain_guard_probing",
    "viresad_backend_errors_total",
    "viresad_samples_rejected_total",
    "viresad_domain_cfs_periods_total",
    "viresad_domain_cfs_throttled_periods_total",
    "viresad_domain_cfs_throttled_seconds_total",
}

PROMETHEUS = shutil.which("prometheus")
if PROMETHEUS is None:
    pytest.skip(
        "prometheus not found: contrib/install-promtool.sh (root) installs Debian's "
        "prometheus package, which ships it",
        allow_module_level=True,
    )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Prometheus:
    def __init__(self, binary: str, workdir: Path, target: str) -> None:
        self.port = _free_port()
        config = {
            "global": {"scrape_interval": f"{SCRAPE_S}s", "evaluation_interval": f"{SCRAPE_S}s"},
            "rule_files": [str(RULES)],
            "scrape_configs": [{"job_name": "viresad", "static_configs": [{"targets": [target]}]}],
        }
        path = workdir / "prometheus.yml"
        path.write_text(yaml.safe_dump(config))
        self.log = (workdir / "prometheus.log").open("w")
        self.proc = subprocess.Popen(
            [
                binary,
                f"--config.file={path}",
                f"--storage.tsdb.path={workdir / 'data'}",
                f"--web.listen-address=127.0.0.1:{self.port}",
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )

    def get(self, path: str, **params: str) -> dict:
        url = f"http://127.0.0.1:{self.port}{path}?{urllib.parse.urlencode(params)}"
        with urllib.request.urlopen(url, timeout=HTTP_TIMEOUT_S) as resp:
            body = json.load(resp)
        assert body["status"] == "success", body
        return body["data"]

    def query(self, expr: str) -> list[dict]:
        return self.get("/api/v1/query", query=expr)["result"]

    def ready(self) -> bool:
        with urllib.request.urlopen(
            f"http://127.0.0.1:{self.port}/-/ready", timeout=HTTP_TIMEOUT_S
        ) as resp:
            return resp.status == 200

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()


@pytest.fixture(scope="module")
def host(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[DaemonProcess, Prometheus]]:
    work = tmp_path_factory.mktemp("contrib-prometheus")
    config = yaml.safe_load((REPO / "config" / "demo.yaml").read_text())
    config["metrics"] = {"listen": "127.0.0.1:0"}
    (work / "demo.yaml").write_text(yaml.safe_dump(config))
    daemon = DaemonProcess(work / "demo.yaml")
    prom = None
    try:
        port = daemon.wait_metrics_port()
        assert PROMETHEUS is not None
        prom = Prometheus(PROMETHEUS, work, f"127.0.0.1:{port}")
        wait_until(prom.ready, 60, "Prometheus ready")
        # enough scrapes for the rates (the demo steps once a second: speedup 5)
        wait_until(
            lambda: prom.query("count_over_time(viresad_control_intervals_total[30s]) >= 12"),
            90,
            "12 scrapes of the daemon",
        )
        yield daemon, prom
    finally:
        daemon.stop()
        if prom is not None:
            prom.stop()


def test_variables_list_the_demo_host_and_its_domains(host):
    daemon, prom = host
    jobs = prom.get("/api/v1/label/job/values", **{"match[]": "viresad_build_info"})
    assert jobs == ["viresad"]
    target = f"127.0.0.1:{daemon.port}"
    variables = {v["name"]: v for v in dashboard()["templating"]["list"]}
    selector = grafana_to_promql(
        variables["domain"]["definition"].removeprefix("label_values(").rsplit(",", 1)[0],
        {"job": "viresad", "instance": target},
    )
    domains = prom.get("/api/v1/label/domain/values", **{"match[]": selector})
    assert domains == ["batch", "db", "web"]


def test_every_dashboard_query_runs_and_shows_the_demo(host):
    daemon, prom = host
    values = {"job": "viresad", "instance": f"127.0.0.1:{daemon.port}", "domain": ".+"}
    empty, ran = [], 0
    for where, expr, _ in dashboard_queries():
        if where.startswith("variable "):
            continue  # label_values() is Grafana's, not PromQL (the test above)
        result = prom.query(grafana_to_promql(expr, values, range_="10s"))
        ran += 1
        names = {s.name for s in parse(expr).selectors}
        if not result and not names & NOT_IN_DEMO:
            empty.append(f"{where}: {expr}")
    assert empty == []
    assert ran == sum(len(p.get("targets", ())) for p in dashboard()["panels"])


def test_rules_evaluate_and_none_fires_against_a_healthy_daemon(host):
    _, prom = host

    def evaluated() -> list[dict]:  # every rule evaluated at least once (the zero time else)
        loaded = [r for g in prom.get("/api/v1/rules")["groups"] for r in g["rules"]]
        return loaded if all(not r["lastEvaluation"].startswith("0001") for r in loaded) else []

    loaded = wait_until(evaluated, 20, "every rule evaluated") or []
    assert sorted(r["name"] for r in loaded) == sorted(r["alert"] for r in rules())
    for rule in loaded:
        assert rule["health"] == "ok", rule
    firing = [a for a in prom.get("/api/v1/alerts")["alerts"] if a["state"] == "firing"]
    assert firing == []


def test_the_per_domain_alerts_see_every_domain(host):
    # Their joins need c for every filter, not only adaptive's: one ratio per demo domain.
    _, prom = host
    joined = prom.query(
        "viresad_domain_predicted_usage_cpus / viresad_domain_utilisation_target_ratio"
        " - viresad_domain_cap_cpus"
    )
    assert sorted(s["metric"]["domain"] for s in joined) == ["batch", "db", "web"]


def test_the_host_cpus_and_the_interval_of_the_demo(host):
    # config/demo.yaml: Domain-0's vCPU and the guests' 1 + 1 + 2, and `interval: 5`
    _, prom = host
    assert [s["value"][1] for s in prom.query("viresad_host_cpus")] == ["5"]
    assert [s["value"][1] for s in prom.query("viresad_interval_seconds")] == ["5"]


def test_viresad_down_goes_pending_when_the_daemon_stops(host):  # last: stops the daemon
    daemon, prom = host
    assert daemon.stop() == 0

    def down_pending() -> bool:
        alerts = prom.get("/api/v1/alerts")["alerts"]
        return any(a["labels"]["alertname"] == "ViresadDown" for a in alerts)

    wait_until(down_pending, 30, "ViresadDown pending after the daemon stopped")
    assert prom.query('up{job="viresad"}')[0]["value"][1] == "0"
