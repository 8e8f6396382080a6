"""`viresad record --config FILE --out TRACE.csv[.gz]`: a host's own usage history.

Samples like the daemon (the configured backend, sample period and interval, exclusions,
the same checks of each sample in domains.py) and writes no cap. At the end of each
interval it appends one row per domain with a sample: `time,domain,usage,usage_max,
usage_std,cap` (the interval's mean, max and standard deviation of the 1-s samples, and the
cap in force where the backend reports one; empty = uncapped or unknown; time in Unix
seconds at the interval's end), the format
`viresad replay` and `viresad frontier` read (viresad/trace.py).

Every row written is complete: an interval's rows are written as one block and flushed;
SIGTERM or SIGINT stops the recorder between intervals (the interval in progress is
dropped) and closes the file, so a .gz ends with its trailer. An existing file is appended
to (a .gz gets a new gzip member, which gzip readers read on), its header not repeated; a
file whose header is not this one is refused. A backend error is logged and retried at the
next sample, as in the daemon; like the daemon's, each kind of error is logged at most once
a minute.
"""

from __future__ import annotations

import gzip
import io
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from viresad.backends.base import Backend, BackendError, DomainRef
from viresad.clock import Clock, sample_deadlines
from viresad.config import Config
from viresad.domains import DomainTracker
from viresad.metrics import ErrorLog, Metrics

log = logging.getLogger(__name__)

COLUMNS = ("time", "domain", "usage", "usage_max", "usage_std", "cap")
HEADER = ",".join(COLUMNS) + "\n"


class RecordError(RuntimeError):
    """The output cannot be written (names the file)."""


@dataclass(frozen=True)
class RecordResult:
    intervals: int  # intervals written (with at least one row)
    rows: int
    backend_errors: int


def _cell(value: float, digits: int = 3) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else ""


def _csv_name(name: str) -> str:
    """A domain name as one CSV field (quoted where it holds a comma, quote or newline)."""
    if any(ch in name for ch in ',"\r\n') or name != name.strip():
        return '"' + name.replace('"', '""') + '"'
    return name


def _existing_header(path: Path) -> str | None:
    """The first line of an existing, non-empty output; None for a new or empty file."""
    if not path.exists() or path.stat().st_size == 0:
        return None
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", encoding="utf-8", newline="") as f:
            return f.readline()
    except (OSError, EOFError, UnicodeDecodeError) as err:
        raise RecordError(f"{path}: cannot read the existing file to append to it: {err}") from err


def open_output(path: Path) -> IO[str]:
    """The output, opened for appending, with the header written if the file is new."""
    header = _existing_header(path)
    if header is not None and header.strip() != HEADER.strip():
        raise RecordError(
            f"{path}: exists with header {header.strip()!r}, not {HEADER.strip()!r}; "
            "refusing to append to another format"
        )
    try:
        if path.suffix == ".gz":
            raw = gzip.open(path, "ab")  # noqa: SIM115 (closed by the TextIOWrapper)
            out: IO[str] = io.TextIOWrapper(raw, encoding="utf-8", newline="")
        else:
            out = open(path, "a", encoding="utf-8", newline="")  # noqa: SIM115
    except OSError as err:
        raise RecordError(f"{path}: cannot open for writing: {err}") from err
    if header is None:
        out.write(HEADER)
        out.flush()
    return out


class Recorder:
    """The sampling half of the control loop: poll every sample period, write each interval."""

    def __init__(self, config: Config, backend: Backend, clock: Clock, out: IO[str]) -> None:
        self.config = config
        self.backend = backend
        self.clock = clock
        self.out = out
        self._domains = DomainTracker(config.exclude)
        self._errors = ErrorLog(Metrics(process=False))  # each kind logged once a minute
        self._started = False
        # the time column: Unix time at the start plus the clock's time since (a monotonic
        # or virtual clock), so a trace appended to by a later run stays in time order
        self._epoch_s = time.time() - clock.now()
        self.intervals = 0
        self.rows = 0
        self.backend_errors = 0

    def _error(self, err: BackendError) -> None:
        self.backend_errors += 1
        self._errors.backend_error(err)

    def tick(self) -> None:
        if not self._started:
            try:
                self.backend.start()
                self._started = True
            except BackendError as err:
                self._error(err)
                return
        try:
            poll = self.backend.poll()
        except BackendError as err:
            self._error(err)
            return
        finally:
            for err in self.backend.drain_errors():
                self._error(err)
        observed = self._domains.observe(poll)
        for bad in observed.rejected:
            self._errors.rate_limited(
                "sample",
                "rejected",
                f"{bad.ref.name}: usage sample {bad.usage_pct!r} % dropped ({bad.reason})",
            )

    def _caps(self) -> dict[DomainRef, int]:
        try:
            return self.backend.read_caps()
        except BackendError as err:
            self._error(err)
            return {}

    def end_interval(self) -> int:
        """Append the interval's rows (one block, flushed); returns how many."""
        measured = self._domains.measured()
        self._domains.end_interval()
        if not measured.infos:
            return 0
        caps = self._caps() if self._started else {}
        now = self._epoch_s + self.clock.now()
        peak, std = measured.usage_max_pct, measured.usage_std_pct
        lines = []
        for i, info in enumerate(measured.infos):
            cap = caps.get(info.ref, 0)
            lines.append(
                ",".join(
                    (
                        _cell(now),
                        _csv_name(info.ref.name),
                        _cell(float(measured.usage_pct[i])),
                        _cell(float(peak[i])) if peak is not None else "",
                        _cell(float(std[i])) if std is not None else "",
                        str(cap) if cap else "",
                    )
                )
                + "\n"
            )
        self.out.write("".join(lines))
        self.out.flush()
        self.intervals += 1
        self.rows += len(lines)
        return len(lines)

    def run(self, stop: threading.Event, max_intervals: int | None = None) -> None:
        """The daemon's schedule: deadlines that do not drift, one interval per
        samples_per_interval ticks; returns when `stop` is set (between intervals)."""
        schedule = sample_deadlines(
            self.clock, self.config.sample_period, self.config.samples_per_interval, stop
        )
        for ends_interval in schedule:
            self.tick()
            if ends_interval:
                self.end_interval()
                if max_intervals is not None and self.intervals >= max_intervals:
                    break


def record(
    config: Config,
    out_path: str | Path,
    *,
    stop: threading.Event | None = None,
    max_intervals: int | None = None,
    make: Callable[[Config], tuple[Backend, Clock]] | None = None,
) -> RecordResult:
    """Record until `stop` (or SIGTERM/SIGINT when run from the main thread)."""
    if make is None:
        from viresad.daemon import make_backend

        make = make_backend
    path = Path(out_path)
    stop = stop or threading.Event()
    backend, clock = make(config)
    out = open_output(path)
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            handlers[sig] = signal.signal(sig, lambda _s, _f: stop.set())
    recorder = Recorder(config, backend, clock, out)
    try:
        recorder.run(stop, max_intervals)
    finally:
        for sig, old in handlers.items():
            signal.signal(sig, old)
        out.close()
        try:
            backend.close()
        except BackendError as err:
            log.warning("closing the backend: %s", err)
    return RecordResult(recorder.intervals, recorder.rows, recorder.backend_errors)
