"""Columnar trace I/O through Arrow: CSV, CSV.gz, Parquet files and directories of them.

A trace is read as a stream of `Batch`es, each holding whole domains (a domain's rows never
span two batches), so memory is bounded by the batch, not by the trace. Every batch is
checked as viresad/trace.py checks a CSV (finite numbers, usage in range, a domain's rows
in time order); for a small CSV a problem is reported by that reader itself, so its
messages (file:line: problem) are the same, byte for byte; a large file or a Parquet
dataset names the data row (file: row N: problem).
"""

from __future__ import annotations

import csv
import gzip
import io
import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.dataset as ds
import pyarrow.fs as pafs

from viresad import trace as plain
from viresad.declare import one_line
from viresad.files import NotRegularFile, not_regular, open_regular
from viresad.trace import OPTIONAL, REQUIRED, Trace, TraceError, check_header, read_trace

EXACT_BYTES = 64 << 20  # a CSV this small has its problems told by the plain reader (lines)
WHOLE_BYTES = 256 << 20  # auto: read an input this small at once (any row order)
BATCH_DOMAINS = 10_000  # auto: domains per batch when streaming (x 288 rows: ~0.2 GB)
_READ_BLOCK = 16 << 20


@dataclass(frozen=True)
class Batch:
    """Rows of whole domains: per-row arrays, the domain as a code into `names`."""

    path: str
    time_s: np.ndarray
    codes: np.ndarray  # int64 per row, into names
    names: tuple[str, ...]  # distinct, in order of first appearance
    usage_pct: np.ndarray
    usage_max: np.ndarray | None = None
    usage_std: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.codes)

    def domains_slice(self, lo: int, hi: int) -> Batch:
        """The rows of domains lo..hi-1 (all of them: self)."""
        if lo == 0 and hi >= len(self.names):
            return self
        rows = (self.codes >= lo) & (self.codes < hi)
        pick = lambda a: None if a is None else a[rows]  # noqa: E731
        return Batch(
            self.path,
            self.time_s[rows],
            self.codes[rows] - lo,
            self.names[lo:hi],
            self.usage_pct[rows],
            pick(self.usage_max),
            pick(self.usage_std),
        )

    def to_trace(self) -> Trace:
        names = np.asarray(self.names, dtype=object)
        return Trace(
            self.path,
            self.time_s,
            tuple(names[self.codes].tolist()),
            self.usage_pct,
            self.usage_max,
            self.usage_std,
        )

    @classmethod
    def from_trace(cls, trace: Trace) -> Batch:
        names = trace.domains()
        index = {d: i for i, d in enumerate(names)}
        codes = np.fromiter((index[d] for d in trace.domain), np.int64, len(trace))
        return cls(
            trace.path,
            trace.time_s,
            codes,
            tuple(names),
            trace.usage_pct,
            trace.usage_max,
            trace.usage_std,
        )


def is_url(path: str | Path) -> bool:
    """s3://, gs://, hdfs://, file://...: a Parquet dataset read through a filesystem of
    pyarrow's, or of fsspec's (when installed) for the schemes pyarrow does not know."""
    return "://" in str(path)


def _url_fs(url: str) -> tuple[pafs.FileSystem, str]:
    try:
        return pafs.FileSystem.from_uri(url)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, ValueError) as exc:
        try:
            import fsspec
        except ImportError:
            raise TraceError(f"{url}: {one_line(exc)} (fsspec may know the scheme)") from None
        try:
            fs, root = fsspec.core.url_to_fs(url)
        except (ValueError, ImportError, OSError) as err:  # unknown scheme, backend missing
            raise TraceError(f"{url}: {one_line(err)}") from None
        return pafs.PyFileSystem(pafs.FSSpecHandler(fs)), root


def _url_prefix(url: str) -> str:
    return url[: url.index("://") + 3]


def is_dir(path: str | Path) -> bool:
    if not is_url(path):
        return Path(path).is_dir()
    fs, root = _url_fs(str(path))
    return fs.get_file_info(root).type == pafs.FileType.Directory


def is_parquet(path: str | Path) -> bool:
    return is_url(path) or Path(path).suffix == ".parquet" or Path(path).is_dir()


