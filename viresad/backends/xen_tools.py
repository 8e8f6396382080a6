"""Pure parsers for the text output of Xen's `xl` and `xentop` (no I/O).

Formats are those of the Xen 4.17 sources (tools/xl/xl_info.c, xl_sched.c, xl_cpupool.c,
tools/xentop/xentop.c), summarised in docs/xen-tools.md. Two rules hold everywhere:

* Names are free text (spaces, quotes, shell metacharacters, UTF-8) and are never
  truncated by `xl`, so every `xl` row is parsed from the right.
* C pads `%-40s` / `%*s` by *bytes*, so `xentop`'s fixed-width NAME column is sliced
  on the UTF-8 encoding of the line, not on Python characters. Undecodable bytes
  travel as surrogate escapes (decode the tools' output with
  ``errors="surrogateescape"``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace

__all__ = [
    "NULL_NAME",
    "XENTOP_HEADER_FIELDS",
    "SchedRow",
    "XenParseError",
    "XentopFrame",
    "XentopParser",
    "XentopRow",
    "XlDomain",
    "XlListing",
    "parse_cpupool_list",
    "parse_sched_list",
    "parse_sched_listing",
    "parse_xl_info_cpus",
    "parse_xl_list",
    "parse_xl_listing",
    "wrong_scheduler_error",
]

NULL_NAME = "(null)"  # what glibc's printf prints for a domain without a xenstore name

XENTOP_HEADER_FIELDS: tuple[str, ...] = (
    "NAME",
    "STATE",
    "CPU(sec)",
    "CPU(%)",
    "MEM(k)",
    "MEM(%)",
    "MAXMEM(k)",
    "MAXMEM(%)",
    "VCPUS",
    "NETS",
    "NETTX(k)",
    "NETRX(k)",
    "VBDS",
    "VBD_OO",
    "VBD_RD",
    "VBD_WR",
    "VBD_RSECT",
    "VBD_WSECT",
    "SSID",
)
_XENTOP_TOKENS = len(XENTOP_HEADER_FIELDS) - 1  # cells after the name, `no limit` merged

_XL_LIST_HEADER = ("Name", "ID", "Mem", "VCPUs", "State", "Time(s)")
# "%-40s %5d %5lu %5d     %c%c%c%c%c%c  %8.1f" then, with -c, "%16s" (no separator).
_XL_LIST_ROW = re.compile(
    r"(?P<name>.*)\s+(?P<domid>\d+)\s+(?P<mem>\d+)\s+(?P<vcpus>\d+)\s+"
    r"(?P<state>[r-][b-][p-][s-][-rscwS?][d-])\s+(?P<time>\d+\.\d)(?P<pool>.*)",
    re.ASCII,
)
_SCHED_HEADER = ("Name", "ID", "Weight", "Cap")
_SCHED_POOL = re.compile(
    r"Cpupool (?P<pool>.*): (?:(?P<credit>tslice=\d+ms ratelimit=\d+us migration-delay=\d+us)"
    r"|(?P<credit2>ratelimit=\d+us)|(?P<unavailable>\[sched params unavailable\]))",
    re.ASCII,
)
_SCHED_ROW = re.compile(
    r"(?P<name>.*?)\s+(?P<domid>-?\d+)\s+(?P<weight>-?\d+)\s+(?P<cap>-?\d+)", re.ASCII
)
_CPUPOOL_HEADER = ("Name", "CPUs", "Sched", "Active", "Domain", "count")
_CPUPOOL_ROW = re.compile(
    r"(?P<name>.*?)\s*(?P<cpus>\d+) +(?P<sched>\S+) +(?P<active>[yn]) +(?P<ndom>\d+)",
    re.ASCII,
)
_XENTOP_STATE = re.compile(r"[d-][s-][b-][c-][p-][r-]")
_PCT = re.compile(r"[0-9]+\.[0-9]")
_XL_STATE = re.compile(r"[r-][b-][p-][s-][-rscwS?][d-]")
_XL_TIME = _PCT
_WRONG_SCHED = re.compile(
    r"Getting domain sched (?:credit2|credit): Invalid argument"
    r"|libxl_domain_sched_params_get returned \S+ not (?:credit2|credit)\."
)


def _is_uint(token: str) -> bool:
    return token.isascii() and token.isdigit()


class XenParseError(ValueError):
    """A tool's output does not have the documented shape (`line_no` is 1-based, 0 = none)."""

    def __init__(self, line_no: int, line: str, reason: str) -> None:
        super().__init__(f"line {line_no}: {reason}: {line[:200]!r}")
        self.line_no = line_no
        self.line = line
        self.reason = reason


