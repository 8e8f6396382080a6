"""`viresad replay` through Arrow: stream a trace in batches of domains, replay each batch
(engine.py), append it to --out and add up the summary; locally or on Dask (dask.py).

An input is a list of parts (a file; a Parquet directory's files) processed in a fixed
order, and the summary adds up per-batch sums in that order, so every engine gives the same
figures, and per-row output that is the same value for value.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from viresad.fleet.engine import ParamsFor, Sums, combine, replay_batch
from viresad.fleet.io import Batch, is_dir, is_url, iter_batches, parts_of
from viresad.fleet.write import RunWriter
from viresad.params import GroupSpec
from viresad.replay import Summary
from viresad.trace import TraceError

WIDE_DOMAINS = 20_000  # frontier: domains x knob values replayed at once (~0.5 GB at 288)


@dataclass
class PartResult:
    sums: dict[str, list[Sums]] = field(default_factory=dict)  # per filter, per batch
    names: list[str] = field(default_factory=list)  # the part's domains


@dataclass(frozen=True)
class FleetResult:
    path: str
    domains: int
    summaries: list[Summary]
    deficits: list[float]  # per filter: sum max(0, usage - allocation) / sum usage


def _batches_of(
    path: Path | str, batch_domains: int | None
) -> Iterator[tuple[str, Iterator[Batch]]]:
    """(label, batches) per part: a Parquet directory part by part (as Dask maps them), a
    file (or --batch-domains 0: the whole directory) as one part."""
    if is_dir(path) and batch_domains != 0:
        for i, f in enumerate(parts_of(path)):
            yield f"{i:05d}", iter_batches(path, batch_domains, part=f)
    else:
        yield "00000", iter_batches(path, batch_domains)


def run_part(
    batches: Iterator[Batch],
    filters: Sequence[str],
    params_for: ParamsFor,
    groups: Sequence[GroupSpec],
    emit: Callable[[Batch, list, int], None] | None,
    tick: Callable[[int], None] | None = None,
) -> PartResult:
    """The batch function over one part: what a local run and a Dask task both call."""
    result = PartResult({f: [] for f in filters})
    grouped = {d for g in groups for d in g.domains}
    for j, batch in enumerate(batches):
        absent = sorted(grouped - set(batch.names))
        if absent:
            raise TraceError(f"group domain(s) {', '.join(absent)} do not occur in {batch.path}")
        runs = [replay_batch(batch, f, params_for, groups) for f in filters]
        for f, run in zip(filters, runs, strict=True):
            result.sums[f].append(Sums.of(batch.usage_pct, run))
        result.names.extend(batch.names)
        if emit is not None:
            emit(batch, runs, j)
        if tick is not None:
            tick(len(batch.names))
    return result


def finish(path: str, filters: Sequence[str], parts: Sequence[PartResult]) -> FleetResult:
    total = finish_names(path, parts)
    summaries, deficits = [], []
    for f in filters:
        s, d = combine(f, [x for p in parts for x in p.sums[f]])
        summaries.append(s)
        deficits.append(d)
    return FleetResult(path, total, summaries, deficits)


def _progress() -> tuple[Callable[[int], None] | None, Callable[[], None]]:
    """A tqdm bar of domains on a terminal; nothing when stderr is not one."""
    if not sys.stderr.isatty():
        return None, lambda: None
    try:
        from tqdm import tqdm
    except ImportError:
        return None, lambda: None
    bar = tqdm(unit=" domains", file=sys.stderr, leave=False)
    return bar.update, bar.close


def replay_local(
    path: str | Path,
    filters: Sequence[str],
    params_for: ParamsFor,
    groups: Sequence[GroupSpec] = (),
    out: str | Path | None = None,
    batch_domains: int | None = None,
) -> FleetResult:
    path = path if is_url(path) else Path(path)
    if groups:  # a group's members must be in one batch: the whole trace at once
        batch_domains = 0
    writer = RunWriter(out, filters) if out else None
    tick, close = _progress()
    try:
        parts = []
        for label, batches in _batches_of(path, batch_domains):
            emit = None
            if writer is not None:
                emit = lambda b, r, j, label=label: writer.write(b, r, f"{label}-{j:05d}")  # noqa: E731
            parts.append(run_part(batches, filters, params_for, groups, emit, tick))
        result = finish(str(path), filters, parts)
        if writer is not None:
            writer.commit()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        close()
    return result


def check_input(path: str | Path) -> None:
    if is_url(path):
        return  # checked as it is read
    p = Path(path)
    if not p.exists():
        raise TraceError(f"{p}: cannot open: No such file or directory")


def frontier_part(
    batches: Iterator[Batch],
    filters: Sequence[str],
    params_for: ParamsFor,
    knobs: dict,
    tick: Callable[[int], None] | None = None,
) -> PartResult:
    """The frontier's batch function: per filter, per batch, the Sums of every knob value."""
    from viresad.fleet.frontier import frontier_batch

    result = PartResult({f: [] for f in filters})
    for batch in batches:
        for f in filters:
            # the batch is repeated once per knob value: keep that under WIDE_DOMAINS
            step = max(1, WIDE_DOMAINS // len(knobs[f].values))
            for lo in range(0, len(batch.names), step):
                sub = batch.domains_slice(lo, lo + step)
                result.sums[f].append(frontier_batch(sub, f, params_for, knobs[f]))
        result.names.extend(batch.names)
        if tick is not None:
            tick(len(batch.names))
    return result


def frontier_local(
    path: str | Path,
    filters: Sequence[str],
    params_for: ParamsFor,
    knobs: dict,
    batch_domains: int | None = None,
) -> list:
    """The frontier points of one trace (viresad.fleet.frontier.Point), filter by filter."""
    from viresad.fleet.frontier import points

    path = path if is_url(path) else Path(path)
    tick, close = _progress()
    try:
        parts = [
            frontier_part(batches, filters, params_for, knobs, tick)
            for _, batches in _batches_of(path, batch_domains)
        ]
    finally:
        close()
    return frontier_points(str(path), filters, knobs, parts, points)


def frontier_points(path: str, filters, knobs, parts, points) -> list:
    finish_names(path, parts)
    out = []
    for f in filters:
        out += points(path, f, knobs[f], [b for p in parts for b in p.sums[f]])
    return out


def finish_names(path: str, parts: Sequence[PartResult]) -> int:
    seen: set[str] = set()
    total = 0
    for p in parts:
        seen.update(p.names)
        total += len(p.names)
    if total != len(seen):
        raise TraceError(
            f"{path}: a domain has rows in two parts (partitioned by time?): replay the parts "
            "together with --batch-domains 0 (local engine), or partition by domain"
        )
    return total
