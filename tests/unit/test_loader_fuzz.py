"""The loader on arbitrary input: a valid Config, or a ConfigError of well-formed problems.

Every problem is one line, `file:line:col: key: problem` or `file: problem` for the whole
file; never another exception, never the catch-all "cannot validate" (which would hide a
validator bug). The inputs are the families of tests/support/config_fuzz.py: arbitrary
bytes, arbitrary YAML text, and YAML documents built from the file's own keys, with and
without aliases. This checks the shape of the answer only; the time and memory of the
`--check` process on these inputs, the hostile files of tests/support/bad_inputs.py and
large valid files are measured by benchmarks/bench_loader.py, against issue 12's 1 s and
200 MB.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.config_fuzz import FILES

from viresad.config import Config, ConfigError, load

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


@pytest.mark.parametrize("family", sorted(FILES))
@SETTINGS
@given(data=st.data())
def test_the_loader_answers_every_family_of_inputs(family: str, data: st.DataObject) -> None:
    _check(data.draw(FILES[family], label=family))