@dataclass(frozen=True)
class XlDomain:
    """One row of `xl list` / `xl list -c`."""

    name: str
    domid: int
    mem_mib: int
    vcpus: int  # ONLINE vCPUs (a cap may go up to 100 * MAX vCPUs)
    state: str  # six letters, e.g. "r-----", "-b----"
    time_s: float
    cpupool: str | None  # None without -c
    name_known: bool = True  # False for "(null)": never act on such a domain


@dataclass(frozen=True)
class SchedRow:
    """One domain row of `xl sched-credit` / `xl sched-credit2`."""

    name: str
    domid: int
    weight: int
    cap: int  # percent of one pCPU, 0 = no cap
    pool: str | None = None  # from the preceding "Cpupool X: ..." line (None with -d)
    scheduler: str | None = None  # "credit"/"credit2" if the pool line tells, else None

    @property
    def name_known(self) -> bool:
        return self.name != NULL_NAME and self.name != ""


@dataclass(frozen=True, slots=True)
class XentopRow:
    name: str
    state: str
    cpu_s: int  # CPU(sec): whole seconds consumed since the domain instance started
    cpu_pct: float  # CPU(%): percent of one pCPU over the last interval
    vcpus: int  # VCPUS: max_vcpu_id + 1 (libxenstat), the cap limit is 100 * this


@dataclass(frozen=True)
class XentopFrame:
    rows: tuple[XentopRow, ...]
    bad_rows: int = 0  # lines that did not parse (skipped)
    duplicate_rows: int = 0  # later rows of a name already in this frame (dropped)
    name_width: int = 10  # the header's NAME column width, bytes

    def by_name(self) -> dict[str, XentopRow]:
        return {row.name: row for row in self.rows}


def _lines(text: str) -> list[str]:
    # Only "\n" ends a line: str.splitlines() would also split names containing
    # "\x1c", "\x85", "\u2028"... which the tools print verbatim.
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [line[:-1] if line.endswith("\r") else line for line in lines]


def _is_null_name(name: str) -> bool:
    return name == NULL_NAME or name == ""


@dataclass(frozen=True)
class XlListing:
    """`xl list [-c]` as parsed row by row: the domains, and the rows that were skipped."""

    domains: tuple[XlDomain, ...]
    bad_rows: tuple[XenParseError, ...] = ()


def parse_xl_list(text: str) -> list[XlDomain]:
    """Parse `xl list` or `xl list -c` (detected from the header); any bad row raises."""
    listing = parse_xl_listing(text)
    if listing.bad_rows:
        raise listing.bad_rows[0]
    return list(listing.domains)


def parse_xl_listing(text: str) -> XlListing:
    """Parse `xl list [-c]` row by row: a row that does not parse is skipped and returned
    in `bad_rows`, the others still count (one odd name must not hide every domain).

    A name containing a newline prints as several lines: the first fragments are malformed
    rows and the last one parses, under a fragment of the name. So the row right after a
    malformed one is kept with `name_known=False` (its domid exists; it is never acted on),
    and two rows of one domid both lose their name. Whole-listing problems raise: a missing
    header, and output cut mid-row (no final newline: the table is truncated)."""
    lines = _lines(text)
    start = 0
    while start < len(lines) and not lines[start].strip():
        start += 1
    if start >= len(lines):
        raise XenParseError(0, "", "missing header")
    header = lines[start].split()
    if tuple(header) == _XL_LIST_HEADER:
        with_pool = False
    elif tuple(header) == (*_XL_LIST_HEADER, "Cpupool"):
        with_pool = True
    else:
        raise XenParseError(start + 1, lines[start], "not an `xl list` header")
    out: list[XlDomain] = []
    bad: list[XenParseError] = []
    first_line: dict[int, int] = {}  # domid -> its row's index in out
    after_bad = False
    for idx in range(start + 1, len(lines)):
        line = lines[idx]
        if not line.strip():
            continue
        problem, dom = _xl_row(line, with_pool)
        if idx == len(lines) - 1 and not text.endswith("\n"):
            raise XenParseError(idx + 1, line, "truncated output (last row cut)")
        if dom is None:
            bad.append(XenParseError(idx + 1, line, problem))
            after_bad = True
            continue
        if after_bad:  # maybe the tail of a name with a newline: never trust its name
            dom = replace(dom, name_known=False)
            after_bad = False
        if dom.domid in first_line:
            bad.append(XenParseError(idx + 1, line, f"duplicate domid {dom.domid}"))
            i = first_line[dom.domid]
            out[i] = replace(out[i], name_known=False)
            continue
        first_line[dom.domid] = len(out)
        out.append(dom)
    return XlListing(tuple(out), tuple(bad))


