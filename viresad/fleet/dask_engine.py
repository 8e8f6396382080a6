"""`--engine dask`: the batch function mapped over the parts of a Parquet dataset on a
Dask distributed cluster (a LocalCluster when no --scheduler is given).

One task per part (a file of the dataset; a single file is one task): it reads its part,
replays it batch by batch (run.run_part, as the local engine does), writes its rows as
DIR/part-NNNNN-MMMMM.parquet (the names the local engine gives them) and returns its sums;
the client adds them up in part order, so the figures are the local engine's. The workers
must see the input and --out at the same paths (a shared file system).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

from viresad.fleet.engine import ParamsFor
from viresad.fleet.io import is_dir, is_url, iter_batches, parts_of
from viresad.fleet.run import FleetResult, PartResult, finish, frontier_part, run_part
from viresad.fleet.write import RunWriter, parquet_table, part_name, write_part
from viresad.trace import TraceError

CONNECT_TIMEOUT_S = 30


def _client(scheduler: str | None, workers: int):
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise TraceError(
            "--engine dask needs dask[distributed]: pip install 'viresad[fleet]'"
        ) from None
    if scheduler:
        try:
            return Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S}s"), None
        except (OSError, TimeoutError) as exc:
            raise TraceError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    if workers < 1:
        raise TraceError("--workers must be >= 1")
    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    return Client(cluster), cluster


def _tasks(path: Path | str) -> list[tuple[str, str | None]]:
    """(label, part) per task: a directory's files, or the one file."""
    if is_dir(path):
        return [(f"{i:05d}", str(f)) for i, f in enumerate(parts_of(path))]
    return [("00000", None)]


def _replay_task(
    path: str,
    part: str | None,
    label: str,
    filters: Sequence[str],
    params_for: ParamsFor,
    batch_domains: int | None,
    out_dir: str | None,
) -> PartResult:
    batches = iter_batches(path, batch_domains, part=_part(part))

    def emit(batch, runs, j):
        write_part(parquet_table(batch, runs), Path(out_dir) / part_name(f"{label}-{j:05d}"))

    return run_part(batches, filters, params_for, (), emit if out_dir else None)


def _frontier_task(
    path: str,
    part: str | None,
    filters: Sequence[str],
    params_for: ParamsFor,
    knobs: dict,
    batch_domains: int | None,
) -> PartResult:
    batches = iter_batches(path, batch_domains, part=_part(part))
    return frontier_part(batches, filters, params_for, knobs)


def _part(part: str | None) -> Path | str | None:
    return part if part is None or is_url(part) else Path(part)


def _gather(client, futures) -> list:
    from dask.distributed import wait

    wait(futures)
    for f in futures:  # a task's TraceError is the user's problem: one line, as locally
        if f.status == "error":
            exc = f.exception()
            if isinstance(exc, TraceError):
                raise TraceError(str(exc)) from None
    return client.gather(futures)


def replay_dask(
    trace: str,
    filters: Sequence[str],
    params_for: ParamsFor,
    out: str | None,
    scheduler: str | None,
    workers: int,
    batch_domains: int | None,
) -> FleetResult:
    path = trace if is_url(trace) else Path(trace)
    if batch_domains == 0 and is_dir(path):
        raise TraceError("--engine dask replays a dataset part by part: not --batch-domains 0")
    writer = RunWriter(str(out).rstrip("/") + "/", filters) if out else None
    client, cluster = _client(scheduler, workers)
    try:
        futures = [
            client.submit(
                _replay_task,
                str(path),
                part,
                label,
                list(filters),
                params_for,
                batch_domains,
                str(writer.tmp) if writer else None,
                pure=False,
            )
            for label, part in _tasks(path)
        ]
        parts = _gather(client, futures)
        result = finish(str(path), filters, parts)
        if writer is not None:
            writer.commit()
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return result


def frontier_dask(
    trace: str,
    filters: Sequence[str],
    params_for: ParamsFor,
    knobs: dict,
    scheduler: str | None,
    workers: int,
    batch_domains: int | None,
) -> list:
    from viresad.fleet.frontier import points
    from viresad.fleet.run import frontier_points

    path = trace if is_url(trace) else Path(trace)
    client, cluster = _client(scheduler, workers)
    try:
        futures = [
            client.submit(
                _frontier_task,
                str(path),
                part,
                list(filters),
                params_for,
                knobs,
                batch_domains,
                pure=False,
            )
            for _, part in _tasks(path)
        ]
        parts = _gather(client, futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return frontier_points(str(path), filters, knobs, parts, points)
