"""contrib/: the Grafana dashboard and the Prometheus alerting rules.

Every PromQL expression of the dashboard (panels and variables) and of the rules is
tokenised (support/promql.py), and each series it selects and each label it matches, groups
by or prints is checked against what the daemon exports: the golden /metrics files (read at
test time, so a series another change adds is known at once) and, for the process collector
the golden file leaves out, a live render of the daemon's registry. The rules are also
checked and unit-tested by promtool (contrib/install-promtool.sh installs it), and the
dashboard's queries parsed by it; those tests skip with the reason where promtool is absent.
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml
from support.promql import (
    OPERATING,
    RULE_TESTS,
    RULES,
    Selector,
    dashboard,
    dashboard_queries,
    exported_series,
    grafana_to_promql,
    panels,
    parse,
    problems,
    rule_queries,
    rules,
)

from viresad import backends

PROMTOOL_TIMEOUT_S = 60


# --- the checker itself ---------------------------------------------------------------------


def test_parse_finds_selectors_labels_and_grouping():
    p = parse(
        'histogram_quantile(0.9, sum by (instance, le) (rate(a_bucket{job=~"$job", x!="1"}'
        "[$__rate_interval]))) / on (instance) group_left (v) b offset 5m > bool 0.5 * c"
    )
    assert p.selectors == (Selector("a_bucket", ("job", "x")), Selector("b", ()), Selector("c", ()))
    assert p.grouping == ("instance", "le", "instance", "v")
    assert parse('{__name__="up"} and time() - 3').selectors == (Selector("", ("__name__",)),)


def test_checker_rejects_what_is_not_exported():
    known = exported_series()
    assert problems('rate(viresad_cap_writes_total{result="ok"}[5m])', known) == []
    assert problems("rate(viresad_cap_write_total[5m])", known) == [
        "unknown series 'viresad_cap_write_total'"
    ]
    assert problems('viresad_domain_cap_cpus{host="h1"}', known) == [
        "viresad_domain_cap_cpus has no label 'host'"
    ]
    assert problems("sum by (domain) (viresad_cap_writes_total)", known) == [
        "no series has label 'domain'"
    ]
    assert problems("viresad_late_ticks_total", known, printed=("result",)) == [
        "no series has label 'result'"
    ]
    assert problems("time() - 3", known) == ["selects no series"]


def test_exported_series_include_histogram_and_process_series():
    known = exported_series()
    assert "le" in known["viresad_control_step_duration_seconds_bucket"]
    assert "viresad_control_step_duration_seconds" not in known
    assert "viresad_process_resident_memory_bytes" in known  # live registry, not the golden
    assert "domain" in known["viresad_domain_cfs_throttled_periods_total"]  # cgroup golden


# --- every query uses only exported series --------------------------------------------------


@pytest.mark.parametrize(("where", "expr", "printed"), dashboard_queries() + rule_queries())
def test_query_uses_only_exported_series(where: str, expr: str, printed: tuple[str, ...]):
    assert problems(expr, exported_series(), printed) == [], f"{where}: {expr}"


def test_dashboard_shows_what_an_operator_looks_for():
    used = {s.name for _, expr, _ in dashboard_queries() for s in parse(expr).selectors}
    wanted = {
        "viresad_domain_usage_cpus",
        "viresad_domain_predicted_usage_cpus",
        "viresad_domain_cap_cpus",
        "viresad_domain_filter_gain",
        "viresad_domain_utilisation_target_ratio",
        "viresad_domain_saturated",
        "viresad_domain_guard_probing",
        "viresad_host_cpus",
        "viresad_cap_writes_total",
        "viresad_backend_errors_total",
        "viresad_control_step_duration_seconds_bucket",
        "viresad_late_ticks_total",
        "viresad_process_cpu_seconds_total",
        "viresad_process_resident_memory_bytes",
        "viresad_build_info",
    }
    assert wanted <= used, wanted - used


# --- the dashboard's structure --------------------------------------------------------------


def test_dashboard_structure():
    dash = dashboard()
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert variables["datasource"]["type"] == "datasource"
    assert variables["datasource"]["query"] == "prometheus"
    assert {"job", "instance", "domain"} <= variables.keys()
    assert variables["instance"]["multi"] and variables["domain"]["includeAll"]
    ids = []
    for panel in panels(dash):
        ids.append(panel["id"])
        assert {"x", "y", "w", "h"} <= panel["gridPos"].keys(), panel["title"]
        if panel["type"] == "row":  # a row groups panels; it queries nothing
            assert "targets" not in panel
            continue
        assert panel["datasource"] == {"type": "prometheus", "uid": "${datasource}"}, panel["title"]
        assert panel["targets"], panel["title"]
        for target in panel["targets"]:
            assert target["datasource"] == panel["datasource"]
            assert target["expr"].strip() and target["refId"]
        if "repeat" in panel:
            assert panel["repeat"] in variables
        # every query of the host and domain panels follows the selectors
        for target in panel["targets"]:
            assert 'instance=~"$instance"' in target["expr"], (panel["title"], target["expr"])
    assert len(ids) == len(set(ids)), "panel ids must be unique"


# --- the rules ------------------------------------------------------------------------------


def _anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    heads = re.findall(r"^#+\s+(.+?)\s*$", markdown, flags=re.MULTILINE)
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in heads}


def test_every_alert_has_severity_summary_and_a_runbook_in_operating_md():
    anchors = _anchors(OPERATING.read_text())
    for rule in rules():
        assert rule["labels"]["severity"] in ("warning", "critical"), rule["alert"]
        assert rule["annotations"]["summary"], rule["alert"]
        page, _, anchor = rule["annotations"]["runbook_url"].partition("#")
        assert page == "docs/operating.md" and anchor in anchors, rule["alert"]


# Operations in the backends' code that never reach viresad_backend_errors_total.
NOT_COUNTED = {
    "check": "--check prints the cgroup tree's problem as a warning",
    "close": "libvirt's close at shutdown: its failure is ignored",
    "create_groups": "the lab's cgroup helpers (testbed), not the daemon's",
    "remove_groups": "the lab's cgroup helpers (testbed), not the daemon's",
    "move_pid": "the lab's cgroup helpers (testbed), not the daemon's",
}


def _string_values(node: ast.expr, assigned: dict[str, set[str]]) -> set[str]:
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return {node.value}
    return assigned.get(node.id, set()) if isinstance(node, ast.Name) else set()


def backend_operations() -> set[str]:
    """Every operation a backend's errors can be labelled with: the strings its code passes
    as BackendError's first argument or as a parameter named `operation` (or gives it as a
    default), directly or through a local name bound to one string (`op = "read_caps"`)."""
    found: set[str] = set()
    for path in sorted(Path(backends.__file__).parent.glob("*.py")):  # installed or not
        tree = ast.parse(path.read_text())
        position = {"BackendError": 0}  # callee name -> index of its operation argument
        assigned: dict[str, set[str]] = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef):
                params = [a.arg for a in node.args.args]
                if "operation" in params:
                    bound = 1 if params[0] in ("self", "cls") else 0
                    position[node.name] = params.index("operation") - bound
                    defaults = params[len(params) - len(node.args.defaults) :]
                    for name, default in zip(defaults, node.args.defaults, strict=True):
                        if name == "operation":
                            found |= _string_values(default, {})
            elif isinstance(node, ast.Assign) and len(node.targets) == 1:
                target = node.targets[0]
                if isinstance(target, ast.Name):
                    assigned.setdefault(target.id, set()).update(_string_values(node.value, {}))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            func = node.func
            name = getattr(func, "attr", None) or getattr(func, "id", None)
            if name not in position:
                continue
            args = node.args[position[name] : position[name] + 1]
            args += [k.value for k in node.keywords if k.arg == "operation"]
            for arg in args:
                found |= _string_values(arg, assigned)
    return found


def test_the_backend_errors_runbook_lists_every_operation():
    operations = backend_operations()
    assert set(NOT_COUNTED) <= operations  # the exceptions are still there to except
    assert {"list", "connect", "host_info", "set_cap"} <= operations  # the scan finds them
    text = OPERATING.read_text()
    runbook = text.split("### ViresadBackendErrors", 1)[1].split("\n### ", 1)[0]
    listed = set(re.findall(r"^\| `([a-z_]+)` \|", runbook, flags=re.MULTILINE))
    assert operations - set(NOT_COUNTED) | {"loop"} == listed


def test_every_alert_is_unit_tested_firing_and_not_firing():
    cases: dict[str, set[bool]] = {}
    for group in yaml.safe_load(RULE_TESTS.read_text())["tests"]:
        for case in group.get("alert_rule_test", ()):
            cases.setdefault(case["alertname"], set()).add(bool(case.get("exp_alerts")))
    for rule in rules():
        assert cases.get(rule["alert"]) == {True, False}, rule["alert"]


# --- promtool -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        pytest.skip(
            "promtool not found: contrib/install-promtool.sh (root) installs Debian's "
            "prometheus package, which ships it"
        )
    return path


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        args, cwd=cwd, capture_output=True, text=True, timeout=PROMTOOL_TIMEOUT_S, check=False
    )


def test_promtool_checks_the_rules(promtool: str):
    done = _run([promtool, "check", "rules", str(RULES)], RULES.parent)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"SUCCESS: {len(rules())} rules found" in done.stdout


def test_promtool_unit_tests_of_the_rules_pass(promtool: str):
    done = _run([promtool, "test", "rules", str(RULE_TESTS)], RULE_TESTS.parent)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "SUCCESS" in done.stdout


@pytest.mark.parametrize(
    ("alert", "right", "wrong"),
    [
        # the saturation alert's threshold loosened
        (
            "ViresadDomainSaturated",
            "viresad_domain_usage_cpus >= 0.9 * viresad_domain_cap_cpus",
            "viresad_domain_usage_cpus >= 0.5 * viresad_domain_cap_cpus",
        ),
        # the default interval written in, instead of each daemon's own
        ("ViresadNoControlStep", "> 3 * viresad_interval_seconds", "> 3 * 5"),
    ],
)
def test_promtool_unit_tests_fail_for_a_wrong_rule(
    promtool: str, tmp_path: Path, alert: str, right: str, wrong: str
):
    # The unit tests can fail: with a rule made wrong, they do, and name its alert.
    text = RULES.read_text()
    assert right in text
    (tmp_path / RULES.name).write_text(text.replace(right, wrong))
    shutil.copy(RULE_TESTS, tmp_path / RULE_TESTS.name)
    done = _run([promtool, "test", "rules", RULE_TESTS.name], tmp_path)
    assert done.returncode != 0
    assert alert in done.stdout + done.stderr


def test_promtool_parses_every_dashboard_query(promtool: str, tmp_path: Path):
    queries = dashboard_queries()
    records = [
        {"record": f"viresad_dashboard:query_{i}", "expr": grafana_to_promql(expr)}
        for i, (_, expr, _) in enumerate(queries)
    ]
    path = tmp_path / "dashboard-queries.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "dashboard", "rules": records}]}))
    done = _run([promtool, "check", "rules", str(path)], tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"SUCCESS: {len(records)} rules found" in done.stdout
