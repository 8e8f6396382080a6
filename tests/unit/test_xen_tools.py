"""Parsers of xl / xentop output, against real captures, constructed fixtures and the mocks."""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.mock_xen import mockxen
from support.paths import MOCK_XEN, TESTS

from viresad.backends.xen_tools import (
    NULL_NAME,
    XenParseError,
    XentopParser,
    XlDomain,
    parse_cpupool_list,
    parse_sched_list,
    parse_sched_listing,
    parse_xl_list,
    parse_xl_listing,
    wrong_scheduler_error,
)

HERE = TESTS
XEN_DATA = HERE / "data" / "xen"
MOCK_DIR = MOCK_XEN
XL = str(MOCK_DIR / "xl")
XENTOP = str(MOCK_DIR / "xentop")
LONG = "a-very-long-domain-name-that-is-more-than-sixty-characters-long-x"
EVIL = "evil$(reboot);rm -rf /"
QUOTED = 'it\'s "quoted"'
UNICODE = "домен-ü"


# ------------------------------------------------------------------ capture fixtures


def _undo_cat_a(text: str) -> str:
    lines = []
    for line in text.split("\n"):
        assert line.endswith("$"), line
        lines.append(line[:-1].replace("^I", "\t"))
    return "\n".join(lines)


def load_capture(name: str) -> list[tuple[str, str, int]]:
    """[(command, output, rc)] of a `### $ cmd` / output / `### rc=N` capture file."""
    text = (XEN_DATA / name).read_text(encoding="utf-8")
    blocks = re.findall(r"^### \$ (.*)\n((?:(?!###).*\n)*?)### rc=(\d+)$", text, re.M)
    out = []
    for cmd, body, rc in blocks:
        body = body.rstrip("\n")
        if "| cat -A" in cmd:
            body = _undo_cat_a(body)
        out.append((cmd, body + "\n" if body else "", int(rc)))
    assert out, name
    return out


def capture(name: str, command: str) -> tuple[str, int]:
    for cmd, body, rc in load_capture(name):
        if cmd == command:
            return body, rc
    raise KeyError(command)


def fixture(name: str) -> str:
    return (XEN_DATA / name).read_bytes().decode("utf-8", "surrogateescape")


