"""Inputs every front door must refuse: shared by the unit tests, the real-process tests
(tests/integration/test_front_doors.py) and the benchmarks (reliability.py, bench_loader.py).

INVALID: configurations `viresad --check` rejects (exit 2) with a message naming the file,
line and key path, by family in INVALID_FAMILIES. NOT_CONFIGS: paths that are no config
file at all (too large, a FIFO, a device, not UTF-8), refused naming the file.
BAD_TRACES: traces `viresad replay` rejects (exit 2) naming the file; BAD_REPLAYS the same
for binary files (gzip) and flags; NOT_REGULAR what neither front door opens;
GOOD_TRACES what replay must accept.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from viresad.config import MAX_CONFIG_BYTES, MAX_DEPTH, MAX_NODES

# 9^9 = 387 million strings once expanded, in 342 bytes
BILLION_LAUGHS = "a: &a ['lol','lol','lol','lol','lol','lol','lol','lol','lol']\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{','.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(8)
)

# flat files past MAX_NODES values, which the composer stops as it goes (each 0.4 to 0.8 MB)
LONG_LISTS = [
    "exclude: [" + "a," * (4 * MAX_NODES) + "a]\n",  # flow
    "exclude:\n" + "- a\n" * (4 * MAX_NODES),  # block
    "exclude: [" + "{}," * (4 * MAX_NODES) + "{}]\n",
]

# (yaml text, expected fragments of the error: key path and problem), by family
INVALID_FAMILIES: dict[str, list[tuple[str, list[str]]]] = {
    "rules and types": [
        ("backend: hyperv\n", ["1:", "backend", "must be one of xen, fake"]),
        ("bogus: 1\n", ["bogus", "unknown key"]),
        ("controller:\n  filtr: kalman\n", ["2:", "controller.filtr", "unknown key"]),
        ("controller:\n  c: 0\n", ["controller.c", "must be in (0, 1]"]),
        ("controller:\n  c: 1.5\n", ["controller.c", "(0, 1]"]),
        ("controller:\n  filter: hinf\n  theta: 1.0\n", ["controller.theta", "1/v"]),
        ("controller:\n  v: 0\n", ["controller.v", "(0, 1000000000]"]),
        ("controller:\n  p0: -1\n", ["controller.p0", "(0, 1000000000]"]),
        ("controller:\n  sigma: 0\n", ["controller.sigma", "(0, 1000000]"]),
        ("controller:\n  window: 1\n", ["controller.window", "integer in [2, 1000]"]),
        ("controller:\n  window: 2.5\n", ["controller.window", "must be an integer"]),
        ("controller:\n  a_min: 80\n  a_max: 50\n", ["controller.a_min", "<= a_max"]),
        ("controller:\n  x0: 500\n", ["controller.x0", "[0, a_max"]),
        ("controller:\n  c: yes\n", ["controller.c", "must be a number, got bool"]),
        ("controller:\n  p0: 1e3\n", ["controller.p0", "YAML 1.1 reads this as a string"]),
        ("controller:\n  clamp_state: maybe\n", ["controller.clamp_state", "true or false"]),
        ("controller: 5\n", ["controller", "must be a mapping"]),
        (
            "controller:\n  filter: adaptive\n  predictor: adaptive\n",
            ["controller.predictor", "must be one of kalman, hinf, mcckf, last"],
        ),
        ("controller:\n  target_exceedance: 0\n", ["controller.target_exceedance", "(0, 0.5]"]),
        ("controller:\n  c_min: 0.9\n  c_max: 0.8\n", ["controller.c_min", "<= c_max"]),
        ("controller:\n  c_max: 1.2\n", ["controller.c_max", "(0, 1]"]),
        ("controller:\n  max_drop: 0\n", ["controller.max_drop", "(0, 1]"]),
        ("controller:\n  saturation_growth: 0.5\n", ["controller.saturation_growth", "[1, 10]"]),
        ("controller:\n  saturation_margin: 0.5\n", ["controller.saturation_margin", "[0, 0.5)"]),
        ("controller:\n  throttle_threshold: 0\n", ["controller.throttle_threshold", "(0, 1]"]),
        ("controller:\n  error_window: 4\n", ["controller.error_window", "integer in [5, 1000]"]),
        ("controller:\n  v_window: 2\n", ["controller.v_window", "integer in [3, 1000]"]),
        ("controller:\n  estimate_v: 1\n", ["controller.estimate_v", "true or false"]),
        (
            "controller:\n  filter: adaptive\n  predictor: hinf\n  theta: 1.5\n",
            ["controller.theta", "1/v"],
        ),
        (
            "groups:\n  g: {domains: [a, b], filter: adaptive}\n",
            ["groups.g.filter", "per domain (SISO) only"],
        ),
        ("interval: 7\nsample_period: 2\n", ["interval", "whole multiple of sample_period"]),
        ("interval: -5\n", ["interval", "[0.001, 86400]"]),
        ("backend: xen\nsample_period: 0.5\ninterval: 5\n", ["sample_period", "whole seconds"]),
        ("xen:\n  xl: xl\n", ["xen.xl", "absolute path"]),
        ("xen:\n  timeout_s: 0\n", ["xen.timeout_s", "(0, 300]"]),
        ("exclude: web\n", ["exclude", "list of domain names"]),
        ("exclude: [web, web]\n", ["exclude.1", "listed twice"]),
        ("exclude: [web]\ndomains:\n  web: {c: 0.5}\n", ["domains.web", "also listed in exclude"]),
        ("groups:\n  g: {domains: [a]}\n", ["groups.g.domains", "at least 2"]),
        ("groups:\n  g: {filter: kalman}\n", ["groups.g", "needs a 'domains' list"]),
        (
            "groups:\n  g: {domains: [a, b]}\n  h: {domains: [b, c]}\n",
            ["groups.h.domains", "already in group 'g'"],
        ),
        ("domains:\n  a: {c: 0.5}\ngroups:\n  g: {domains: [a, b]}\n", ["own entry under domains"]),
        ("metrics:\n  listen: localhost\n", ["metrics.listen", "HOST:PORT"]),
        ("on_exit: explode\n", ["on_exit", "leave, restore, uncap"]),
        ("dry_run: 1\n", ["dry_run", "true or false"]),
        ("log_level: loud\n", ["log_level", "must be one of"]),
        ("backend: fake\nbackend: xen\n", ["2:1", "backend", "duplicate key (first at line 1)"]),
        ("controller:\n  c: 0.8\n  c: 0.9\n", ["3:3", "controller.c", "duplicate key"]),
        ("fake:\n  speedup: 0\n", ["fake.speedup", "in (0, 1000]"]),
        ("fake:\n  speedup: 1.0e+300\n", ["fake.speedup", "in (0, 1000]"]),
        ("fake:\n  seed: -1\n", ["fake.seed", "got -1"]),
        ("fake:\n  domains:\n    web: {vcpus: 0}\n", ["fake.domains.web.vcpus", "in [1, 4096]"]),
        (
            "fake:\n  domains:\n    web: {demand: {model: wave}}\n",
            ["fake.domains.web.demand.model", "must be one of"],
        ),
        (
            "fake:\n  domains:\n    web: {demand: {model: constant, step_pct: 3}}\n",
            ["fake.domains.web.demand.step_pct", "unknown key"],
        ),
        (
            "fake:\n  domains:\n    web: {demand: {model: trace, path: rel.csv}}\n",
            ["demand.path", "absolute path"],
        ),
        ("- a\n- b\n", ["must be a YAML mapping"]),
    ],
    # numbers that would later overflow a sleep, an allocation or a float (issue 12)
    "numbers past their range": [
        ("sample_period: 1.0e+300\ninterval: 1.0e+300\n", ["sample_period", "[0.001, 3600]"]),
        ("interval: 1.0e+20\n", ["interval", "[0.001, 86400]"]),
        ("xen:\n  timeout_s: 1.0e+30\n", ["xen.timeout_s", "(0, 300]"]),
        ("controller:\n  window: 1000000000\n", ["controller.window", "[2, 1000]"]),
        ("controller:\n  v_window: 100000000\n", ["controller.v_window", "[3, 1000]"]),
        ("controller:\n  error_window: 100000000\n", ["controller.error_window", "[5, 1000]"]),
        ("controller:\n  p0: 1.0e+300\n", ["controller.p0", "(0, 1000000000]"]),
        ("controller:\n  w0: 1.0e+300\n", ["controller.w0", "[0, 1000000000]"]),
        ("controller:\n  v: 1.0e+300\n", ["controller.v", "(0, 1000000000]"]),
        ("controller:\n  a_max: 1.0e+300\n", ["controller.a_max", "(0, 409600]"]),
        ("controller:\n  a_min: 1.0e+300\n", ["controller.a_min", "(0, 409600]"]),
        ("controller:\n  x0: 1.0e+300\n", ["controller.x0", "[0, 409600]"]),
        ("controller:\n  sigma: 1.0e+300\n", ["controller.sigma", "(0, 1000000]"]),
        ("controller:\n  theta: 1.0e+300\n", ["controller.theta", "[0, 1000000]"]),
        ("min_cap_change: 10000000000000\n", ["min_cap_change", "[1, 409600]"]),
        ("controller:\n  p0: " + "9" * 400 + "\n", ["controller.p0", "an integer of 400 digits"]),
    ],
    # integers Python refuses to print (over 4300 digits), and long strings: one short line
    "huge integers and long strings": [
        (
            "? 0x" + "f" * 5000 + "\n: 1\n",
            ["1:3", "a key must be a name", "integer of 6021 digits"],
        ),
        (
            "domains:\n  ? 0x" + "f" * 5000 + "\n  : {c: 0.5}\n",
            ["2:5", "a key must be a name", "an integer of 6021 digits"],
        ),
        ("interval: 0x" + "f" * 5000 + "\n", ["1:1", "interval", "an integer of 6021 digits"]),
        ("log_level: 0x" + "f" * 5000 + "\n", ["1:1", "log_level", "an integer of 6021 digits"]),
        ("controller:\n  p0: 0x" + "f" * 4000 + "\n", ["2:3", "controller.p0", "of 4817 digits"]),
        ("min_cap_change: 1" + "0" * 4000 + "\n", ["min_cap_change", "an integer of 4001 digits"]),
        ("log_level: " + "x" * 5000 + "\n", ["1:1", "log_level", "must be one of", "xxx..."]),
        ("exclude: [" + "x" * 5000 + ", " + "x" * 5000 + "]\n", ["exclude.1", "listed twice"]),
        ("metrics:\n  listen: " + "x" * 5000 + "\n", ["metrics.listen", "HOST:PORT"]),
        ("state_file: " + "x" * 5000 + "\n", ["state_file", "absolute path"]),
        ("? " + "x" * 5000 + "\n: 1\n", ["1:3", "xxx...: unknown key"]),  # explicit: YAML allows it
        (
            "exclude: [" + "x" * 5000 + "]\ngroups:\n  g: {domains: [" + "x" * 5000 + ", b]}\n",
            ["excluded"],
        ),
        ("metrics:\n  listen: 'localhost:99999999999'\n", ["metrics.listen", "HOST:PORT"]),
        ("metrics:\n  listen: 'localhost:\u00b2'\n", ["metrics.listen", "HOST:PORT"]),
        ("metrics:\n  listen: 9717\n", ["metrics.listen", "must be a string"]),
    ],
    "YAML syntax and empty files": [
        ("controller: [1, 2\n", ["not valid YAML"]),
        ("", ["empty configuration"]),
        ("# only a comment\n", ["empty configuration"]),
    ],
    # YAML that once crashed or hung the validator (issue 12)
    "YAML tags, keys and odd scalars": [
        ("? [a, b]\n: 1\n", ["a key must be a plain value"]),
        ("controller: {p0: 2020-13-45}\n", ["cannot read the value '2020-13-45'"]),
        ("controller: {p0: !!int xyz}\n", ["cannot read the value 'xyz'"]),
        ("controller: {p0: !!int ''}\n", ["cannot read the value ''"]),
        ("controller: {clamp_state: !!bool maybe}\n", ["cannot read the value 'maybe'"]),
        ("controller: {p0: !!python/object:os.system x}\n", ["could not determine a constructor"]),
        ("controller: {p0: " + "1" * 5000 + "}\n", ["cannot read the value"]),
        ("backend: fake\n\x00\n", ["not valid YAML"]),
        ("controller: {p0: 1" + "0" * 400 + ".0}\n", ["controller.p0: must be a finite number"]),
        ("sample_period: 1e400\n", ["YAML 1.1 reads this as a string"]),
        ("metrics: {listen: 'localhost:\u0669\u0667\u0661\u0667'}\n", ["metrics.listen: must be"]),
        ('"a\\nb": 1\n', ["a\\nb: unknown key"]),
    ],
    "alias bombs, deep nesting and long lists": [
        (BILLION_LAUGHS, [f"not valid YAML: more than {MAX_NODES} values (after alias expansion)"]),
        ("a: &x [*x]\n", ["after alias expansion"]),  # a cycle
        ("a: " + "[" * 100 + "]" * 100 + "\n", [f"nested deeper than {MAX_DEPTH} levels"]),
        ("a: " + "[" * 5000 + "]" * 5000 + "\n", ["nest"]),
        ("a:\n" + "".join(" " * i + f"k{i}:\n" for i in range(1, 60)), ["nested deeper than"]),
        *[(text, [f"not valid YAML: more than {MAX_NODES} values"]) for text in LONG_LISTS],
    ],
}
INVALID = [case for cases in INVALID_FAMILIES.values() for case in cases]


def _writes(data: bytes) -> Callable[[Path], object]:
    return lambda path: path.write_bytes(data)


def _sparse_50_mb(path: Path) -> None:
    with path.open("wb") as fh:  # holes: refused from its size, never read
        fh.truncate(50 * 1024 * 1024)


# (label, what makes the path, the message after the path): no front door opens these
NOT_REGULAR: list[tuple[str, Callable[[Path], object], str]] = [
    ("a FIFO", os.mkfifo, ": is a FIFO, not a regular file"),
    (
        "/dev/zero",
        lambda path: path.symlink_to("/dev/zero"),
        ": is a character device, not a regular file",
    ),
]

# (label, what makes the path, the message after the path): no config file at all
NOT_CONFIGS: list[tuple[str, Callable[[Path], object], str]] = [
    *NOT_REGULAR,
    ("a directory", Path.mkdir, ": is a directory, not a regular file"),
    (
        "50 MB file",
        _sparse_50_mb,
        f": 52428800 bytes, larger than {MAX_CONFIG_BYTES}: not a config file",
    ),
    (
        "1 MiB + 1 byte",
        _writes(b"#" * (MAX_CONFIG_BYTES + 1)),
        f": {MAX_CONFIG_BYTES + 1} bytes, larger than {MAX_CONFIG_BYTES}: not a config file",
    ),
    (
        "not UTF-8",
        _writes(b"backend: fake\n\xff\xfe\x00\x01"),
        ":2:1: not valid YAML: not UTF-8 (byte 0xff)",
    ),
    ("no such file", lambda path: None, ": no such file"),
]


BAD_TRACES = [
    ("", "empty file"),
    ("time,domain\n5,a\n", "missing column(s) usage"),
    ("time,domain,usage\n", "no data rows"),
    ("time,domain,usage\n5,a,abc\n", ":2: usage 'abc' is not a number"),
    ("time,domain,usage\n5,a,-3\n", ":2: negative usage"),
    ("time,domain,usage\n5,a,nan\n", ":2: usage 'nan' is not a finite number"),
    ("time,domain,usage\n10,a,3\n5,a,4\n", ":3: time 5 for domain 'a' is not after"),
    ("time,domain,usage\n5,a,3,9\n", ":2: 4 fields"),
    # issue 12: values float() would take, or that overflow the filters (NaN output)
    ("time,domain,usage\n5,a,1e300\n", ":2: usage 1e+300 above 450560"),
    ("time,domain,usage\n5,a,1.7e308\n", ":2: usage 1.7e+308 above"),
    ("time,domain,usage\n5,a,1e400\n", ":2: usage '1e400' is not a finite number"),
    ("time,domain,usage\n5,a,inf\n", ":2: usage 'inf' is not a finite number"),
    ("time,domain,usage\n5,a,\u0663\u0665\n", ":2: usage '\u0663\u0665' is not a number"),
    ("time,domain,usage\n\uff15,a,3\n", ":2: time '\uff15' is not a number"),
    ("time,domain,usage\n5,a,1_000\n", ":2: usage '1_000' is not a number"),
    ("time,domain,usage\n5,a,3\x00\n", ":2: usage '3\\x00' is not a number"),
    ("time,domain,usage\n5,a\x00b,3\n", ":2: domain name 'a\\x00b' has a control character"),
]

# (file name, bytes, extra replay flags, expected fragment): what is not a plain text trace
BAD_REPLAYS = [
    ("t.csv.gz", b"\x1f\x8b\x08\x00" + bytes(range(256)) * 4, [], "not a readable CSV"),
    ("t.csv.gz", b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\x03+\xc9\xccMu", [], "not a"),
    ("t.csv.gz", b"not gzip at all", [], "cannot read: Not a gzipped file"),
    ("t.csv", b"time,domain,usage\n5,a,3\n", ["--window", "1000000000"], "--window must be"),
    (
        "t.csv",
        b"time,domain,usage\n5,a,3\n",
        ["--filter", "adaptive", "--error-window", "100000000000"],
        "--error-window must be",
    ),
    ("t.csv", b"time,domain,usage\n5,a,3\n", ["--p0", "1e300"], "--p0 must be"),
    # NUL bytes: a line past csv's field limit (no newline: the whole file) says which line,
    # and a header of them is shown cut, not whole
    ("t.csv", b"\x00" * 200_000, [], "t.csv:1: not a readable CSV trace: field larger"),
    (
        "t.csv",
        b"time,domain,usage\n5,a,3\n" + b"\x00" * 200_000 + b"\n10,a,4\n",
        [],
        "t.csv:3: not a readable CSV trace: field larger",
    ),
    ("t.csv", b"\x00" * 5_000 + b"\n5,a,3\n", [], "\\x00\\x00...; expected time,domain,usage)"),
]

# accepted: a UTF-8 BOM (spreadsheets write one) and CRLF line ends
GOOD_TRACES = [
    b"\xef\xbb\xbftime,domain,usage\n5,a,3\n10,a,4\n",
    b"time,domain,usage\r\n5,a,3\r\n10,a,4\r\n",
    b"\xef\xbb\xbftime,domain,usage\r\n5,a,3\r\n10,a,4\r\n",
]