def _xl_row(line: str, with_pool: bool) -> tuple[str, XlDomain | None]:
    """One `xl list [-c]` row: ("", the domain), or (what is wrong, None)."""
    fields = _split_xl_row(line, with_pool)
    if fields is None:
        return "malformed `xl list` row", None
    name, domid_s, mem_s, vcpus_s, state, time_text, pool_text = fields
    if with_pool:
        if not pool_text:
            return "missing Cpupool column", None
        pool: str | None = pool_text
    else:
        if pool_text:
            return "unexpected extra column", None
        pool = None
    return "", XlDomain(
        name=name,
        domid=int(domid_s),
        mem_mib=int(mem_s),
        vcpus=int(vcpus_s),
        state=state,
        time_s=float(time_text),
        cpupool=pool,
        name_known=not _is_null_name(name),
    )


def _split_xl_row(line: str, with_pool: bool) -> tuple[str, ...] | None:
    """(name, domid, mem, vcpus, state, time, pool) of an `xl list [-c]` row, or None."""
    parts = line.rsplit(None, 6 if with_pool else 5)  # fast path: plain names and pools
    if len(parts) == (7 if with_pool else 6):
        name, domid, mem, vcpus, state, time_text = parts[:6]
        if (
            _is_uint(domid)
            and _is_uint(mem)
            and _is_uint(vcpus)
            and _XL_STATE.fullmatch(state)
            and _XL_TIME.fullmatch(time_text)
        ):
            pool = parts[6] if with_pool else ""
            return (name.strip(), domid, mem, vcpus, state, time_text, pool)
    # Pool names with spaces or glued to Time(s) (pool names of 16+ characters): the
    # rightmost run of fixed columns wins.
    m = _XL_LIST_ROW.fullmatch(line)
    if m is None:
        return None
    return (
        m["name"].strip(),
        m["domid"],
        m["mem"],
        m["vcpus"],
        m["state"],
        m["time"],
        m["pool"].strip(),
    )


def parse_cpupool_list(text: str) -> dict[str, str]:
    """Parse `xl cpupool-list` into {pool name: scheduler name}."""
    lines = _lines(text)
    start = 0
    while start < len(lines) and not lines[start].strip():
        start += 1
    if start >= len(lines) or tuple(lines[start].split()) != _CPUPOOL_HEADER:
        raise XenParseError(
            start + 1 if start < len(lines) else 0,
            lines[start] if start < len(lines) else "",
            "missing `xl cpupool-list` header",
        )
    pools: dict[str, str] = {}
    for idx in range(start + 1, len(lines)):
        line = lines[idx].rstrip()
        if not line.strip():
            continue
        m = _CPUPOOL_ROW.fullmatch(line)
        if m is None or not m["name"].strip():
            raise XenParseError(idx + 1, lines[idx], "malformed `xl cpupool-list` row")
        name = m["name"].strip()
        if name in pools:
            raise XenParseError(idx + 1, lines[idx], f"duplicate pool {name!r}")
        pools[name] = m["sched"]
    return pools


def parse_xl_info_cpus(text: str) -> int:
    """The host's physical CPUs, `nr_cpus` of `xl info` ("nr_cpus                : 8":
    the key padded to 23 bytes, then ": "; values such as xen_commandline hold colons)."""
    for idx, line in enumerate(_lines(text)):
        key, sep, value = line.partition(":")
        if sep and key.strip() == "nr_cpus":
            value = value.strip()
            if not _is_uint(value) or int(value) < 1:
                raise XenParseError(idx + 1, line, "nr_cpus is not a positive integer")
            return int(value)
    raise XenParseError(0, "", "no nr_cpus line in `xl info`")


def parse_sched_list(text: str) -> list[SchedRow]:
    """Parse `xl sched-credit[2]` with no arguments or with `-d X` (no output is valid);
    any bad row raises."""
    rows, bad = parse_sched_listing(text)
    if bad:
        raise bad[0]
    return rows


def parse_sched_listing(text: str) -> tuple[list[SchedRow], list[XenParseError]]:
    """Parse `xl sched-credit[2]` row by row: (the rows, the bad rows skipped). As in
    parse_xl_listing, the row right after a bad one may be the tail of a name with a
    newline: it is skipped too (a cap read under a fragment of a name is never used).
    Output with bad rows and no Name/ID/Weight/Cap header at all is not a listing: raises."""
    rows: list[SchedRow] = []
    bad: list[XenParseError] = []
    pool: str | None = None
    sched: str | None = None
    header_seen = any_header = False
    after_bad = False
    for idx, raw in enumerate(_lines(text)):
        line = raw.rstrip()
        if not line.strip():
            continue
        m = _SCHED_POOL.fullmatch(line)
        if m is not None:
            pool = m["pool"]
            sched = "credit" if m["credit"] else "credit2" if m["credit2"] else None
            header_seen = False
            after_bad = False
            continue
        if tuple(line.split()) == _SCHED_HEADER:
            header_seen = any_header = True
            after_bad = False
            continue
        r = _SCHED_ROW.fullmatch(line)
        if r is None or not header_seen:
            why = "malformed sched row" if r is None else "row before the Name/ID/Weight/Cap header"
            bad.append(XenParseError(idx + 1, raw, why))
            after_bad = True
            continue
        if after_bad:
            bad.append(XenParseError(idx + 1, raw, "row after a malformed one (a name's tail?)"))
            after_bad = False
            continue
        rows.append(
            SchedRow(
                name=r["name"].strip(),
                domid=int(r["domid"]),
                weight=int(r["weight"]),
                cap=int(r["cap"]),
                pool=pool,
                scheduler=sched,
            )
        )
    if bad and not any_header:
        raise bad[0]
    return rows, bad