HOSTS = [("cap-credit.txt", "credit"), ("cap-credit2.txt", "credit2")]


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_xl_list(cap: str, sched: str) -> None:
    text, rc = capture(cap, "xl list | cat -A")
    assert rc == 0
    assert text.splitlines()[0].count("\t") == 2
    doms = parse_xl_list(text)
    assert [d.name for d in doms] == ["Domain-0", "guest1"]
    dom0, guest = doms
    assert (dom0.domid, dom0.mem_mib, dom0.vcpus, dom0.state) == (0, 1024, 2, "r-----")
    assert (guest.domid, guest.mem_mib, guest.vcpus, guest.cpupool) == (1, 128, 1, None)
    assert guest.time_s == pytest.approx(5.8)
    assert all(d.name_known for d in doms)


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_xl_list_numa_columns_are_refused(cap: str, sched: str) -> None:
    text, _ = capture(cap, "xl list -n")
    with pytest.raises(XenParseError) as info:
        parse_xl_list(text)
    assert info.value.line_no == 1


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_sched_lists(cap: str, sched: str) -> None:
    other = "credit2" if sched == "credit" else "credit"
    mine, rc = capture(cap, f"xl {'sched-credit' if sched == 'credit' else 'sched-credit2'}")
    assert rc == 0
    rows = parse_sched_list(mine)
    assert [(r.name, r.domid, r.weight, r.cap) for r in rows] == [
        ("Domain-0", 0, 256, 0),
        ("guest1", 1, 256, 0),
    ]
    assert {(r.pool, r.scheduler) for r in rows} == {("Pool-0", sched)}
    theirs, rc = capture(cap, f"xl {'sched-credit' if other == 'credit' else 'sched-credit2'}")
    assert (theirs, rc) == ("", 0)  # pools of the other scheduler are skipped silently
    assert parse_sched_list(theirs) == []


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_sched_dash_d(cap: str, sched: str) -> None:
    right = "sched-credit" if sched == "credit" else "sched-credit2"
    wrong = "sched-credit2" if sched == "credit" else "sched-credit"
    text, rc = capture(cap, f"xl {right} -d guest1")
    assert rc == 0
    (row,) = parse_sched_list(text)
    assert (row.name, row.domid, row.cap, row.pool) == ("guest1", 1, 0, None)
    text, rc = capture(cap, f"xl {wrong} -d guest1")
    assert rc == 1
    assert wrong_scheduler_error(text)
    lines = text.splitlines()
    assert lines[0] == f"libxl_domain_sched_params_get returned {sched} not {wrong[6:]}."
    assert parse_sched_list("\n".join(lines[1:])) == []  # the header alone


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_error_texts_are_classified(cap: str, sched: str) -> None:
    right = "sched-credit" if sched == "credit" else "sched-credit2"
    wrong = "sched-credit2" if sched == "credit" else "sched-credit"
    for value in ("50", "150", "-1", "0"):
        text, rc = capture(cap, f"xl {wrong} -d guest1 -c {value}")
        assert rc == 1 and wrong_scheduler_error(text), value
    text, rc = capture(cap, f"xl {right} -d guest1 -c 150")
    assert rc == 1 and not wrong_scheduler_error(text)
    assert "Cpu cap out of range, valid range is from 0 to 100" in text
    for command in ("sched-credit", "sched-credit2"):
        text, rc = capture(cap, f"xl {command} -d nosuch -c 50")
        assert (text, rc) == ("nosuch is an invalid domain identifier (rc=-6)\n", 1)
        assert not wrong_scheduler_error(text)
        text, rc = capture(cap, f"xl {command} -d 99 -c 50")
        assert (text, rc) == ("libxl_domain_sched_params_set failed.\n", 1)
        assert not wrong_scheduler_error(text)


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_xentop_batch_frames(cap: str, sched: str) -> None:
    text, rc = capture(cap, "xentop -b -d 1 -i 3 | cat -A")
    assert rc == 0
    parser = XentopParser()
    frames = [f for f in map(parser.feed_line, text.splitlines(keepends=True)) if f]
    last = parser.flush()
    assert last is not None
    frames.append(last)
    assert len(frames) == 3
    assert all(f.bad_rows == 0 and f.duplicate_rows == 0 for f in frames)
    assert all(f.name_width == 10 for f in frames)
    first = frames[0].by_name()
    assert set(first) == {"Domain-0", "guest1"}
    assert {r.cpu_pct for r in first.values()} == {0.0}  # the first frame is all 0.0
    second = frames[1].by_name()
    assert second["Domain-0"].vcpus == 2 and second["guest1"].vcpus == 1
    assert second["Domain-0"].state == "-----r"
    assert 5.0 < second["Domain-0"].cpu_pct < 20.0
    assert 20.0 < second["guest1"].cpu_pct < 35.0
    assert isinstance(second["guest1"].cpu_s, int)
    assert parser.flush() is None


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_capture_xentop_full_names_and_destroyed_domain(cap: str, sched: str) -> None:
    text, _ = capture(cap, "xentop -b -d 1 -i 2 -f | head -3")
    parser = XentopParser()
    for line in text.splitlines(keepends=True):
        assert parser.feed_line(line) is None
    frame = parser.flush()
    assert frame is not None and [r.name for r in frame.rows] == ["Domain-0", "guest1"]
    text, _ = capture(cap, "xl destroy guest1; sleep 1; xentop -b -i 1")
    parser = XentopParser()
    for line in text.splitlines(keepends=True):
        parser.feed_line(line)
    frame = parser.flush()
    assert frame is not None and [r.name for r in frame.rows] == ["Domain-0"]


# ------------------------------------------------------------------ constructed fixtures


