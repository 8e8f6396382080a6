"""Read a usage trace: CSV (or .csv.gz) with header `time,domain,usage`.

One row per domain per control interval, usage in percent of one pCPU; rows may interleave
domains. Used by `viresad replay` and by the fake backend's `trace` demand model.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class TraceError(ValueError):
    """A malformed trace; the message names the file and line."""


@dataclass(frozen=True)
class Trace:
    path: str
    time_s: np.ndarray  # per row, input order
    domain: tuple[str, ...]  # per row
    usage_pct: np.ndarray  # per row

    def __len__(self) -> int:
        return len(self.domain)

    def domains(self) -> list[str]:
        return list(dict.fromkeys(self.domain))


REQUIRED = ("time", "domain", "usage")


def _open(path: Path) -> io.TextIOBase:
    if path.suffix == ".gz":
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8", newline="")
    return open(path, encoding="utf-8", newline="")


def read_trace(path: str | Path) -> Trace:
    path = Path(path)
    where = str(path)
    try:
        fh = _open(path)
    except OSError as exc:
        raise TraceError(f"{where}: cannot open: {exc.strerror or exc}") from exc
    times: list[float] = []
    names: list[str] = []
    usage: list[float] = []
    last_time: dict[str, float] = {}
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
            missing = [c for c in REQUIRED if c not in header]
            if missing:
                raise TraceError(
                    f"{where}:1: missing column(s) {', '.join(missing)} "
                    f"(header is {','.join(header)!r}; expected time,domain,usage)"
                )
            ti, di, ui = (header.index(c) for c in REQUIRED)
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
                t = _number(row[ti], "time", where, line)
                u = _number(row[ui], "usage", where, line)
                if u < 0:
                    raise TraceError(f"{where}:{line}: negative usage {u:g}")
                prev = last_time.get(name)
                if prev is not None and t <= prev:
                    raise TraceError(
                        f"{where}:{line}: time {t:g} for domain {name!r} is not after its "
                        f"previous row ({prev:g}); rows of a domain must be in time order"
                    )
                last_time[name] = t
                times.append(t)
                names.append(name)
                usage.append(u)
    except (UnicodeDecodeError, gzip.BadGzipFile, EOFError, csv.Error) as exc:
        raise TraceError(f"{where}: not a readable CSV trace: {exc}") from exc
    if not names:
        raise TraceError(f"{where}: no data rows after the header")
    return Trace(where, np.asarray(times), tuple(names), np.asarray(usage))


def _number(text: str, column: str, where: str, line: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise TraceError(f"{where}:{line}: {column} {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise TraceError(f"{where}:{line}: {column} {text.strip()!r} is not a finite number")
    return value