def wrong_scheduler_error(stderr: str) -> bool:
    """True if `xl sched-credit[2]` failed because the domain runs the other scheduler."""
    return _WRONG_SCHED.search(stderr) is not None


class XentopParser:
    """Incremental parser of `xentop -b [-f]` output, one line at a time.

    A frame is a header line followed by one row per domain; it has no trailer, so it
    is complete when the next header begins (`feed_line` then returns it) or when the
    caller decides so (`flush`). Rows that do not parse are counted, never raised;
    rows seen outside a frame are counted in `orphan_rows`.
    """

    def __init__(self) -> None:
        self._width: int | None = None
        self._rows: list[XentopRow] = []
        self._names: set[str] = set()
        self._bad = 0
        self._dups = 0
        self.headers_seen = 0
        self.orphan_rows = 0

    @property
    def in_frame(self) -> bool:
        return self._width is not None

    @staticmethod
    def header_width(line: str) -> int | None:
        """The NAME column width if `line` is a xentop header, else None."""
        stripped = line.rstrip("\r\n")
        if not stripped.endswith("SSID") or tuple(stripped.split()) != XENTOP_HEADER_FIELDS:
            return None
        return stripped.index("NAME") + 4  # "%*s": NAME is right-aligned in its column

    def feed_line(self, line: str) -> XentopFrame | None:
        width = self.header_width(line)
        if width is not None:
            done = self.flush()
            self._width = width
            self.headers_seen += 1
            return done
        if not line.strip():
            return None
        if self._width is None:
            self.orphan_rows += 1
            return None
        row = self.parse_row(line, self._width)
        if row is None:
            self._bad += 1
        elif row.name in self._names:
            self._dups += 1
        else:
            self._names.add(row.name)
            self._rows.append(row)
        return None

    def flush(self) -> XentopFrame | None:
        """Return the frame in progress (if any); later rows need a new header."""
        if self._width is None:
            return None
        frame = XentopFrame(
            rows=tuple(self._rows),
            bad_rows=self._bad,
            duplicate_rows=self._dups,
            name_width=self._width,
        )
        self._width = None
        self._rows = []
        self._names = set()
        self._bad = 0
        self._dups = 0
        return frame

    @staticmethod
    def parse_row(line: str, width: int) -> XentopRow | None:
        """Parse one domain row against a NAME column of `width` bytes; None if malformed."""
        text = line.rstrip("\r\n")
        if text.isascii():
            if len(text) <= width or text[width] != " ":
                return None
            name, rest = text[:width].strip(), text[width:]
        else:  # C pads by bytes: slice the UTF-8 encoding
            data = text.encode("utf-8", "surrogateescape")
            if len(data) <= width or data[width : width + 1] != b" ":
                return None
            name = data[:width].decode("utf-8", "surrogateescape").strip()
            rest = data[width:].decode("utf-8", "surrogateescape")
        if not name:
            return None
        tokens = rest.split()
        if "no" in tokens:
            merged: list[str] = []
            i = 0
            while i < len(tokens):
                if tokens[i] == "no" and i + 1 < len(tokens) and tokens[i + 1] == "limit":
                    merged.append("no limit")
                    i += 2
                else:
                    merged.append(tokens[i])
                    i += 1
            tokens = merged
        if len(tokens) != _XENTOP_TOKENS:
            return None
        state, cpu_s, cpu_pct, vcpus = tokens[0], tokens[1], tokens[2], tokens[7]
        if not (
            _is_uint(cpu_s)
            and _is_uint(vcpus)
            and _is_uint(tokens[3])  # MEM(k)
            and _is_uint(tokens[-1])  # SSID
            and _XENTOP_STATE.fullmatch(state)
            and _PCT.fullmatch(cpu_pct)
        ):
            return None
        return XentopRow(
            name=name, state=state, cpu_s=int(cpu_s), cpu_pct=float(cpu_pct), vcpus=int(vcpus)
        )