def test_xl_list_awkward_names() -> None:
    doms = parse_xl_list(fixture("xl-list-names.txt"))
    by_id = {d.domid: d for d in doms}
    assert [d.domid for d in doms] == [0, 3, 17, 21, 22, 23, 24, 25]
    assert by_id[3].name == "web server 01"
    assert by_id[17].name == LONG and len(LONG) > 60
    assert by_id[21].name == QUOTED
    assert by_id[22] == XlDomain(EVIL, 22, 512, 2, "--p---", 12.0, None)
    assert by_id[23].name == UNICODE
    assert (by_id[24].name, by_id[24].mem_mib, by_id[24].vcpus) == ("box 7 256 0", 256, 1)
    assert by_id[0].time_s == pytest.approx(1234.5)
    null = by_id[25]
    assert null.name == NULL_NAME and not null.name_known and null.state == "--ps-d"
    assert all(d.name_known for d in doms if d.domid != 25)


def test_xl_list_c_pools_glued_and_with_spaces() -> None:
    doms = {d.domid: d for d in parse_xl_list(fixture("xl-list-c-names.txt"))}
    assert doms[0].cpupool == "Pool-0"
    assert doms[17].name == LONG and doms[17].cpupool == "Pool-0"
    assert doms[21].cpupool == "pool with spaces" and doms[21].time_s == pytest.approx(0.4)
    assert doms[22].name == EVIL and doms[22].cpupool == "pool with spaces"
    assert doms[23].cpupool == "long-pool-name-over-16"
    assert doms[24].name == "box 7 256 0"


def test_cpupool_list_fixture() -> None:
    assert parse_cpupool_list(fixture("cpupool-list.txt")) == {
        "Pool-0": "credit2",
        "pool with spaces": "credit",
        "long-pool-name-over-16": "credit2",
        "rt": "rtds",
    }


def test_sched_lists_with_several_pools() -> None:
    rows = parse_sched_list(fixture("sched-credit-pools.txt"))
    assert [(r.name, r.domid, r.weight, r.cap, r.pool, r.scheduler) for r in rows] == [
        (QUOTED, 21, 256, 50, "pool with spaces", "credit"),
        (EVIL, 22, 512, 0, "pool with spaces", "credit"),
        ("box 7 256 0", 24, 256, 100, "other", None),
    ]
    rows = parse_sched_list(fixture("sched-credit2-pools.txt"))
    assert [(r.name, r.domid, r.cap, r.pool) for r in rows] == [
        ("Domain-0", 0, 0, "Pool-0"),
        ("web server 01", 3, 150, "Pool-0"),
        (LONG, 17, 25, "Pool-0"),
        (NULL_NAME, 25, 0, "Pool-0"),
        (UNICODE, 23, 400, "long-pool-name-over-16"),
    ]
    assert not rows[3].name_known and rows[4].scheduler == "credit2"


def _feed_all(parser: XentopParser, text: str) -> list:
    frames = [f for f in map(parser.feed_line, text.splitlines(keepends=True)) if f]
    last = parser.flush()
    return [*frames, last] if last else frames


def test_xentop_widened_frames_duplicates_and_bad_rows() -> None:
    frames = _feed_all(XentopParser(), fixture("xentop-f-frames.txt"))
    assert len(frames) == 3
    assert {f.name_width for f in frames} == {len(LONG.encode())}
    first, second, third = frames
    names = ["Domain-0", EVIL, QUOTED, "web server 01", LONG, UNICODE]
    assert [r.name for r in first.rows] == names
    assert (first.bad_rows, first.duplicate_rows) == (0, 0)
    # the duplicate of "web server 01" is dropped (first one kept); garbage and the
    # too-wide row are counted, not raised
    assert [r.name for r in second.rows] == names
    assert (second.bad_rows, second.duplicate_rows) == (2, 1)
    web = second.by_name()["web server 01"]
    assert (web.cpu_s, web.cpu_pct, web.vcpus, web.state) == (31, 45.0, 2, "--b---")
    assert second.by_name()["Domain-0"].cpu_pct == 12.5  # MAXMEM "no limit" merged
    assert second.by_name()[QUOTED].cpu_pct == 3.1  # VBD_OO "-"
    assert second.by_name()[UNICODE].cpu_pct == 99.9  # padded by bytes
    assert third.by_name()["web server 01"].cpu_pct == 150.5  # NET columns widened