def parts_of(path: str | Path) -> list:
    """The files of an input, in a fixed order: the file itself, or a directory's
    .parquet files (recursively: hive partitions such as domain=web/), sorted by path.
    Local paths are Paths; the parts of a URL are URLs (str)."""
    if is_url(path):
        url = str(path)
        fs, root = _url_fs(url)
        info = fs.get_file_info(root)
        if info.type == pafs.FileType.NotFound:
            raise TraceError(f"{url}: cannot open: not found")
        if info.type != pafs.FileType.Directory:
            return [url]
        found = fs.get_file_info(pafs.FileSelector(root, recursive=True))
        names = sorted(
            i.path for i in found if i.type == pafs.FileType.File and i.path.endswith(".parquet")
        )
        if not names:
            raise TraceError(f"{url}: a directory with no .parquet file")
        return [_url_prefix(url) + n for n in names]
    p = Path(path)
    if not p.is_dir():
        return [p]
    files = sorted(f for f in p.rglob("*.parquet") if f.is_file())
    if not files:
        raise TraceError(f"{p}: a directory with no .parquet file")
    return files


def input_bytes(path: str | Path) -> int:
    if is_url(path):
        total = 0
        for part in parts_of(path):
            fs, root = _url_fs(part)
            total += fs.get_file_info(root).size or 0
        return total
    return sum(f.stat().st_size for f in parts_of(path))


def read_whole(path: str | Path) -> Batch:
    """The whole input as one batch, rows in input order (any interleaving of domains)."""
    batches = list(iter_batches(path, batch_domains=0))
    return batches[0]


def iter_batches(
    path: str | Path, batch_domains: int | None = None, part: Path | None = None
) -> Iterator[Batch]:
    """Batches of `batch_domains` whole domains (0: everything at once; None: at once when
    the input is small, else BATCH_DOMAINS). Streaming needs a domain's rows together (one
    run of rows, as PlanetLab's files and `viresad generate` write them).

    `part`: only this file of a Parquet directory `path` (a Dask task's share)."""
    path = path if is_url(path) else Path(path)
    where = str(part or path)
    if batch_domains is None:
        try:
            small = input_bytes(part or path) <= WHOLE_BYTES  # a part: its own size
        except OSError as exc:
            raise TraceError(f"{path}: cannot open: {exc.strerror or exc}") from exc
        batch_domains = 0 if small else BATCH_DOMAINS
    if is_parquet(path):
        chunks = _parquet_chunks(path, part)
        exact = False
    else:
        chunks = _csv_chunks(path)
        exact = path.stat().st_size <= EXACT_BYTES if path.exists() else False
    yield from _batches(where, path, chunks, batch_domains, exact)


# -- reading ------------------------------------------------------------------------------

_TYPES = {"time": pa.float64(), "domain": pa.string(), "usage": pa.float64()}
_TYPES.update({c: pa.float64() for c in OPTIONAL})


def _check_regular(path: Path) -> None:
    problem = not_regular(os.stat(path))
    if problem:
        raise TraceError(f"{path}: {problem}")


def _raw_stream(path: Path) -> io.BufferedReader:
    try:
        fd = open_regular(path)
    except NotRegularFile as exc:
        raise TraceError(f"{path}: {exc}") from None
    try:
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _header(path: Path) -> list[str]:
    """The stripped header names (utf-8-sig: a BOM is not part of the first name)."""
    with _raw_stream(path) as raw:
        fh = gzip.GzipFile(fileobj=raw) if path.suffix == ".gz" else raw
        text = io.TextIOWrapper(fh, encoding="utf-8-sig", newline="")
        first = next(csv.reader(text), None)
    if first is None:
        raise TraceError(f"{path}: empty file (expected header time,domain,usage)")
    return [h.strip() for h in first]


def _columns(where: str, names: list[str]) -> list[str]:
    check_header(where, names)
    return [c for c in (*REQUIRED, *OPTIONAL) if c in names]


