"""Offline replay of a usage trace through the filter bank: choose and tune a controller.

Open loop: the trace's usage is taken as the demand, whatever allocation is computed (the
trace was recorded uncapped). Per row, `prediction` is x(k+1|k) after consuming that row
and `allocation` is a(k+1); the allocation *in force* for a row is the one computed after
the domain's previous row (a(1), from x0, for its first row).
"""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TextIO

import numpy as np

from viresad.allocation import allocate
from viresad.filters.bank import DomainBank
from viresad.params import FilterParams, GroupSpec
from viresad.trace import Trace, TraceError

ORACLE = "oracle"


@dataclass(frozen=True)
class ReplayRun:
    filter: str
    prediction: np.ndarray  # per input row
    allocation: np.ndarray  # a(k+1), per input row
    in_force: np.ndarray  # a(k), per input row


@dataclass(frozen=True)
class Summary:
    filter: str
    intervals: int
    mean_usage_pct: float
    mean_allocation_pct: float
    slack: float  # 1 - sum(usage) / sum(allocation in force)
    shortfall: float  # fraction of intervals with usage > allocation in force

    def as_dict(self) -> dict[str, float | int | str]:
        return {
            "filter": self.filter,
            "intervals": self.intervals,
            "mean_usage_pct": self.mean_usage_pct,
            "mean_allocation_pct": self.mean_allocation_pct,
            "slack": self.slack,
            "shortfall": self.shortfall,
        }


def _time_blocks(trace: Trace) -> list[np.ndarray]:
    """Row indices grouped by time, in time order (one control interval per block)."""
    order = np.argsort(trace.time_s, kind="stable")
    sorted_t = trace.time_s[order]
    cuts = np.flatnonzero(np.diff(sorted_t)) + 1
    return np.split(order, cuts)


def replay(
    trace: Trace,
    filter_name: str,
    params_for: Callable[[str], FilterParams],
    groups: Sequence[GroupSpec] = (),
) -> ReplayRun:
    if filter_name == ORACLE:
        return _replay_oracle(trace, params_for, groups)
    bank = DomainBank(
        lambda name: replace(params_for(name), filter=filter_name),
        [replace(g, params=replace(g.params, filter=filter_name)) for g in groups],
    )
    n = len(trace)
    prediction, allocation, in_force = np.empty(n), np.empty(n), np.empty(n)
    names = trace.domain
    ustd = trace.usage_std  # the 1-s samples' std, if known
    for idx in _time_blocks(trace):
        block_names = [names[i] for i in idx]
        step = bank.step(
            block_names,
            trace.usage_pct[idx],
            usage_std=None if ustd is None else ustd[idx],
        )
        if len(step.names) != len(idx):
            _missing_group_member(trace, idx, set(step.names))
        row_of = dict(zip(block_names, idx, strict=True))
        rows = np.fromiter((row_of[d] for d in step.names), np.int64, len(step.names))
        prediction[rows] = step.prediction
        allocation[rows] = step.allocation
        in_force[rows] = step.allocation_in_force
    _check_finite(trace, filter_name, (prediction, allocation, in_force))
    return ReplayRun(filter_name, prediction, allocation, in_force)


def _check_finite(trace: Trace, filter_name: str, columns: Sequence[np.ndarray]) -> None:
    """Refuse a run with a NaN or infinite value: one clear line rather than a bad --out."""
    bad = ~np.logical_and.reduce([np.isfinite(c) for c in columns])
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise TraceError(
            f"{trace.path}: {filter_name} computed a non-finite value for the row of domain "
            f"{trace.domain[row]!r} at time {trace.time_s[row]:g} (usage "
            f"{trace.usage_pct[row]:g}): the parameters or the values are too large"
        )


def _missing_group_member(trace: Trace, idx: np.ndarray, stepped: set[str]) -> None:
    skipped = sorted({trace.domain[i] for i in idx} - stepped)
    t = trace.time_s[idx[0]]
    raise TraceError(
        f"{trace.path}: at time {t:g}, MIMO group member(s) {', '.join(skipped)} have a row "
        "but other members of their group do not; a group needs every member in every interval"
    )


def _replay_oracle(
    trace: Trace,
    params_for: Callable[[str], FilterParams],
    groups: Sequence[GroupSpec],
) -> ReplayRun:
    """Allocate each interval's actual usage / c: the bound no predictor can beat."""
    group_params = {d: g.params for g in groups for d in g.domains}
    n = len(trace)
    prediction, allocation, in_force = np.empty(n), np.empty(n), np.empty(n)
    rows_of: dict[str, list[int]] = {}
    for i, d in enumerate(trace.domain):
        rows_of.setdefault(d, []).append(i)
    for d, rows_list in rows_of.items():
        p = group_params.get(d) or params_for(d)
        rows = np.asarray(rows_list)  # already in time order (checked by read_trace)
        y = trace.usage_pct[rows]
        y_next = np.append(y[1:], y[-1])  # the last interval's "next" is held at its usage
        y_before = np.append(0.0, y[:-1])
        args = (p.c, p.a_min, p.a_max, p.floor_at_usage)
        in_force[rows] = allocate(y, y_before, *args)
        prediction[rows] = y_next
        allocation[rows] = allocate(y_next, y, *args)
    _check_finite(trace, ORACLE, (prediction, allocation, in_force))
    return ReplayRun(ORACLE, prediction, allocation, in_force)


def summarize(trace: Trace, run: ReplayRun) -> Summary:
    usage, alloc = trace.usage_pct, run.in_force
    return Summary(
        filter=run.filter,
        intervals=len(usage),
        mean_usage_pct=float(usage.mean()),
        mean_allocation_pct=float(alloc.mean()),
        slack=float(1.0 - usage.sum() / alloc.sum()),
        shortfall=float(np.mean(usage > alloc)),
    )


def write_runs_csv(path: str | Path, trace: Trace, runs: Sequence[ReplayRun]) -> None:
    """One row per input row, input order; written to a temp file then renamed (atomic).

    A target that exists and is not a regular file (/dev/null, a FIFO) is written in place:
    renaming over it would replace the device with a file."""
    path = Path(path)
    if len(runs) == 1:
        header = ["time", "domain", "usage", "prediction", "allocation"]
    else:
        header = ["time", "domain", "usage"]
        for r in runs:
            header += [f"prediction_{r.filter}", f"allocation_{r.filter}"]
    columns = [trace.time_s, trace.usage_pct]
    for r in runs:
        columns += [r.prediction, r.allocation]
    text = [[f"{x:.10g}" for x in columns[0].tolist()], list(trace.domain)]
    text += [[f"{x:.6f}" for x in col.tolist()] for col in columns[1:]]

    def write(fh: TextIO) -> None:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(zip(*text, strict=True))

    if path.exists() and not path.is_file():
        with open(path, "w", newline="", encoding="utf-8") as fh:
            write(fh)
        return
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def format_table(trace_path: str, summaries: Sequence[Summary]) -> str:
    lines = [
        f"trace: {trace_path}",
        f"{'filter':<10} {'intervals':>9} {'mean usage %':>12} {'mean alloc %':>12} "
        f"{'slack':>7} {'shortfall':>9}",
    ]
    for s in summaries:
        lines.append(
            f"{s.filter:<10} {s.intervals:>9d} {s.mean_usage_pct:>12.2f} "
            f"{s.mean_allocation_pct:>12.2f} {s.slack:>7.3f} {s.shortfall:>9.3f}"
        )
    return "\n".join(lines)