def test_xentop_partial_frame_and_orphans() -> None:
    parser = XentopParser()
    assert parser.feed_line("  Domain-0 -----r 1 2.0 ...\n") is None
    assert parser.orphan_rows == 1 and not parser.in_frame
    frames = _feed_all(parser, fixture("xentop-partial.txt"))
    (frame,) = frames
    assert [r.name for r in frame.rows] == ["Domain-0"]
    assert frame.bad_rows == 1  # the row cut in the middle


def test_xentop_row_edge_cases() -> None:
    width = 10
    good = mockxen.xentop_row(
        {"name": "g", "domid": 1, "vcpus": 3}, width, True, 7, 12.5, 1024
    ).decode()
    row = XentopParser.parse_row(good, width)
    assert row is not None and (row.name, row.cpu_s, row.cpu_pct, row.vcpus) == ("g", 7, 12.5, 3)
    assert XentopParser.parse_row(good.replace("--b---", "-x----"), width) is None
    assert XentopParser.parse_row(good.replace("12.5", "nan"), width) is None
    assert XentopParser.parse_row(good.rstrip("\n") + " 9\n", width) is None  # 19 cells
    assert XentopParser.parse_row(good, width - 2) is None  # not aligned with the header
    assert XentopParser.parse_row(" " * 30, width) is None
    assert XentopParser.parse_row("", width) is None
    assert XentopParser.header_width("NAME STATE") is None


@pytest.mark.parametrize(
    ("text", "line_no"),
    [
        ("", 0),
        ("\n\n", 0),
        ("Domain-0                                     0  1024     2     r-----      29.7\n", 1),
        ("Name ID Mem VCPUs State\n", 1),
    ],
)
def test_xl_list_missing_header(text: str, line_no: int) -> None:
    with pytest.raises(XenParseError) as info:
        parse_xl_list(text)
    assert info.value.line_no == line_no


def test_xl_list_malformed_rows() -> None:
    text, _ = capture("cap-credit.txt", "xl list | cat -A")
    header, dom0, guest = text.splitlines()
    bad_rows = [
        dom0.replace("     0  1024", "     x  1024"),  # non-integer domid
        dom0.replace("  1024     2", "  1024"),  # a column missing
        dom0[:50],  # truncated
        dom0 + "   Pool-0",  # extra column without -c
        dom0.replace("r-----", "r-?---"),  # impossible state
        dom0.replace("29.7", "29"),  # not %8.1f
    ]
    for bad in bad_rows:
        with pytest.raises(XenParseError) as info:
            parse_xl_list("\n".join([header, guest, bad]) + "\n")
        assert info.value.line_no == 3, bad
        assert info.value.line == bad
    with pytest.raises(XenParseError, match="duplicate domid"):
        parse_xl_list("\n".join([header, dom0, dom0]) + "\n")
    with pytest.raises(XenParseError, match="truncated output"):
        parse_xl_list("\n".join([header, guest, dom0]))  # xl always ends its last row
    with pytest.raises(XenParseError, match="missing Cpupool"):
        parse_xl_list(header + "         Cpupool\n" + dom0 + "\n")


def test_sched_and_cpupool_malformed() -> None:
    header = "Name                                ID Weight  Cap"
    row = "guest1                               1    256    0"
    with pytest.raises(XenParseError, match="before the"):
        parse_sched_list(row + "\n")
    with pytest.raises(XenParseError) as info:
        parse_sched_list("\n".join([header, row, "guest2   2  256"]))
    assert info.value.line_no == 3
    with pytest.raises(XenParseError):
        parse_sched_list("Cpupool Pool-0: ratelimit=abc\n" + header + "\n" + row)
    with pytest.raises(XenParseError):
        parse_cpupool_list("")
    with pytest.raises(XenParseError):
        parse_cpupool_list(fixture("cpupool-list.txt") + "Pool-9  x credit y 1\n")
    assert not wrong_scheduler_error("")


# ------------------------------------------------------------------ robustness (hypothesis)

NAMES = st.text(
    alphabet=st.characters(blacklist_characters="\n\r", blacklist_categories=("Cs",)),
    min_size=1,
    max_size=80,
).filter(lambda s: s.strip() == s and s not in ("", NULL_NAME))