def _csv_chunks(path: Path) -> Iterator[pa.RecordBatch]:
    where = str(path)
    try:
        _check_regular(path)
        header = _header(path)
    except OSError as exc:
        if isinstance(exc, gzip.BadGzipFile | EOFError):
            raise TraceError(f"{where}: cannot read: {one_line(exc)}") from exc
        raise TraceError(f"{where}: cannot open: {exc.strerror or exc}") from exc
    except csv.Error as exc:  # the header is line 1
        raise TraceError(f"{where}:1: not a readable CSV trace: {one_line(exc)}") from exc
    except (UnicodeDecodeError, EOFError, zlib.error) as exc:
        raise TraceError(f"{where}: not a readable CSV trace: {one_line(exc)}") from exc
    wanted = _columns(where, header)
    # unique names for Arrow; a repeated name is read from its first column, as csv does
    seen: dict[str, int] = {}
    unique = []
    for h in header:
        unique.append(h if h not in seen else f"{h}\x00{seen[h]}")
        seen[h] = seen.get(h, 0) + 1
    raw = _raw_stream(path)
    read_options = pacsv.ReadOptions(
        column_names=unique, skip_rows=1, block_size=_READ_BLOCK, use_threads=True
    )
    convert_options = pacsv.ConvertOptions(
        column_types={c: _TYPES[c] for c in wanted}, include_columns=wanted
    )
    if os.fstat(raw.fileno()).st_size <= WHOLE_BYTES // 4:
        # small: the bytes at once, parsed by the multi-threaded reader (the streaming one
        # parses a block at a time: twice the time of a PlanetLab day)
        with raw:
            data: pa.NativeFile = pa.BufferReader(raw.read())
        if path.suffix == ".gz":
            data = pa.BufferReader(pa.CompressedInputStream(data, "gzip").read())
        yield from pacsv.read_csv(data, read_options, convert_options=convert_options).to_batches()
        return
    stream: pa.NativeFile = pa.PythonFile(raw, mode="r")
    if path.suffix == ".gz":
        stream = pa.CompressedInputStream(stream, "gzip")
    reader = pacsv.open_csv(stream, read_options=read_options, convert_options=convert_options)
    try:
        yield from reader
    finally:
        stream.close()


def _parquet_chunks(path: Path | str, part: Path | str | None) -> Iterator[pa.RecordBatch]:
    where = str(part or path)
    files = [part] if part is not None else parts_of(path)
    try:
        if is_url(path):
            fs, base = _url_fs(str(path))
            base = base if fs.get_file_info(base).type == pafs.FileType.Directory else None
            names = [_url_fs(str(f))[1] for f in files]
        else:
            fs, base = None, (str(path) if Path(path).is_dir() else None)
            for f in files:
                _check_regular(Path(f))
            names = [str(f) for f in files]
        dataset = ds.dataset(
            names,
            format="parquet",
            filesystem=fs,
            partitioning="hive" if base else None,
            partition_base_dir=base,
        )
    except OSError as exc:
        raise TraceError(f"{where}: cannot open: {exc.strerror or exc}") from exc
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise TraceError(f"{where}: not a readable Parquet trace: {one_line(exc)}") from exc
    wanted = _columns(where, dataset.schema.names)
    try:
        for batch in dataset.to_batches(columns=wanted, batch_size=1 << 20):
            arrays = []
            for name, col in zip(wanted, batch.columns, strict=True):
                if name == "domain":  # a dictionary stays one (the checks read its values)
                    if not pa.types.is_dictionary(col.type):
                        col = col.cast(pa.string())
                elif pa.types.is_dictionary(col.type):
                    col = col.dictionary_decode().cast(_TYPES[name])
                else:
                    col = col.cast(_TYPES[name])
                arrays.append(col)
            yield pa.RecordBatch.from_arrays(arrays, names=wanted)
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError) as exc:
        raise TraceError(f"{where}: not a readable Parquet trace: {one_line(exc)}") from exc


