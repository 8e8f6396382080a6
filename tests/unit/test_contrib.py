"""contrib/: the Grafana dashboard and the Prometheus alerting rules.

Every PromQL expression of the dashboard (panels and variables) and of the rules is
tokenised here and each series it selects, each label it matches, groups by or prints, is
checked against what the daemon exports: the golden /metrics files (read at test time, so a
series another change adds is known at once) and, for the process collector the golden file
leaves out, a live render of the daemon's registry. The rules are also checked and unit-tested
by promtool (contrib/install-promtool.sh installs it), and the dashboard's queries parsed by
it; those tests skip with the reason where promtool is absent.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from prometheus_client import generate_latest
from support.paths import DATA, REPO

from viresad.metrics import Metrics

DASHBOARD = REPO / "contrib" / "grafana" / "viresad.json"
RULES = REPO / "contrib" / "prometheus" / "viresad-rules.yml"
RULE_TESTS = REPO / "contrib" / "prometheus" / "viresad-rules.test.yml"
OPERATING = REPO / "docs" / "operating.md"
GOLDEN = (DATA / "metrics.golden", DATA / "metrics-cgroup.golden")
PROMTOOL_TIMEOUT_S = 60

# Labels Prometheus attaches to every scraped series, and the series it makes per target.
TARGET_LABELS = frozenset({"instance", "job"})
PROMETHEUS_SERIES = {"up": frozenset()}
GRAFANA_VARIABLES = ("job", "instance", "domain")


# --- what the daemon exports ----------------------------------------------------------------

_SAMPLE = re.compile(r"^([A-Za-z_:][A-Za-z0-9_:]*)(?:\{(.*)\})?\s")
_LABEL = re.compile(r'([A-Za-z_][A-Za-z0-9_]*)="')


def exposition_series(text: str) -> dict[str, set[str]]:
    """Series name -> label names, from the text format (sample lines and # TYPE lines)."""
    series: dict[str, set[str]] = {}
    for line in text.splitlines():
        if line.startswith("# TYPE "):
            name, kind = line.split()[2:4]
            if kind != "histogram":  # a histogram's samples are _bucket, _sum and _count
                series.setdefault(name, set())
        elif line and not line.startswith("#"):
            m = _SAMPLE.match(line)
            assert m, f"unparsable sample line: {line!r}"
            series.setdefault(m.group(1), set()).update(_LABEL.findall(m.group(2) or ""))
    return series


def exported_series() -> dict[str, frozenset[str]]:
    known: dict[str, set[str]] = {}
    live = generate_latest(Metrics(process=True).registry).decode()
    for text in [*(p.read_text() for p in GOLDEN), live]:
        for name, labels in exposition_series(text).items():
            known.setdefault(name, set()).update(labels)
    out = {name: frozenset(labels | TARGET_LABELS) for name, labels in known.items()}
    out.update({name: labels | TARGET_LABELS for name, labels in PROMETHEUS_SERIES.items()})
    return out


# --- PromQL, tokenised ----------------------------------------------------------------------

_TOKEN = re.compile(
    r"""
    (?P<ws>\s+)
    | (?P<str>"(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*'|`[^`]*`)
    | (?P<range>\[[^\]]*\])                           # range or subquery: durations only
    | (?P<num>(?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?(?:ms|[smhdwy])?(?![A-Za-z_]))
    | (?P<ident>[A-Za-z_:][A-Za-z0-9_:]*)
    | (?P<op>=~|!~|!=|==|>=|<=|[-+*/%^<>=,(){}])
    """,
    re.VERBOSE,
)
_GROUPING = {"by", "without", "on", "ignoring", "group_left", "group_right"}
_AGGREGATIONS = {"sum", "min", "max", "avg", "group", "stddev", "stdvar", "count", "count_values"}
_AGGREGATIONS |= {"bottomk", "topk", "quantile"}  # these may be followed by `by (...)`, not `(`
_KEYWORDS = {"and", "or", "unless", "bool", "offset", "inf", "nan", *_GROUPING, *_AGGREGATIONS}


@dataclass(frozen=True)
class Selector:
    name: str
    labels: tuple[str, ...]  # label names of its matchers


@dataclass(frozen=True)
class Parsed:
    selectors: tuple[Selector, ...]
    grouping: tuple[str, ...]  # labels of by/without/on/ignoring/group_left/group_right


def tokens(expr: str) -> list[tuple[str, str]]:
    out, pos = [], 0
    while pos < len(expr):
        m = _TOKEN.match(expr, pos)
        if m is None:
            raise ValueError(f"cannot tokenise {expr[pos:]!r} in {expr!r}")
        if m.lastgroup != "ws":
            out.append((m.lastgroup or "", m.group()))
        pos = m.end()
    return out


def parse(expr: str) -> Parsed:
    """The series selectors and grouping labels of one PromQL expression."""
    toks = tokens(expr)
    selectors: list[Selector] = []
    grouping: list[str] = []
    i = 0

    def after(j: int) -> str:
        return toks[j][1] if j < len(toks) else ""

    def matchers(j: int) -> tuple[list[str], int]:  # toks[j] is "{"; returns labels, past "}"
        labels, j = [], j + 1
        while toks[j][1] != "}":
            kind, text = toks[j]
            if kind == "ident" and after(j + 1) in ("=", "!=", "=~", "!~"):
                labels.append(text)
            j += 1
        return labels, j + 1

    while i < len(toks):
        kind, text = toks[i]
        if kind == "ident" and text in _GROUPING and after(i + 1) == "(":
            i += 2
            while toks[i][1] != ")":
                if toks[i][0] == "ident":
                    grouping.append(toks[i][1])
                i += 1
            i += 1
        elif kind == "ident" and (text in _KEYWORDS or after(i + 1) == "("):
            i += 1  # an operator, a function or an aggregation
        elif kind == "ident":
            labels: list[str] = []
            i += 1
            if after(i) == "{":
                labels, i = matchers(i)
            selectors.append(Selector(text, tuple(labels)))
        elif text == "{":  # {__name__=...}: a selector without a bare name
            labels, i = matchers(i)
            selectors.append(Selector("", tuple(labels)))
        else:
            i += 1
    return Parsed(tuple(selectors), tuple(grouping))


def problems(expr: str, known: dict[str, frozenset[str]], printed: tuple[str, ...] = ()) -> list:
    """What in `expr` is not exported: unknown series, unknown labels in a matcher, and
    grouping or printed labels (legends, annotations) that none of its series carries."""
    parsed = parse(expr)
    out = []
    if not parsed.selectors:
        out.append("selects no series")
    carried: set[str] = set()
    for sel in parsed.selectors:
        if sel.name not in known:
            out.append(f"unknown series {sel.name!r}")
            continue
        carried |= known[sel.name]
        out += [
            f"{sel.name} has no label {lab!r}" for lab in sel.labels if lab not in known[sel.name]
        ]
    out += [
        f"no series has label {lab!r}" for lab in (*parsed.grouping, *printed) if lab not in carried
    ]
    return out


# --- the files' expressions -----------------------------------------------------------------


def dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def panels(dash: dict) -> Iterator[dict]:
    for panel in dash["panels"]:
        yield panel
        yield from panel.get("panels", ())  # a collapsed row holds its panels


_LABEL_VALUES = re.compile(r"^label_values\((.*),\s*([A-Za-z_][A-Za-z0-9_]*)\)$")
_LEGEND = re.compile(r"\{\{\s*([A-Za-z_][A-Za-z0-9_]*)\s*\}\}")
_ANNOTATION = re.compile(r"\$labels\.([A-Za-z_][A-Za-z0-9_]*)")


def dashboard_queries() -> list[tuple[str, str, tuple[str, ...]]]:
    """(where, expression, printed labels) of every panel target and query variable."""
    dash = dashboard()
    out = []
    for panel in panels(dash):
        for target in panel.get("targets", ()):
            printed = tuple(_LEGEND.findall(target.get("legendFormat", "")))
            out.append((f"panel {panel['title']!r} {target['refId']}", target["expr"], printed))
    for var in dash["templating"]["list"]:
        if var["type"] == "query":
            m = _LABEL_VALUES.match(var["query"]["query"])
            assert m, f"variable {var['name']}: not label_values(selector, label)"
            out.append((f"variable {var['name']}", m.group(1), (m.group(2),)))
    return out


def rules() -> list[dict]:
    return [
        rule for group in yaml.safe_load(RULES.read_text())["groups"] for rule in group["rules"]
    ]


def rule_queries() -> list[tuple[str, str, tuple[str, ...]]]:
    out = []
    for rule in rules():
        printed = _ANNOTATION.findall(" ".join(rule.get("annotations", {}).values()))
        out.append((f"alert {rule['alert']}", rule["expr"], tuple(printed)))
    return out


def grafana_to_promql(expr: str) -> str:
    """Grafana's variables replaced by values PromQL accepts (for promtool to parse)."""
    expr = re.sub(r"\$__(rate_interval|interval|range)", "5m", expr)
    return re.sub(r"\$\{?(" + "|".join(GRAFANA_VARIABLES) + r")\}?", ".+", expr)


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


def test_promtool_unit_tests_fail_for_a_wrong_rule(promtool: str, tmp_path: Path):
    # The unit tests can fail: with the saturation alert's threshold loosened, they do.
    text = RULES.read_text()
    loosened = text.replace(
        "viresad_domain_usage_cpus >= 0.9 * viresad_domain_cap_cpus",
        "viresad_domain_usage_cpus >= 0.5 * viresad_domain_cap_cpus",
    )
    assert loosened != text
    (tmp_path / RULES.name).write_text(loosened)
    shutil.copy(RULE_TESTS, tmp_path / RULE_TESTS.name)
    done = _run([promtool, "test", "rules", RULE_TESTS.name], tmp_path)
    assert done.returncode != 0
    assert "ViresadDomainSaturated" in done.stdout + done.stderr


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
