"""What the README and CONTRIBUTING.md state of the code: the README's defaults and names are
the declared ones, and CONTRIBUTING's benchmark table lists every benchmark."""

import re

from support.paths import REPO

from viresad import backends
from viresad.config import Config, MetricsConfig
from viresad.params import FILTERS, FilterParams

README = (REPO / "README.md").read_text(encoding="utf-8")


def _row(key: str) -> str:
    rows = [line for line in README.splitlines() if line.startswith(f"| `{key}`")]
    assert len(rows) == 1, f"README: no single table row for `{key}`"
    return rows[0]


def test_the_headroom_stated_is_the_declared_default():
    assert f"(c = {FilterParams().c:g})" in README


def test_the_sample_period_and_interval_stated_are_the_declared_defaults():
    row = _row("sample_period")
    assert re.search(rf"samples \({Config.sample_period:g}\)", row), row
    assert re.search(rf"control steps \({Config.interval:g}\)", row), row


def test_the_default_filter_and_the_others_are_named():
    row = _row("controller:")
    default = FilterParams().filter
    assert f"`{default}` by default" in row, row
    for name in FILTERS:
        assert f"`{name}`" in row, f"README: filter {name} not named in {row}"


def test_the_metrics_address_stated_is_the_declared_default():
    assert f"`{MetricsConfig().listen}` by default" in _row("metrics: {listen: ...}")


def test_every_built_in_backend_is_named():
    row = _row("backend")
    for module in backends.BUILTIN:
        name = module.rpartition(".")[2]
        assert f"`{name}`" in row, f"README: backend {name} not named in {row}"


def test_every_benchmark_is_in_contributings_table():
    text = (REPO / "CONTRIBUTING.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"^\| `(\w+\.py)` \|", text, flags=re.MULTILINE))
    present = {p.name for p in (REPO / "benchmarks").glob("*.py")}
    assert listed == present, (
        f"CONTRIBUTING.md benchmarks: missing {present - listed}, gone {listed - present}"
    )