class _Pending:
    """Rows read but not yet handed out: numpy columns, the domain as a code into names."""

    def __init__(self) -> None:
        self.cols: dict[str, list[np.ndarray]] = {}
        self.codes: list[np.ndarray] = []
        self.names: list[str] = []
        self.index: dict[str, int] = {}
        self.rows = 0
        # (dictionary, its codes here, the index they are codes of): a chunk with the same
        # dictionary as the one before skips the checks of its names
        self._last_dictionary: tuple[pa.Array, np.ndarray, dict] | None = None

    def add(self, where: str, chunk: pa.RecordBatch, first_row: int) -> None:
        dom = chunk.column("domain")
        enc = dom if pa.types.is_dictionary(dom.type) else pc.dictionary_encode(dom)
        idx = enc.indices.to_numpy(zero_copy_only=False)
        last = self._last_dictionary
        if last is not None and last[2] is self.index and last[0].equals(enc.dictionary):
            # a Parquet file's chunks share its dictionary: checked and mapped already
            self._append(chunk, last[1][idx])
            return
        values = enc.dictionary.to_pylist()
        # the plain reader's checks of a name, on each distinct value only
        for i, raw in enumerate(values):
            name = raw.strip()
            problem = (
                "empty domain name"
                if not name
                else f"domain name {name!r} has a control character"
                if not name.isprintable()
                else None
            )
            if problem is not None:
                hits = np.flatnonzero(idx == i)
                if len(hits):
                    raise _RowProblem(first_row + self.rows + int(hits[0]), problem)
        mapping = np.fromiter(
            (self.index.setdefault(v.strip(), len(self.index)) for v in values),
            np.int64,
            len(values),
        )
        if len(self.index) > len(self.names):
            self.names.extend(list(self.index)[len(self.names) :])
        self._last_dictionary = (enc.dictionary, mapping, self.index)
        self._append(chunk, mapping[idx])

    def _append(self, chunk: pa.RecordBatch, codes: np.ndarray) -> None:
        self.codes.append(codes)
        for name in chunk.column_names:
            if name != "domain":
                col = chunk.column(name).to_numpy(zero_copy_only=False)  # null -> NaN
                self.cols.setdefault(name, []).append(col.astype(np.float64, copy=False))
        self.rows += chunk.num_rows

    def boundaries(self) -> np.ndarray:
        codes = self._join()
        return np.flatnonzero(codes[1:] != codes[:-1]) + 1

    def _join(self) -> np.ndarray:
        if len(self.codes) > 1:
            self.codes = [np.concatenate(self.codes)]
            self.cols = {k: [np.concatenate(v)] for k, v in self.cols.items()}
        return self.codes[0]

    def take(self, where: str, cut: int | None) -> Batch:
        """The first `cut` rows (None: all) as a Batch; the rest stays pending."""
        codes = self._join()
        cols = {k: v[0] for k, v in self.cols.items()}
        end = len(codes) if cut is None else cut
        head = codes[:end]
        used, local = _compact(head, len(self.names))
        names = tuple(self.names[i] for i in used)
        batch = Batch(
            where,
            cols["time"][:end],
            local.astype(np.int64),
            names,
            cols["usage"][:end],
            cols["usage_max"][:end] if "usage_max" in cols else None,
            cols["usage_std"][:end] if "usage_std" in cols else None,
        )
        rest = codes[end:]
        if len(rest):
            keep, rest_local = _compact(rest, len(self.names))
            self.names = [self.names[i] for i in keep]
            self.index = {n: i for i, n in enumerate(self.names)}
            self.codes = [rest_local.astype(np.int64)]
            self.cols = {k: [v[end:]] for k, v in cols.items()}
        else:
            self.__init__()
        self.rows = len(rest)
        return batch


