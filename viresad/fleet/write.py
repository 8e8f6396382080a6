"""Replay output through Arrow: CSV (byte for byte what viresad.replay.write_runs_csv
writes), CSV.gz, a Parquet file, or a directory of Parquet parts.

Everything goes to a temporary name next to the target and is renamed when complete, so a
failed run leaves nothing half-written (a device or FIFO target is written in place).
"""

from __future__ import annotations

import csv
import gzip
import io
import os
import shutil
import tempfile
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from viresad.fleet.io import Batch
from viresad.replay import ReplayRun
from viresad.trace import TraceError


def out_kind(path: str | Path) -> str:
    name = str(path)
    if name.endswith(".csv.gz") or name.endswith(".gz"):
        return "csv.gz"
    if name.endswith(".parquet"):
        return "parquet"
    if name.endswith(("/", os.sep)) or Path(name).is_dir():
        return "dir"  # a directory of Parquet parts
    return "csv"


def header(filters: Sequence[str]) -> list[str]:
    if len(filters) == 1:
        return ["time", "domain", "usage", "prediction", "allocation"]
    cols = ["time", "domain", "usage"]
    for f in filters:
        cols += [f"prediction_{f}", f"allocation_{f}"]
    return cols


# -- CSV text, as csv.writer with f"{x:.10g}" and f"{x:.6f}" makes it --------------------


def _fixed6(x: np.ndarray) -> pa.Array:
    """f"{v:.6f}" for every v, from integers of micro-units; the rare value whose product
    by 1e6 is within rounding of a half (or is huge) is formatted by Python itself."""
    neg = np.signbit(x)
    ax = np.abs(x)
    with np.errstate(invalid="ignore", over="ignore"):
        scaled = ax * 1e6
        frac = scaled - np.floor(scaled)
        slow = ~(np.abs(frac - 0.5) > np.maximum(scaled * 4e-16, 1e-9)) | ~(ax < 1e12)
    q = np.rint(np.where(slow, 0.0, scaled)).astype(np.int64)
    # "1234567" -> "1.234567"; "5" -> "0000005" -> "0.000005"
    digits = pc.utf8_lpad(pa.array(q).cast(pa.string()), 7, "0")
    text = pc.utf8_replace_slice(digits, -6, -6, ".")
    if neg.any():
        text = pc.if_else(pa.array(neg), pc.binary_join_element_wise("-", text, ""), text)
    if slow.any():
        rows = np.flatnonzero(slow)
        text = pc.replace_with_mask(
            text, pa.array(slow), pa.array([f"{v:.6f}" for v in x[rows].tolist()])
        )
    return text


def _general10(x: np.ndarray) -> pa.Array:
    """f"{v:.10g}": integers below 1e10 print as integers; the rest by Python."""
    with np.errstate(invalid="ignore"):
        fast = (np.abs(x) < 1e10) & (np.floor(x) == x) & ~(np.signbit(x) & (x == 0))
    text = pa.array(np.where(fast, x, 0).astype(np.int64)).cast(pa.string())
    if not fast.all():
        rows = np.flatnonzero(~fast)
        text = pc.replace_with_mask(
            text, pa.array(~fast), pa.array([f"{v:.10g}" for v in x[rows].tolist()])
        )
    return text


def _quoted(names: Sequence[str]) -> list[str]:
    """Each name as csv.writer (QUOTE_MINIMAL) writes the field."""
    out = []
    for n in names:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="").writerow([n, ""])
        out.append(buf.getvalue()[:-1])  # drop the "," and the empty field
    return out


def _text_columns(batch: Batch, runs: Sequence[ReplayRun]) -> tuple[list[pa.Array], bool]:
    """The CSV fields per column, and whether any needs quotes (a name with , or ")."""
    quoted = _quoted(batch.names)
    plain = all(q == n for q, n in zip(quoted, batch.names, strict=True))
    names = pa.array(quoted, pa.string())
    floats = [batch.usage_pct]
    for r in runs:
        floats += [r.prediction, r.allocation]
    # Arrow's kernels release the GIL: the columns are formatted side by side
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        texts = list(pool.map(_fixed6, floats))
    return [_general10(batch.time_s), pc.take(names, pa.array(batch.codes)), *texts], plain


