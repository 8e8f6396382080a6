"""Flags and command bodies of `viresad replay` (fleet part) and `viresad frontier`.

Imported by viresad/cli.py for its argument wiring: nothing here imports pyarrow or dask
at module level, so the daemon's command line works without the fleet extra.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from viresad.config import Config
from viresad.fleet import FLEET_HINT, have_arrow, require_arrow
from viresad.trace import TraceError, trace_stem


def add_flags(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("fleet scale (the fleet extra: pip install 'viresad[fleet]')")
    g.add_argument(
        "--engine",
        choices=("local", "dask"),
        default="local",
        help="local: this process; dask: the parts of a Parquet dataset on a Dask cluster",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="Dask scheduler (tcp://host:8786); default: a LocalCluster on this machine",
    )
    g.add_argument(
        "--workers", type=int, default=2, help="LocalCluster workers (without --scheduler)"
    )
    g.add_argument(
        "--batch-domains",
        type=int,
        metavar="N",
        help="replay N domains at a time (bounded memory; a domain's rows must be together); "
        "0: the whole trace at once; default: at once below 256 MB, else 10000",
    )


def _needs_arrow(args: argparse.Namespace) -> bool:
    if args.engine == "dask" or args.batch_domains is not None:
        return True
    outs = [args.out] if getattr(args, "out", None) else []
    paths = [*args.trace, *outs]
    return any("://" in str(p) or str(p).endswith(".parquet") or Path(p).is_dir() for p in paths)


def wanted(args: argparse.Namespace) -> bool:
    """Replay through Arrow: when it is installed, or when the input or flags need it."""
    if have_arrow():
        return True
    if _needs_arrow(args) or len(args.trace) > 1:
        raise TraceError(
            f"this replay (Parquet, several traces, --engine or --batch-domains) needs "
            f"pyarrow: {FLEET_HINT}"
        )
    return False


def _out_for(args: argparse.Namespace, trace: str, kind: str) -> str | None:
    if not args.out:
        return None
    if len(args.trace) == 1:
        return args.out
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = trace_stem(trace)
    return str(out / name) + "/" if kind == "dir" else str(out / f"{name}.csv")


def run_replay(args: argparse.Namespace, filters: list[str], plan: Config) -> int:
    from viresad.fleet.run import check_input, replay_local
    from viresad.replay import format_table

    if args.engine == "dask" and plan.groups:
        raise TraceError("--engine dask: MIMO groups are replayed by the local engine only")
    if len(args.trace) > 1 and args.out and Path(args.out).suffix:
        raise TraceError(f"--out {args.out}: several traces are written into a directory")
    for trace in args.trace:
        check_input(trace)
    if args.engine == "dask":
        from viresad.fleet.dask_engine import replay_dask

        results = [
            replay_dask(
                trace,
                filters,
                plan.params_for,
                _out_for(args, trace, "dir"),
                args.scheduler,
                args.workers,
                args.batch_domains,
            )
            for trace in args.trace
        ]
    else:

        def one(trace: str):
            out = _out_for(args, trace, "csv")
            return replay_local(
                trace, filters, plan.params_for, plan.groups, out, args.batch_domains
            )

        # two traces at a time: one's Arrow reading and writing (which release the GIL)
        # overlaps the other's filter steps; results in the order given
        if len(args.trace) == 1:  # in this thread (numpy's errstate is per thread)
            results = [one(args.trace[0])]
        else:
            with ThreadPoolExecutor(max_workers=2) as pool:
                results = list(pool.map(one, args.trace))
    docs = [
        {
            "trace": r.path,
            "domains": r.domains,
            "filters": [s.as_dict() for s in r.summaries],
        }
        for r in results
    ]
    if args.format == "json":
        print(json.dumps(docs[0] if len(docs) == 1 else {"traces": docs}, indent=2))
    else:
        print("\n\n".join(format_table(r.path, r.summaries) for r in results))
    return 0


def run_frontier(args: argparse.Namespace, filters: list[str], plan: Config) -> int:
    require_arrow("viresad frontier")
    from viresad.fleet.frontier import (
        check_knob,
        compare,
        format_summary,
        knob_for,
        parse_knob,
        write_outputs,
    )
    from viresad.fleet.run import check_input, frontier_local

    given = parse_knob(args.knob) if args.knob else None
    knobs = {f: knob_for(f, given) for f in filters}
    for f in filters:
        check_knob(f, knobs[f], plan.controller)
        for d, p in plan.domains.items():
            try:
                check_knob(f, knobs[f], p)
            except TraceError as exc:
                raise TraceError(f"domain {d}: {exc}") from None
    pts, docs = [], {}
    for trace in args.trace:
        check_input(trace)
        if args.engine == "dask":
            from viresad.fleet.dask_engine import frontier_dask

            mine = frontier_dask(
                trace,
                filters,
                plan.params_for,
                knobs,
                args.scheduler,
                args.workers,
                args.batch_domains,
            )
        else:
            mine = frontier_local(trace, filters, plan.params_for, knobs, args.batch_domains)
        pts += mine
        docs[str(Path(trace))] = compare(mine)
    traces = list(docs)
    write_outputs(Path(args.out), traces, pts, docs)
    if args.format == "json":
        print(json.dumps(docs, indent=2))
    else:
        print("\n\n".join(format_summary(t, docs[t]) for t in traces))
        print(f"\nwritten: {args.out}/frontier.csv, frontier.json, summary.txt and a PNG per trace")
    return 0
