"""Hypothesis strategies of config files for the loader: shared by tests/unit/test_loader_fuzz.py
(the shape of every answer) and benchmarks/bench_loader.py (its time and memory).

FILES maps a family to a strategy of file contents (bytes): arbitrary bytes, arbitrary YAML
text, YAML documents built from the file's own keys (with the values that once crashed the
validator: huge integers, inf, timestamps, strings where numbers belong), and the same with
anchors and aliases. Examples are bounded (a few KiB) to keep the test fast.
"""

from __future__ import annotations

import dataclasses

import yaml
from hypothesis import strategies as st

from viresad import backends
from viresad.config import Config, MetricsConfig
from viresad.params import FilterParams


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


def _utf8(text: str) -> bytes:
    return text.encode("utf-8", "surrogatepass")


def _anchored(value_and_keys: tuple[object, list[str]]) -> bytes:
    value, keys = value_and_keys
    inner = {"a": value, "b": [value, value]}
    return _utf8(yaml.safe_dump({k: inner for k in keys}, allow_unicode=True))  # &id001 / *id001


FILES = {
    "arbitrary bytes": st.binary(max_size=2000),
    "arbitrary YAML text": yaml_text.map(_utf8),
    "documents of the file's keys": top_level.map(
        lambda doc: _utf8(yaml.safe_dump(doc, allow_unicode=True))
    ),
    "documents with anchors and aliases": st.tuples(
        documents, st.lists(st.sampled_from(KEYS), min_size=1, max_size=4, unique=True)
    ).map(_anchored),
}
