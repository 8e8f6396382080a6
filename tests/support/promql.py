"""PromQL of contrib/ (the Grafana dashboard, the alerting rules), tokenised, and the series
the daemon exports, for tests/unit/test_contrib.py and tests/system/test_contrib_prometheus.py.

A small tokenizer, not a PromQL parser: it finds the series selectors (name and matcher
labels) and the grouping labels, which is what checking queries against the exported series
needs; promtool parses the same expressions for real where it is installed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import yaml
from prometheus_client import generate_latest

from support.paths import DATA, REPO
from viresad.metrics import Metrics

DASHBOARD = REPO / "contrib" / "grafana" / "viresad.json"
RULES = REPO / "contrib" / "prometheus" / "viresad-rules.yml"
RULE_TESTS = REPO / "contrib" / "prometheus" / "viresad-rules.test.yml"
OPERATING = REPO / "docs" / "operating.md"
GOLDEN = (DATA / "metrics.golden", DATA / "metrics-cgroup.golden")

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


def grafana_to_promql(
    expr: str, values: Mapping[str, str] | None = None, range_: str = "5m"
) -> str:
    """Grafana's variables replaced: the dashboard's by `values` (default: any value, as
    "All" selects), the range macros by `range_`."""
    expr = re.sub(r"\$__(rate_interval|interval|range)", range_, expr)
    pick = {name: ".+" for name in GRAFANA_VARIABLES} | dict(values or {})
    return re.sub(r"\$\{?(" + "|".join(GRAFANA_VARIABLES) + r")\}?", lambda m: pick[m[1]], expr)