@settings(max_examples=200, deadline=None)
@given(names=st.lists(NAMES, min_size=1, max_size=6, unique=True))
def test_roundtrip_arbitrary_names(names: list[str]) -> None:
    state = {
        "pools": {"Pool-0": {"sched": "credit", "cpus": 2}, "p 2": {"sched": "credit2"}},
        "domains": [
            {"name": n, "domid": i + 1, "pool": "p 2" if i % 2 else "Pool-0", "cap": i}
            for i, n in enumerate(names)
        ],
    }
    for with_pool in (False, True):
        text = mockxen.xl_list(state, with_pool).decode("utf-8", "surrogateescape")
        doms = parse_xl_list(text)
        assert [d.name for d in doms] == names
        if with_pool:
            assert [d.cpupool for d in doms] == [
                "p 2" if i % 2 else "Pool-0" for i in range(len(names))
            ]
    rows = []
    for sched in ("credit", "credit2"):
        rc, out, _ = mockxen.xl_sched(state, "/nonexistent", sched, [])
        assert rc == 0
        rows += parse_sched_list(out.decode("utf-8", "surrogateescape"))
    assert sorted((r.domid, r.name, r.cap) for r in rows) == [
        (i + 1, n, i) for i, n in enumerate(names)
    ]
    width = max(10, *(len(n.encode()) for n in names))
    lines = [mockxen.xentop_header(width)] + [
        mockxen.xentop_row({"name": n, "domid": i + 1}, width, True, i, 1.5, 4096)
        for i, n in enumerate(names)
    ]
    parser = XentopParser()
    for line in lines:
        assert parser.feed_line(line.decode("utf-8", "surrogateescape")) is None
    frame = parser.flush()
    assert frame is not None and frame.bad_rows == 0
    assert [r.name for r in frame.rows] == names


@settings(max_examples=300, deadline=None)
@given(lines=st.lists(st.text(max_size=300), max_size=20))
def test_parsers_never_raise_anything_else(lines: list[str]) -> None:
    text = "\n".join(lines)
    for parse in (parse_xl_list, parse_cpupool_list, parse_sched_list):
        with contextlib.suppress(XenParseError):
            parse(text)
    parser = XentopParser()
    parser.feed_line(mockxen.xentop_header(10).decode())
    for line in lines:
        parser.feed_line(line)  # never raises
    frame = parser.flush()
    assert frame is not None
    assert len(frame.rows) + frame.bad_rows + frame.duplicate_rows <= len(lines)


# ------------------------------------------------------------------ the mocks


def _host_state(sched: str, path: Path) -> dict:
    state = {
        "pools": {"Pool-0": {"sched": sched, "cpus": 2}},
        "total_mem_mib": 2047.5,
        "calls_log": str(path) + ".calls",
        "domains": [
            {
                "name": "Domain-0",
                "domid": 0,
                "mem": 1024,
                "vcpus": 2,
                "cpu_seconds": 43,
                "maxmem_mib": 1024,
                "state": "running",
                "demand_pct": 10,
            },
            {
                "name": "guest1",
                "domid": 1,
                "mem": 128,
                "vcpus": 1,
                "cpu_seconds": 15,
                "state": "idle",
                "demand_pct": 27,
            },
        ],
    }
    mockxen.write_state(str(path), state)
    return state