def write_csv_rows(fh, batch: Batch, runs: Sequence[ReplayRun], with_header: bool) -> None:
    """Append the batch's rows to `fh` (binary), as csv.writer writes them (\r\n ends)."""
    if with_header:
        fh.write((",".join(header([r.filter for r in runs])) + "\r\n").encode())
    cols, plain = _text_columns(batch, runs)
    if plain:  # Arrow's CSV writer joins the ready-made fields (no quoting needed)
        table = pa.table({f"c{i}": c for i, c in enumerate(cols)})
        options = pacsv.WriteOptions(include_header=False, quoting_style="none", eol="\r\n")
        sink = pa.PythonFile(fh, mode="w")
        pacsv.write_csv(table, sink, options)
        sink.flush()
        return
    cols[-1] = pc.binary_join_element_wise(cols[-1], "\r\n", "")
    lines = pc.binary_join_element_wise(*cols, ",").cast(pa.large_string())
    if isinstance(lines, pa.ChunkedArray):
        lines = lines.combine_chunks()
    if not len(lines):
        return
    offsets = np.frombuffer(lines.buffers()[1], dtype=np.int64)[
        lines.offset : lines.offset + len(lines) + 1
    ]
    fh.write(memoryview(lines.buffers()[2])[int(offsets[0]) : int(offsets[-1])])


def parquet_table(batch: Batch, runs: Sequence[ReplayRun]) -> pa.Table:
    names = header([r.filter for r in runs])
    domain = pa.DictionaryArray.from_arrays(
        pa.array(batch.codes.astype(np.int32)), pa.array(batch.names, pa.string())
    )
    arrays = [pa.array(batch.time_s), domain, pa.array(batch.usage_pct)]
    for r in runs:
        arrays += [pa.array(r.prediction), pa.array(r.allocation)]
    return pa.Table.from_arrays(arrays, names=names)


# Dictionary pages for the columns that repeat; the floats' dictionaries would be tried and
# dropped (half the write time of a part, measured)
PARQUET_OPTIONS = {"use_dictionary": ["time", "domain"], "compression": "snappy"}


def part_name(label: str) -> str:
    """The file name of one part of a directory result (the local and the Dask engine)."""
    return f"part-{label}.parquet"


def write_part(table: pa.Table, path: Path) -> None:
    """One Parquet part (the local and the Dask engine write the same bytes)."""
    pq.write_table(table, path, **PARQUET_OPTIONS)


class RunWriter:
    """Appends batches to --out; `commit()` renames the complete result into place and
    `abort()` removes what was written."""

    def __init__(self, path: str | Path, filters: Sequence[str]) -> None:
        self.path = Path(path)
        self.kind = out_kind(path)
        self.filters = list(filters)
        self._parquet: pq.ParquetWriter | None = None
        self._parts = 0
        self._in_place = self.path.exists() and not self.path.is_file() and self.kind != "dir"
        if self.kind == "dir":
            if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
                raise TraceError(f"{self.path}: exists and is not an empty directory")
            parent = self.path.parent
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.", dir=parent))
            self._fh = None
        elif self._in_place:
            self.tmp = self.path
            self._fh = open(self.path, "wb")  # noqa: SIM115 (closed in commit/abort)
        else:
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent or "."
            )
            self.tmp = Path(tmp)
            self._fh = os.fdopen(fd, "wb")
            if self.kind == "parquet":  # ParquetWriter opens the name itself
                self._fh.close()
                self._fh = None
        if self.kind == "csv.gz" and self._fh is not None:
            self._fh = gzip.GzipFile(fileobj=self._fh, mode="wb", mtime=0)  # owns no fd
            self._raw = self._fh.fileobj
        self._wrote_header = False

    def part_path(self, label: str) -> Path:
        """Where a Dask task writes its part of a directory result."""
        return self.tmp / part_name(label)

    def write(self, batch: Batch, runs: Sequence[ReplayRun], label: str = "") -> None:
        if self.kind in ("csv", "csv.gz"):
            assert self._fh is not None
            write_csv_rows(self._fh, batch, runs, not self._wrote_header)
            self._wrote_header = True
        elif self.kind == "parquet":
            table = parquet_table(batch, runs)
            if self._parquet is None:
                self._parquet = pq.ParquetWriter(str(self.tmp), table.schema, **PARQUET_OPTIONS)
            self._parquet.write_table(table)
        else:
            write_part(parquet_table(batch, runs), self.part_path(label or f"{self._parts:05d}"))
            self._parts += 1

    def commit(self) -> None:
        if self.kind == "parquet" and self._parquet is None:
            raise TraceError(f"{self.path}: nothing to write")
        self._close()
        if self._in_place:
            return
        os.replace(self.tmp, self.path) if self.kind != "dir" else self._commit_dir()

    def _commit_dir(self) -> None:
        if self.path.exists():
            self.path.rmdir()  # empty (checked when opened)
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._close()
        finally:
            if self.kind == "dir":
                shutil.rmtree(self.tmp, ignore_errors=True)
            elif not self._in_place:
                self.tmp.unlink(missing_ok=True)

    def _close(self) -> None:
        if self._parquet is not None:
            self._parquet.close()
        if self._fh is not None:
            self._fh.close()
            if self.kind == "csv.gz":
                self._raw.close()
            self._fh = None
