"""Every bad input of tests/support/bad_inputs.py against the real process (issue 12).

`viresad --config BAD --check` and `viresad replay BAD --out OUT`, as an operator runs them
(`python -m viresad`, a process of its own): exit 2, one `viresad: error: FILE...` line per
problem naming the file (and the line and key where the input has them), no traceback, no
OUT nor temporary file written. A UTF-8 BOM and CRLF line ends are accepted (exit 0).

The processes of the module start together on a small pool (each costs an interpreter and
its imports); each test waits for its own. No wall-clock assertion: a generous timeout.
"""

from __future__ import annotations

import gzip
import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest
from support.bad_inputs import (
    BAD_REPLAYS,
    BAD_TRACES,
    GOOD_TRACES,
    INVALID,
    NOT_CONFIGS,
    NOT_REGULAR,
)

TIMEOUT_S = 60.0


def _writes(data: str | bytes) -> Callable[[Path], object]:
    blob = data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data
    return lambda path: path.write_bytes(blob)


@dataclass(frozen=True)
class Case:
    name: str  # of the input file
    make: Callable[[Path], object]
    argv: Callable[[Path, Path], list[str]]  # (input, out) -> arguments of viresad


def _check(path: Path, out: Path) -> list[str]:
    return ["--config", str(path), "--check"]


def _replay(*flags: str) -> Callable[[Path, Path], list[str]]:
    return lambda path, out: ["replay", str(path), *flags, "--out", str(out)]


CONFIGS = {
    f"config-{i}": (Case("host.yaml", _writes(t), _check), f) for i, (t, f) in enumerate(INVALID)
}
NON_CONFIGS = {
    f"config-{label}": (Case("host.yaml", make, _check), message)
    for label, make, message in NOT_CONFIGS
}
TRACES = {
    f"trace-{i}": (Case("t.csv", _writes(text), _replay()), message)
    for i, (text, message) in enumerate(BAD_TRACES)
}
REPLAYS = {
    f"replay-{i}": (Case(name, _writes(data), _replay(*flags)), message)
    for i, (name, data, flags, message) in enumerate(BAD_REPLAYS)
}
FLAGGED = {f"replay-{i}" for i, (_, _, flags, _) in enumerate(BAD_REPLAYS) if flags}
NON_TRACES = {
    f"trace-{label}": (Case("t.csv", make, _replay()), message)
    for label, make, message in NOT_REGULAR
}
GOOD = {
    f"good-{i}-{name}": Case(name, _writes(blob), _replay())
    for i, data in enumerate(GOOD_TRACES)
    for name, blob in (("t.csv", data), ("t.csv.gz", gzip.compress(data)))
}
ALL: dict[str, Case] = {
    **{
        k: case
        for k, (case, _) in {**CONFIGS, **NON_CONFIGS, **TRACES, **REPLAYS, **NON_TRACES}.items()
    },
    **GOOD,
}


@dataclass(frozen=True)
class Ran:
    path: Path
    out: Path
    proc: Future[subprocess.CompletedProcess[str]]

    def result(self) -> subprocess.CompletedProcess[str]:
        return self.proc.result()


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "viresad", *argv],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        errors="replace",
        timeout=TIMEOUT_S,  # a FIFO that blocks the open fails here, not for ever
    )


@pytest.fixture(scope="module")
def ran(tmp_path_factory) -> Iterator[dict[str, Ran]]:
    root = tmp_path_factory.mktemp("front-doors")
    with ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 2)) as pool:
        started = {}
        for i, (key, case) in enumerate(ALL.items()):
            folder = root / f"case{i}"  # not the key: it may hold a '/'
            folder.mkdir()
            path, out = folder / case.name, folder / "out.csv"
            case.make(path)
            started[key] = Ran(path, out, pool.submit(_run, case.argv(path, out)))
        yield started


def _refused(got: Ran, about_the_file: bool = True) -> list[str]:
    """The stderr lines of a refusal, after what holds for every one of them."""
    proc = got.result()
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.splitlines()
    start = f"viresad: error: {got.path}" if about_the_file else "viresad: error: "
    assert lines and all(line.startswith(start) for line in lines), lines
    assert not got.out.exists(), "OUT written"
    assert {p.name for p in got.path.parent.iterdir()} <= {got.path.name}  # no temp file
    return lines


# whole-file problems: the message has no line (the input has none to give)
_WHOLE_FILE = ("empty configuration", "unacceptable character", "cannot read")


@pytest.mark.parametrize("key", CONFIGS)
def test_an_invalid_config_is_refused_naming_file_line_and_key(ran, key):
    lines = _refused(ran[key])
    _, fragments = CONFIGS[key]
    text = "\n".join(lines)
    assert all(fragment in text for fragment in fragments), (fragments, lines)
    path = re.escape(str(ran[key].path))
    for line in lines:
        assert len(line) < 400 + len(str(ran[key].path)), line[:500]
        if not any(w in line for w in _WHOLE_FILE):
            assert re.match(rf"viresad: error: {path}:\d+:\d+: \S", line), line


UNOPENED = {**NON_CONFIGS, **NON_TRACES}


@pytest.mark.parametrize("key", UNOPENED)
def test_what_is_no_config_or_no_trace_file_is_refused_in_one_line(ran, key):
    _, message = UNOPENED[key]  # a FIFO, a device, a directory, 50 MB, not UTF-8, missing
    assert _refused(ran[key]) == [f"viresad: error: {ran[key].path}{message}"]


@pytest.mark.parametrize("key", TRACES)
def test_a_malformed_trace_is_refused_in_one_line_with_its_line(ran, key):
    [line] = _refused(ran[key])
    _, message = TRACES[key]
    assert message in line, line


@pytest.mark.parametrize("key", REPLAYS)
def test_a_corrupt_gzip_or_a_huge_flag_is_refused_in_one_line(ran, key):
    [line] = _refused(ran[key], about_the_file=key not in FLAGGED)  # a flag's is about it
    _, message = REPLAYS[key]
    assert message in line, line


@pytest.mark.parametrize("key", GOOD)
def test_a_bom_and_crlf_line_ends_are_accepted(ran, key):
    got = ran[key]
    proc = got.result()
    assert proc.returncode == 0, proc.stderr
    rows = got.out.read_text().splitlines()
    assert rows[0] == "time,domain,usage,prediction,allocation"
    assert [r.split(",")[:3] for r in rows[1:]] == [["5", "a", "3.000000"], ["10", "a", "4.000000"]]
