"""The loader on arbitrary input: a valid Config, or a ConfigError of well-formed problems.

Every problem is one line, `file:line:col: key: problem` or `file: problem` for the whole
file; never another exception, never the catch-all "cannot validate" (which would hide a
validator bug). Arbitrary bytes, arbitrary YAML text and YAML documents built from the
file's own keys (with the values that once crashed the validator: huge integers, inf,
timestamps, strings where numbers belong, aliases, tags). Examples are bounded to keep
the test fast; the time and memory of the worst inputs are measured by
benchmarks/reliability.py, not here.
"""

from __future__ import annotations

import dataclasses
import re
import tempfile
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from viresad import backends
from viresad.config import Config, ConfigError, MetricsConfig, load
from viresad.params import FilterParams

SETTINGS = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)

_TMP = Path(tempfile.mkdtemp(prefix="viresad-fuzz-"))
SOURCE = _TMP / "host.yaml"
_PROBLEM = re.compile(
    rf"{re.escape(str(SOURCE))}(?::\d+:\d+: [^\n]+?: [^\n]+|: [^\n]+)",
)


def _keys() -> list[str]:
    names = {
        f.name for cls in (Config, FilterParams, MetricsConfig) for f in dataclasses.fields(cls)
    }
    for spec in backends.specs():
        names |= {f.name for f in dataclasses.fields(spec.section)}
        names.add(spec.name)
    # the nested keys of the fake and cgroup sections, and domain names
    names |= {"demand", "model", "path", "pct", "vcpus", "cap_pct", "clients", "web", "db"}
    return sorted(names)


KEYS = _keys()

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**6), max_value=10**6),
    st.integers(min_value=10**300, max_value=10**400),  # no float holds these
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(["kalman", "mcckf", "adaptive", "xen", "fake", "cgroup", "restore", "1e3"]),
    st.sampled_from(["127.0.0.1:9717", "localhost:\u00b2", "[::1]:0", ":", "/usr/sbin/xl"]),
    st.text(max_size=12),
)
documents = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6), inner, max_size=5),
    ),
    max_leaves=25,
)
top_level = st.dictionaries(st.sampled_from(KEYS), documents, max_size=6)

# YAML syntax the data above cannot produce: tags, anchors, aliases, flow, odd scalars
FRAGMENTS = [
    "&a ",
    "*a",
    "!!int ",
    "!!float ",
    "!!binary ",
    "!!timestamp ",
    "!!python/object:os.system ",
    "!!set ",
    "!!omap ",
    "? ",
    ": ",
    "- ",
    "[",
    "]",
    "{",
    "}",
    ", ",
    "\n",
    "\n  ",
    "'",
    '"',
    "#",
    "---\n",
    "...\n",
    "<<: *a\n",
    "2020-13-45",
    "1e400",
    "0x1F",
    "0o17",
    "1_000",
    ".inf",
    "~",
    "\t",
    "\\x00",
    "\x00",
    "\ufeff",
    "%YAML 1.1\n",
    "9" * 50,
]
yaml_text = st.lists(
    st.sampled_from(FRAGMENTS) | st.sampled_from(KEYS) | st.text(max_size=4), max_size=40
).map("".join)


def _check(data: bytes) -> None:
    SOURCE.write_bytes(data)
    try:
        config = load(SOURCE)
    except ConfigError as exc:
        assert exc.problems, "a ConfigError with no problem"
        for problem in exc.problems:
            assert _PROBLEM.fullmatch(problem), problem
            assert ": cannot validate: " not in problem, problem  # a validator bug
        return
    assert isinstance(config, Config)


@SETTINGS
@given(st.binary(max_size=2000))
def test_arbitrary_bytes(data: bytes) -> None:
    _check(data)


@SETTINGS
@given(yaml_text)
def test_arbitrary_yaml_text(text: str) -> None:
    _check(text.encode("utf-8", "surrogatepass"))


@SETTINGS
@given(top_level)
def test_arbitrary_documents_of_the_files_keys(doc: dict) -> None:
    _check(yaml.safe_dump(doc, allow_unicode=True).encode("utf-8", "surrogatepass"))


@SETTINGS
@given(documents, st.lists(st.sampled_from(KEYS), min_size=1, max_size=4, unique=True))
def test_documents_with_anchors_and_aliases(value: object, keys: list[str]) -> None:
    inner = {"a": value, "b": [value, value]}
    text = yaml.safe_dump({k: inner for k in keys}, allow_unicode=True)  # &id001 / *id001
    _check(text.encode("utf-8", "surrogatepass"))