def _run(argv: list[str], state_path: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, mockxen.STATE_ENV: str(state_path)}
    return subprocess.run(
        argv, env=env, capture_output=True, text=True, errors="surrogateescape", timeout=20
    )


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_mock_xl_replays_the_captures(cap: str, sched: str, tmp_path: Path) -> None:
    """Every `xl sched-*` block of a real capture, replayed in order on the mock."""
    state_path = tmp_path / "state.json"
    _host_state(sched, state_path)
    replayed = 0
    for command, body, rc in load_capture(cap):
        if not command.startswith("xl sched-"):
            continue
        outputs, codes = [], []
        for part in command.split("; "):
            if part.startswith("sleep"):
                codes.append(0)
                continue
            done = _run([XL, *part.split()[1:]], state_path)
            outputs += done.stderr.splitlines() + done.stdout.splitlines()
            codes.append(done.returncode)
        assert sorted(outputs) == sorted(body.splitlines()), command
        assert codes[-1] == rc, command
        replayed += 1
    assert replayed >= 18
    calls = mockxen.read_calls(str(state_path) + ".calls")
    assert calls[0]["argv"] == ["xl", "sched-credit2"]
    assert isinstance(calls[0]["time"], float)


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_mock_xl_list_and_pools_match_the_captures(cap: str, sched: str, tmp_path: Path) -> None:
    state_path = tmp_path / "state.json"
    state = _host_state(sched, state_path)
    text, _ = capture(cap, "xl list | cat -A")
    real = text.splitlines()
    for dom, line in zip(state["domains"], real[1:], strict=True):
        dom["cpu_seconds"] = float(line.split()[-1])
    state["domains"][1]["state"] = "running"
    mockxen.write_state(str(state_path), state)
    assert _run([XL, "list"], state_path).stdout.splitlines() == real
    listed = _run([XL, "list", "-c"], state_path).stdout
    assert listed.splitlines()[0] == real[0] + "         Cpupool"
    assert [d.cpupool for d in parse_xl_list(listed)] == ["Pool-0", "Pool-0"]
    pools = _run([XL, "cpupool-list"], state_path).stdout
    assert parse_cpupool_list(pools) == {"Pool-0": sched}
    assert pools.splitlines()[1] == f"Pool-0               2 {sched:>9}       y          2"
    info = _run([XL, "info"], state_path).stdout
    assert f"xen_scheduler          : {sched}" in info.splitlines()


@pytest.mark.parametrize(("cap", "sched"), HOSTS)
def test_mock_xentop_first_frame_matches_the_capture(cap: str, sched: str, tmp_path: Path) -> None:
    state_path = tmp_path / "state.json"
    state = _host_state(sched, state_path)
    text, _ = capture(cap, "xentop -b -d 1 -i 3 | cat -A")
    real = text.splitlines()[:3]
    for dom, line in zip(state["domains"], real[1:], strict=True):
        dom["cpu_seconds"] = int(line.split()[2])
    mockxen.write_state(str(state_path), state)
    done = _run([XENTOP, "-b", "-d", "1", "-i", "1"], state_path)
    assert done.returncode == 0
    assert done.stdout.splitlines() == real
    done = _run([XENTOP, "-b", "-f", "-d", "1", "-i", "1"], state_path)
    assert done.stdout.splitlines() == real  # short names: -f keeps 10 columns


def test_mock_xl_cap_semantics(tmp_path: Path) -> None:
    state_path = tmp_path / "state.json"
    state = _host_state("credit2", state_path)
    state["domains"][1].update(max_vcpus=3, vcpus=1, cap=40)
    mockxen.write_state(str(state_path), state)

    def cap_of() -> int:
        return mockxen.read_state(str(state_path))["domains"][1]["cap"]

    def xl(*args: str) -> subprocess.CompletedProcess[str]:
        return _run([XL, *args], state_path)

    assert xl("sched-credit2", "-d", "1", "-c", "-1").returncode == 0 and cap_of() == 40
    assert xl("sched-credit2", "-d", "guest1", "-c", "300").returncode == 0 and cap_of() == 300
    bad = xl("sched-credit2", "-d", "1", "-c", "301")
    assert bad.returncode == 1 and cap_of() == 300
    assert "valid range is from 0 to 300 for specified number of vcpus" in bad.stderr
    assert xl("sched-credit2", "-d", "1", "-c", "abc").returncode == 0 and cap_of() == 0
    assert xl("sched-credit2", "--domain=1", "--cap", "4294967346").returncode == 0
    assert cap_of() == 50  # strtol then int truncation
    shown = xl("sched-credit2", "-d", "guest1").stdout
    assert parse_sched_list(shown)[0].cap == 50
    assert xl("sched-credit2", "-c", "5").stderr == "Must specify a domain.\n"
    assert xl("sched-credit2", "-d", "7", "-c", "5").stderr == (
        "libxl_domain_sched_params_set failed.\n"
    )
    gone = xl("sched-credit2", "-d", "g u e s t", "-c", "5")
    assert gone.stderr == "g u e s t is an invalid domain identifier (rc=-6)\n"
    assert xl("nosuch").returncode == 1