def _compact(codes: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(the codes used, in order; each row's index among them), without sorting."""
    present = np.bincount(codes, minlength=n) > 0
    used = np.flatnonzero(present)
    remap = np.cumsum(present) - 1
    return used, remap[codes]


class _RowProblem(Exception):
    def __init__(self, row: int, text: str) -> None:
        super().__init__(text)
        self.row, self.text = row, text


def _batches(
    where: str,
    path: Path,
    chunks: Iterator[pa.RecordBatch],
    batch_domains: int,
    exact: bool,
) -> Iterator[Batch]:
    """Cut the stream of Arrow chunks into batches of whole domains and check each."""
    pending = _Pending()
    first_row = 0  # data row (0-based) of the first pending row
    done: set[str] = set()
    produced = False

    def flush(cut: int | None) -> Batch:
        nonlocal first_row
        batch = pending.take(where, cut)
        problem = _first_problem(batch)
        if problem is not None:
            raise _RowProblem(first_row + problem[0], problem[1])
        again = done.intersection(batch.names)
        if again:
            name = sorted(again)[0]
            raise TraceError(
                f"{where}: domain {name!r} has rows apart from each other (again after row "
                f"{first_row}): streaming replays a domain's rows in one batch; sort the "
                "trace by domain, or read it at once (--batch-domains 0)"
            )
        done.update(batch.names)
        first_row += len(batch)
        return batch

    try:
        for chunk in chunks:
            if chunk.num_rows == 0:
                continue
            pending.add(where, chunk, first_row)
            if batch_domains <= 0:
                continue
            # domain boundaries: the last domain may continue in the next chunk
            cuts = pending.boundaries()
            while len(cuts) >= batch_domains:
                cut = int(cuts[batch_domains - 1])
                yield flush(cut)
                produced = True
                cuts = cuts[cuts > cut] - cut
        if pending.rows:
            yield flush(None)
            produced = True
    except _RowProblem as problem:
        if exact and not produced:  # the plain reader says it with its line, same words
            yield _plain_batch(path)  # ... or reads what it accepts (an edge Arrow refuses)
            return
        raise TraceError(f"{where}: row {problem.row + 1}: {problem.text}") from None
    except (pa.ArrowInvalid, pa.ArrowTypeError, OSError, EOFError, zlib.error) as exc:
        if exact and not produced:
            yield _plain_batch(path)
            return
        what = "cannot read" if isinstance(exc, OSError) else "not a readable CSV trace"
        raise TraceError(f"{where}: {what}: {one_line(exc)}") from exc
    if not produced:
        raise TraceError(f"{where}: no data rows after the header")


def _plain_batch(path: Path) -> Batch:
    """The plain reader's trace (it raises, file:line: problem, on what it refuses)."""
    return Batch.from_trace(read_trace(path))


def _first_problem(batch: Batch) -> tuple[int, str] | None:
    """(row, problem) for the first bad number of the batch, as trace.py words it."""
    found: list[tuple[int, str]] = []

    def first(mask: np.ndarray, text: object) -> None:
        hits = np.flatnonzero(mask)
        if len(hits):
            i = int(hits[0])
            found.append((i, text(i) if callable(text) else str(text)))

    names = batch.names
    t, u = batch.time_s, batch.usage_pct
    max_pct = plain.MAX_USAGE_PCT  # read at run time (a test lifts it)
    first(~np.isfinite(t), "time is not a finite number")
    with np.errstate(invalid="ignore"):
        first(~(np.isfinite(u) & (u >= 0) & (u <= max_pct)), lambda i: _usage_problem(u[i]))
    for name, col in (("usage_max", batch.usage_max), ("usage_std", batch.usage_std)):
        if col is not None:  # optional columns: NaN (empty) where unknown, else in range
            with np.errstate(invalid="ignore"):
                first(
                    (col < 0) | (col > max_pct) | np.isinf(col),
                    lambda i, c=col, n=name: f"{n} {c[i]:g} out of [0, {max_pct:g}]",
                )
    codes = batch.codes
    same = codes[1:] == codes[:-1]
    if len(names) == 1 + int(np.count_nonzero(~same)):  # each domain's rows in one run
        order = None
        with np.errstate(invalid="ignore"):
            back = same & ~(t[1:] > t[:-1])
    else:
        order = np.argsort(codes, kind="stable")  # by domain, then input order
        same = codes[order][1:] == codes[order][:-1]
        with np.errstate(invalid="ignore"):
            back = same & ~(t[order][1:] > t[order][:-1])
    hits = np.flatnonzero(back)
    if len(hits):
        rows = hits + 1 if order is None else order[hits + 1]
        i = int(rows.min())
        k = int(np.flatnonzero(rows == i)[0])
        j = int(hits[k] if order is None else order[hits[k]])
        found.append(
            (
                i,
                f"time {t[i]:g} for domain {names[codes[i]]!r} is not after its "
                f"previous row ({t[j]:g}); rows of a domain must be in time order",
            )
        )
    return min(found) if found else None


def _usage_problem(u: float) -> str:
    if not np.isfinite(u):
        return "usage is not a finite number"
    if u < 0:
        return f"negative usage {u:g}"
    return (
        f"usage {u:g} above {plain.MAX_USAGE_PCT:g} (percent of one pCPU: 100 x 4096 vCPUs, + 10 %)"
    )
