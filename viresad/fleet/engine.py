"""The batch function: replay one batch of whole domains through each filter, vectorised.

Domains are independent, so a batch is a closed problem: one SisoBank with a slot per
domain, stepped once per distinct time of the batch (the bank's arrays hold every domain
of the batch), with no per-row Python. MIMO groups go through viresad.replay (DomainBank).
The results are those of viresad.replay.replay, value for value (tests/unit/test_fleet.py).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from viresad.allocation import allocate
from viresad.filters.bank import SisoBank
from viresad.fleet.io import Batch
from viresad.params import FilterParams, GroupSpec
from viresad.replay import ORACLE, ReplayRun, Summary, replay
from viresad.trace import TraceError

ParamsFor = Callable[[str], FilterParams]


def replay_batch(
    batch: Batch, filter_name: str, params_for: ParamsFor, groups: Sequence[GroupSpec] = ()
) -> ReplayRun:
    if groups:
        return replay(batch.to_trace(), filter_name, params_for, groups)
    if filter_name == ORACLE:
        run = _oracle(batch, params_for)
    else:
        run = _siso(batch, filter_name, params_for)
    _check_finite(batch, run)
    return run


def _slots(bank: SisoBank, names: Sequence[str], params_for: ParamsFor, filter_name: str):
    """A slot per domain. Domains sharing one FilterParams object (the usual case: no
    per-domain config) are added in one SisoBank.add_many call (add() is Python per
    domain, ~20 us: 20 s at 1,000,000 domains)."""
    made: dict[int, tuple[FilterParams, FilterParams, list[int]]] = {}
    for i, name in enumerate(names):
        p = params_for(name)
        entry = made.get(id(p))
        if entry is None:
            entry = made[id(p)] = (p, replace(p, filter=filter_name), [])
        entry[2].append(i)
    slots = np.empty(len(names), dtype=np.int64)
    for _, q, members in made.values():
        slots[members] = bank.add_many(q, len(members))
    return slots


def _grid(batch: Batch) -> int:
    """K when the batch is D domains x the same K times, one domain after another (as
    PlanetLab's files and the generator write them), else 0."""
    n, d = len(batch), len(batch.names)
    if d == 0 or n % d:
        return 0
    k = n // d
    t = batch.time_s.reshape(d, k)
    if not (batch.codes.reshape(d, k) == np.arange(d)[:, None]).all():
        return 0
    return k if (t == t[0]).all() else 0


def _siso(batch: Batch, filter_name: str, params_for: ParamsFor) -> ReplayRun:
    bank = SisoBank(capacity=len(batch.names))
    slot_of = _slots(bank, batch.names, params_for, filter_name)
    k = _grid(batch)
    if k:
        return _siso_grid(batch, filter_name, bank, slot_of, k)
    n = len(batch)
    prediction, allocation, in_force = np.empty(n), np.empty(n), np.empty(n)
    order = np.argsort(batch.time_s, kind="stable")
    cuts = np.flatnonzero(np.diff(batch.time_s[order])) + 1
    bounds = np.concatenate(([0], cuts, [n]))
    usage, ustd = batch.usage_pct, batch.usage_std
    for a, b in itertools.pairwise(bounds):
        idx = order[a:b]
        step = bank.step(
            slot_of[batch.codes[idx]],
            usage[idx],
            usage_std=None if ustd is None else ustd[idx],
        )
        prediction[idx] = step.prediction
        allocation[idx] = step.allocation
        in_force[idx] = step.allocation_in_force
    return ReplayRun(filter_name, prediction, allocation, in_force)


def _siso_grid(
    batch: Batch, filter_name: str, bank: SisoBank, slots: np.ndarray, k: int
) -> ReplayRun:
    """The same steps on a D x K grid: interval j is column j of the row-major (domain,
    interval) arrays, read and written in place (strided; no sort, no scatter, no copy)."""
    d = len(batch.names)
    grid = lambda a: None if a is None else a.reshape(d, k)  # noqa: E731
    usage, ustd = grid(batch.usage_pct), grid(batch.usage_std)
    out = np.empty((3, d, k))
    for j in range(k):
        step = bank.step(
            slots,
            usage[:, j],
            usage_std=None if ustd is None else ustd[:, j],
        )
        out[0, :, j], out[1, :, j], out[2, :, j] = (
            step.prediction,
            step.allocation,
            step.allocation_in_force,
        )
    return ReplayRun(filter_name, out[0].reshape(-1), out[1].reshape(-1), out[2].reshape(-1))


def _oracle(batch: Batch, params_for: ParamsFor) -> ReplayRun:
    """viresad.replay's oracle (usage / c of the interval itself), per domain, vectorised."""
    n = len(batch)
    order = np.lexsort((batch.time_s, batch.codes))  # each domain's rows in time order
    codes = batch.codes[order]
    y = batch.usage_pct[order]
    last = np.ones(n, dtype=bool)
    last[:-1] = codes[1:] != codes[:-1]
    first = np.ones(n, dtype=bool)
    first[1:] = codes[1:] != codes[:-1]
    y_next = np.where(last, y, np.roll(y, -1))
    y_before = np.where(first, 0.0, np.roll(y, 1))
    per = [params_for(d) for d in batch.names]
    col = lambda f: np.array([getattr(p, f) for p in per], dtype=float)[codes]  # noqa: E731
    c, a_min, a_max = col("c"), col("a_min"), col("a_max")
    floor = np.array([p.floor_at_usage for p in per], dtype=bool)[codes]
    in_force, prediction, allocation = np.empty(n), np.empty(n), np.empty(n)
    in_force[order] = allocate(y, y_before, c, a_min, a_max, floor)
    allocation[order] = allocate(y_next, y, c, a_min, a_max, floor)
    prediction[order] = y_next
    return ReplayRun(ORACLE, prediction, allocation, in_force)


def _check_finite(batch: Batch, run: ReplayRun) -> None:
    bad = ~(np.isfinite(run.prediction) & np.isfinite(run.allocation) & np.isfinite(run.in_force))
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise TraceError(
            f"{batch.path}: {run.filter} computed a non-finite value for the row of domain "
            f"{batch.names[batch.codes[row]]!r} at time {batch.time_s[row]:g} (usage "
            f"{batch.usage_pct[row]:g}): the parameters or the values are too large"
        )


@dataclass(frozen=True)
class Sums:
    """A batch's share of a summary: sums that add up across batches, parts and workers."""

    rows: int
    usage: float
    allocation: float
    short: int  # intervals with usage > allocation in force
    deficit: float  # sum of max(0, usage - allocation in force)

    @classmethod
    def of(cls, usage: np.ndarray, run: ReplayRun) -> Sums:
        a = run.in_force
        return cls(
            len(usage),
            float(usage.sum()),
            float(a.sum()),
            int(np.count_nonzero(usage > a)),
            float(np.maximum(usage - a, 0.0).sum()),
        )


def combine(filter_name: str, parts: Sequence[Sums]) -> tuple[Summary, float]:
    """The summary of all parts (in a fixed order: the same on every engine) and the CPU
    deficit (sum of max(0, usage - allocation) / sum of usage)."""
    n = sum(p.rows for p in parts)
    u, a = math.fsum(p.usage for p in parts), math.fsum(p.allocation for p in parts)
    short = sum(p.short for p in parts)
    deficit = math.fsum(p.deficit for p in parts)
    summary = Summary(
        filter=filter_name,
        intervals=n,
        mean_usage_pct=u / n,
        mean_allocation_pct=a / n,
        slack=1.0 - u / a,
        shortfall=short / n,
    )
    return summary, (deficit / u if u > 0 else 0.0)