def test_mock_xl_faults(tmp_path: Path) -> None:
    state_path = tmp_path / "state.json"
    state = _host_state("credit", state_path)
    state["faults"] = {
        "list": {"truncate": True, "every": 2},
        "cpupool-list": {"garbage": True},
        "sched-credit": {"exit_code": 3, "stderr": mockxen.NO_XEN_STDERR, "match": ["-c"]},
        "info": {"hang_s": 3.0, "times": 1},
    }
    mockxen.write_state(str(state_path), state)
    assert parse_xl_list(_run([XL, "list"], state_path).stdout)
    with pytest.raises(XenParseError):
        parse_xl_list(_run([XL, "list"], state_path).stdout)  # 2nd call: truncated
    assert parse_xl_list(_run([XL, "list"], state_path).stdout)
    with pytest.raises(XenParseError):
        parse_cpupool_list(_run([XL, "cpupool-list"], state_path).stdout)
    failed = _run([XL, "sched-credit", "-d", "1", "-c", "5"], state_path)
    assert failed.returncode == 3 and failed.stderr.endswith("cannot init xl context\n")
    assert _run([XL, "sched-credit"], state_path).returncode == 0  # no -c: no fault
    t0 = time.monotonic()
    _run([XL, "info"], state_path)
    assert time.monotonic() - t0 >= 3.0
    t0 = time.monotonic()
    _run([XL, "info"], state_path)  # times=1: the fault fired once
    assert time.monotonic() - t0 < 3.0  # a mock call is ~0.1 s, even on a loaded machine
    calls = [c["argv"][1:] for c in mockxen.read_calls(str(state_path) + ".calls")]
    assert calls[:3] == [["list"]] * 3
    assert ["sched-credit", "-d", "1", "-c", "5"] in calls


def test_mock_xentop_names_cpu_and_faults(tmp_path: Path) -> None:
    state_path = tmp_path / "state.json"
    state = {
        "pools": {"Pool-0": {"sched": "credit2", "cpus": 8}},
        "xentop": {"delay_s": 0.1},
        "domains": [
            {"name": "Domain-0", "domid": 0, "vcpus": 2, "demand_pct": 20},
            {"name": LONG, "domid": 5, "vcpus": 2, "max_vcpus": 4, "demand_pct": 300, "cap": 150},
            {"name": "beta", "domid": 6, "demand_pct": 80},
            {"name": "Alpha", "domid": 7, "demand_pct": 500},
            {"name": None, "domid": 8},
        ],
        "faults": {"xentop": {"duplicate_rows": True, "unknown_domain": "ghost"}},
    }
    mockxen.write_state(str(state_path), state)
    done = _run([XENTOP, "-b", "-f", "-d", "1", "-i", "3"], state_path)
    frames = _feed_all(XentopParser(), done.stdout)
    assert len(frames) == 3
    assert [r.name for r in frames[0].rows] == [LONG, "Alpha", "beta", "Domain-0", "ghost"]
    assert frames[0].name_width == len(LONG)
    assert all(f.duplicate_rows == 5 for f in frames)
    assert {r.cpu_pct for r in frames[0].rows} == {0.0}
    last = frames[2].by_name()
    assert last[LONG].cpu_pct == pytest.approx(150.0, abs=0.2)  # demand limited by the cap
    assert last[LONG].vcpus == 4  # VCPUS is max_vcpu_id + 1
    assert last["Alpha"].cpu_pct == pytest.approx(100.0, abs=0.2)  # one online vCPU
    assert last["beta"].cpu_pct == pytest.approx(80.0, abs=0.2)
    short = _run([XENTOP, "-b", "-d", "1", "-i", "1"], state_path).stdout
    assert "a-very-lon -----r" in short  # "%10.10s" without -f
    state["faults"] = {"xentop": {"partial_frame_at": 2, "bad_row": True}}
    mockxen.write_state(str(state_path), state)
    done = _run([XENTOP, "-b", "-f", "-d", "1"], state_path)
    assert done.returncode == 1 and not done.stdout.endswith("\n")
    frames = _feed_all(XentopParser(), done.stdout)
    assert len(frames) == 2 and frames[0].bad_rows == 1 and frames[1].bad_rows == 1
    assert len(frames[1].rows) < len(frames[0].rows) == 4
    state["faults"] = {"xentop": {"die_after_frames": 1, "exit_code": 2}}
    mockxen.write_state(str(state_path), state)
    done = _run([XENTOP, "-b", "-f", "-d", "1"], state_path)
    assert done.returncode == 2 and len(_feed_all(XentopParser(), done.stdout)) == 1
    assert done.stderr == "Failed to retrieve statistics from libxenstat\n"


