"""Read a usage trace: CSV (or .csv.gz) with header `time,domain,usage`.

Optional columns `usage_max` and `usage_std` (the max and standard deviation of the
interval's 1-s samples, as `viresad record` writes them) are read when present; an empty
cell is NaN (unknown). viresad/fleet/io.py reads the same format (and Parquet) through Arrow.

One row per domain per control interval, usage in percent of one pCPU; rows may interleave
domains. Used by `viresad replay` and by the fake backend's `trace` demand model.

Numbers are plain ASCII decimals (`12`, `-3.5`, `1.5e3`): not `1_000`, `inf`, nor digits of
other scripts, which float() would take. Usage is at most MAX_USAGE_PCT, so nothing the
filters compute from it overflows. A UTF-8 BOM and CRLF line ends are accepted.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import os
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viresad.declare import one_line, shown
from viresad.files import NotRegularFile, open_regular


class TraceError(ValueError):
    """A malformed trace; the message names the file and line."""


@dataclass(frozen=True)
class Trace:
    path: str
    time_s: np.ndarray  # per row, input order
    domain: tuple[str, ...]  # per row
    usage_pct: np.ndarray  # per row
    usage_max: np.ndarray | None = None  # per row, NaN where unknown; None: no such column
    usage_std: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.domain)

    def domains(self) -> list[str]:
        return list(dict.fromkeys(self.domain))


REQUIRED = ("time", "domain", "usage")
OPTIONAL = ("usage_max", "usage_std")
MAX_USAGE_PCT = 100.0 * 4096 * 1.1  # 4096 vCPUs (Xen's most), with the samples' 10 %
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def trace_stem(trace: str | Path) -> str:
    """A trace's name without its directory and its .gz/.csv/.parquet suffixes: the name
    of what is written for it when several traces are replayed at once."""
    name = Path(str(trace).rstrip("/")).name
    for suffix in (".gz", ".csv", ".parquet"):
        name = name.removesuffix(suffix)
    return name


def _open(path: Path, where: str) -> io.TextIOBase:
    """A regular file only, as the config loader (files.open_regular)."""
    try:
        fd = open_regular(path)
    except NotRegularFile as exc:
        raise TraceError(f"{where}: {exc}") from None
    try:
        raw = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    # utf-8-sig: a BOM (spreadsheets write one) is not part of the first column's name
    if path.suffix == ".gz":
        return io.TextIOWrapper(_GzipOwning(raw), encoding="utf-8-sig", newline="")
    return io.TextIOWrapper(raw, encoding="utf-8-sig", newline="")


class _GzipOwning(gzip.GzipFile):
    """A GzipFile that closes the file it reads (GzipFile leaves a given fileobj open)."""

    def __init__(self, raw: io.BufferedReader) -> None:
        super().__init__(fileobj=raw, mode="rb")
        self._raw = raw

    def close(self) -> None:
        try:
            super().close()
        finally:
            self._raw.close()


def check_header(where: str, names: list[str]) -> None:
    """The header (line 1) names every REQUIRED column, or TraceError says which not."""
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        raise TraceError(
            f"{where}:1: missing column(s) {', '.join(missing)} "
            f"(header is {shown(','.join(names), 80)}; expected time,domain,usage)"
        )


def read_trace(path: str | Path) -> Trace:
    path = Path(path)
    where = str(path)
    try:
        fh = _open(path, where)
    except OSError as exc:
        raise TraceError(f"{where}: cannot open: {exc.strerror or exc}") from exc
    times: list[float] = []
    names: list[str] = []
    usage: list[float] = []
    extra: dict[str, list[float]] = {}
    last_time: dict[str, float] = {}
    reader = None
    try:
        with fh:
            reader = csv.reader(fh)
            try:
                header = next(reader)
            except StopIteration:
                raise TraceError(
                    f"{where}: empty file (expected header time,domain,usage)"
                ) from None
            header = [h.strip() for h in header]
            check_header(where, header)
            ti, di, ui = (header.index(c) for c in REQUIRED)
            extra = {c: [] for c in OPTIONAL if c in header}
            xi = {c: header.index(c) for c in extra}
            width = len(header)
            for row in reader:
                line = reader.line_num
                if not row or all(not cell.strip() for cell in row):
                    continue
                if len(row) != width:
                    raise TraceError(f"{where}:{line}: {len(row)} fields, expected {width}")
                name = row[di].strip()
                if not name:
                    raise TraceError(f"{where}:{line}: empty domain name")
                if not name.isprintable():
                    raise TraceError(
                        f"{where}:{line}: domain name {name!r} has a control character"
                    )
                t = _number(row[ti], "time", where, line)
                u = _number(row[ui], "usage", where, line)
                if u < 0:
                    raise TraceError(f"{where}:{line}: negative usage {u:g}")
                if u > MAX_USAGE_PCT:
                    raise TraceError(
                        f"{where}:{line}: usage {u:g} above {MAX_USAGE_PCT:g} "
                        "(percent of one pCPU: 100 x 4096 vCPUs, + 10 %)"
                    )
                prev = last_time.get(name)
                if prev is not None and t <= prev:
                    raise TraceError(
                        f"{where}:{line}: time {t:g} for domain {name!r} is not after its "
                        f"previous row ({prev:g}); rows of a domain must be in time order"
                    )
                for c, values in extra.items():
                    values.append(_optional(row[xi[c]], c, where, line))
                last_time[name] = t
                times.append(t)
                names.append(name)
                usage.append(u)
    except csv.Error as exc:  # the parser knows the line (decoding errors are per chunk)
        at = f"{where}:{reader.line_num}" if reader is not None and reader.line_num else where
        raise TraceError(f"{at}: not a readable CSV trace: {one_line(exc)}") from exc
    except (UnicodeDecodeError, EOFError, zlib.error) as exc:
        raise TraceError(f"{where}: not a readable CSV trace: {one_line(exc)}") from exc
    except OSError as exc:  # gzip.BadGzipFile, or a read error
        raise TraceError(f"{where}: cannot read: {one_line(exc)}") from exc
    if not names:
        raise TraceError(f"{where}: no data rows after the header")
    opt = {c: np.asarray(v, dtype=float) for c, v in extra.items()}
    return Trace(
        where,
        np.asarray(times),
        tuple(names),
        np.asarray(usage),
        opt.get("usage_max"),
        opt.get("usage_std"),
    )


def _optional(text: str, column: str, where: str, line: int) -> float:
    """An optional column's cell: empty is NaN (unknown), else a number in range."""
    if not text.strip():
        return math.nan
    value = _number(text, column, where, line)
    if not 0 <= value <= MAX_USAGE_PCT:
        raise TraceError(f"{where}:{line}: {column} {value:g} out of [0, {MAX_USAGE_PCT:g}]")
    return value


def _number(text: str, column: str, where: str, line: int) -> float:
    stripped = text.strip()
    if stripped.lower() in ("nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity"):
        raise TraceError(f"{where}:{line}: {column} {stripped!r} is not a finite number")
    if not _DECIMAL.fullmatch(stripped):
        raise TraceError(f"{where}:{line}: {column} {stripped[:40]!r} is not a number")
    value = float(stripped)
    if not math.isfinite(value):
        raise TraceError(f"{where}:{line}: {column} {text.strip()!r} is not a finite number")
    return value