def test_mock_xentop_exits_0_on_sigterm(tmp_path: Path) -> None:
    state_path = tmp_path / "state.json"
    _host_state("credit", state_path)
    env = {**os.environ, mockxen.STATE_ENV: str(state_path)}
    proc = subprocess.Popen(
        [XENTOP, "-b", "-f", "-d", "5"], env=env, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().split()[0] == "NAME"
    proc.terminate()
    assert proc.wait(timeout=5) == 0
    proc.stdout.close()


def test_mock_helpers(tmp_path: Path) -> None:
    path = tmp_path / "s.json"
    mockxen.write_state(str(path), {"domains": [{"name": "ü", "domid": 1}]})
    assert json.loads(path.read_text(encoding="utf-8"))["domains"][0]["name"] == "ü"
    assert mockxen.read_calls(str(tmp_path / "missing")) == []
    assert mockxen.c_strtol_int("  -12abc") == -12
    assert mockxen.c_strtol_int("99999999999999999999") == -1  # LONG_MAX -> (int)-1
    assert mockxen.c_strtol_int("-99999999999999999999") == 0  # LONG_MIN -> (int)0
    assert sys.executable  # the mocks run under /usr/bin/env python3


def test_one_bad_xl_list_row_is_skipped_and_the_others_are_kept() -> None:
    text, _ = capture("cap-credit.txt", "xl list | cat -A")
    header, dom0, guest = text.splitlines()
    # a domain named "web\nevil" (xl prints names verbatim) between two good rows
    odd = "web\nevil".ljust(40) + "     7   512     1     -b----       3.0"
    listing = parse_xl_listing("\n".join([header, dom0, odd, guest]) + "\n")
    assert [e.line_no for e in listing.bad_rows] == [3]
    assert "malformed" in listing.bad_rows[0].reason
    doms = {d.domid: d for d in listing.domains}
    assert set(doms) == {0, 7, next(d.domid for d in parse_xl_list(header + "\n" + guest + "\n"))}
    assert doms[7].name == "evil" and not doms[7].name_known  # a fragment: never acted on
    assert all(d.name_known for i, d in doms.items() if i != 7)


def test_a_duplicated_domid_costs_both_rows_their_name_not_the_listing() -> None:
    text, _ = capture("cap-credit.txt", "xl list | cat -A")
    header, dom0, guest = text.splitlines()
    listing = parse_xl_listing("\n".join([header, dom0, guest, guest]) + "\n")
    assert [e.reason for e in listing.bad_rows] == [
        "duplicate domid " + str(listing.domains[1].domid)
    ]
    known = {d.domid: d.name_known for d in listing.domains}
    assert known[0] and list(known.values()).count(False) == 1


def test_a_sched_row_of_a_name_with_a_newline_costs_only_that_domain() -> None:
    text, _ = capture("cap-credit2.txt", "xl sched-credit2")
    header_at = next(i for i, line in enumerate(text.splitlines()) if line.startswith("Name"))
    lines = text.splitlines()
    odd = ["odd", "row".ljust(33) + "    7    256   40"]  # "odd\nrow", domid 7, cap 40
    text = "\n".join([*lines[: header_at + 2], *odd, *lines[header_at + 2 :]]) + "\n"
    rows, bad = parse_sched_listing(text)
    assert [(r.name, r.domid) for r in rows] == [("Domain-0", 0), ("guest1", 1)]
    assert [e.reason for e in bad] == [
        "malformed sched row",
        "row after a malformed one (a name's tail?)",
    ]
    with pytest.raises(XenParseError):
        parse_sched_list(text)  # the strict parser still names the first bad row
    with pytest.raises(XenParseError):
        parse_sched_listing("<html>502 Bad Gateway</html>\n")  # no header: not a listing
