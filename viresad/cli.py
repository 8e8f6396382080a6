"""Command line: `viresad --config FILE [--check]` runs the daemon; subcommands sit beside it."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

from viresad import __version__
from viresad.backends.base import Backend, BackendError, DomainRef
from viresad.config import Config, ConfigError, load
from viresad.declare import declaration, default, scalar
from viresad.params import FILTERS, GROUP_DEFAULT_THETA, FilterParams, GroupSpec, group_params
from viresad.replay import ORACLE, format_table, replay, summarize, write_runs_csv
from viresad.trace import TraceError, read_trace
from viresad.workloads import WORKLOADS

if TYPE_CHECKING:  # caps pulls in metrics and prometheus_client: not at replay's start
    from viresad.caps import ExitResult

EXIT_FAILED = 1  # restore/uncap: a domain's cap could not be written
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it


class UsageError(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="viresad",
        allow_abbrev=False,
        description="Robust dynamic CPU provisioning for virtualized hosts. "
        "Without a subcommand, runs the daemon.",
    )
    parser.add_argument("--version", action="version", version=f"viresad {__version__}")
    parser.add_argument("--config", metavar="FILE", help="host configuration (YAML)")
    parser.add_argument("--check", action="store_true", help="only validate --config and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    rp = sub.add_parser(
        "replay", allow_abbrev=False, help="replay a usage trace through the controllers (offline)"
    )
    rp.add_argument(
        "trace",
        metavar="TRACE",
        nargs="+",
        help="CSV or .csv.gz with time,domain,usage (.parquet files or directories: fleet extra)",
    )
    rp.add_argument(
        "--config",
        dest="replay_config",
        metavar="FILE",
        help="take controller:, domains: and groups: from this daemon config",
    )
    _add_param_flags(rp, "every domain's and group's value")
    rp.add_argument(
        "--group",
        action="append",
        default=[],
        metavar="NAME=DOM1,DOM2",
        help="control these domains jointly as one MIMO group (repeatable)",
    )
    rp.add_argument(
        "--compare",
        metavar="F1,F2,...",
        help=f"run several of {','.join((*FILTERS, ORACLE))} side by side",
    )
    rp.add_argument("--out", metavar="OUT.csv", help="write every interval's prediction/allocation")
    rp.add_argument("--format", choices=("text", "json"), default="text")
    _add_fleet_flags(rp)  # viresad/fleet/cli.py

    fr = sub.add_parser(
        "frontier",
        allow_abbrev=False,
        help="each filter's slack/shortfall frontier over its knob, per trace (offline)",
    )
    fr.add_argument("trace", metavar="TRACE", nargs="+", help="as for replay")
    fr.add_argument(
        "--filters",
        default="kalman,hinf,mcckf,last,adaptive,oracle",
        metavar="F1,F2,...",
        help=f"comma-separated: {', '.join((*FILTERS, ORACLE))}",
    )
    fr.add_argument(
        "--knob",
        metavar="c=LO:HI:STEP|target=LO:HI[:STEP]",
        help="the sweep (default c=0.5:0.95:0.05; adaptive: target=0.005:0.2, 10 log steps)",
    )
    fr.add_argument("--out", metavar="DIR", required=True, help="CSV, JSON, PNGs, summary.txt")
    fr.add_argument("--config", dest="replay_config", metavar="FILE", help="as for replay")
    fr.add_argument("--format", choices=("text", "json"), default="text")
    _add_param_flags(fr, "every domain's value")
    _add_fleet_flags(fr)
    fr.set_defaults(group=[], compare=None)

    # viresad record: sample like the daemon, write no cap, append a trace
    rec = sub.add_parser(
        "record",
        allow_abbrev=False,
        help="sample the host like the daemon (no cap written) and append a replay trace",
    )
    rec.add_argument(
        "--config", dest="record_config", metavar="FILE", required=True, help="host config"
    )
    rec.add_argument("--out", required=True, metavar="TRACE", help="TRACE.csv or TRACE.csv.gz")
    rec.add_argument("--intervals", type=int, default=None, help="stop after N intervals")

    ex = sub.add_parser(
        "experiment",
        allow_abbrev=False,
        help="the paper's closed-loop comparison of controllers (simulated host)",
    )
    ex.add_argument("--workload", choices=tuple(WORKLOADS), default="wl1")
    ex.add_argument(
        "--filters",
        default="kalman,hinf,mcckf,last,static",
        help=f"comma-separated: {', '.join((*FILTERS, 'static', 'oracle'))}",
    )
    ex.add_argument("--backend", choices=("fake", "cgroup"), default="fake")
    ex.add_argument("--repeat", type=int, default=1, help="runs per controller (seeds S..S+N-1)")
    ex.add_argument("--seed", type=int, default=1)
    ex.add_argument(
        "--config",
        dest="experiment_config",
        metavar="FILE",
        help="take the controller: parameters from this daemon config",
    )
    ex.add_argument("--out", metavar="DIR", help="write per-controller CSV, JSON and PNG here")
    # the paper's MIMO half and parameter studies (logic in viresad/lab/experiment.py)
    ex.add_argument(
        "--mimo",
        action="store_true",
        help=f"web+db as one MIMO group (theta {GROUP_DEFAULT_THETA:g})",
    )
    ex.add_argument(
        "--sweep",
        metavar="NAME=A:B:STEP|V1,V2",
        help="a parameter study (theta, sigma, window, c), e.g. theta=0.1:0.9:0.2",
    )
    ex.add_argument("--clients", type=int, metavar="N", help="with --static-clients: N clients")
    ex.add_argument(
        "--static-clients", action="store_true", help="a constant client count (--clients)"
    )
    _add_param_flags(ex, "the controller: parameters", skip=("filter",))  # --filters chooses

    for mode, what in (
        ("restore", "give every domain viresad capped the cap it had before viresad"),
        ("uncap", "remove the cap of every domain viresad capped"),
    ):
        sp = sub.add_parser(
            mode,
            allow_abbrev=False,
            help=f"{what} (from the state file; stop the daemon first)",
        )
        sp.add_argument(
            "--config",
            dest="state_config",
            metavar="FILE",
            required=True,
            help="the daemon's configuration (its backend and state_file)",
        )
    return parser


def _add_param_flags(
    parser: argparse.ArgumentParser, what: str, skip: tuple[str, ...] = ()
) -> None:
    """One flag per declared controller parameter: --a-min for a_min, a bool as --x/--no-x."""
    group = parser.add_argument_group(
        "controller parameters",
        f"override {what} (from --config, else the defaults shown; docs/configuration.md)",
    )
    for f in fields(FilterParams):
        if f.name in skip:
            continue
        kind, _ = scalar(f)
        d = declaration(f)
        value = default(f)
        shown = _shown(value) + (f" {d['unit']}" if d["unit"] and value is not None else "")
        text = f"{d['help']} (default {shown})".replace("%", "%%")
        flag = f"--{f.name.replace('_', '-')}"
        if kind is bool:
            group.add_argument(flag, action=argparse.BooleanOptionalAction, help=text)
        else:
            group.add_argument(flag, type=kind, choices=d["choices"] or None, help=text)


def _shown(value: object) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    return "none" if value is None else str(value)


_PARAMS = tuple(f.name for f in fields(FilterParams))


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    """The parameters given as flags."""
    return {k: getattr(args, k) for k in _PARAMS if getattr(args, k, None) is not None}


def _refuse_problems(
    what: str, params: FilterParams, overrides: Mapping[str, object], grouped: bool = False
) -> None:
    """UsageError for the first problem of `params`, naming the flag when one set it."""
    for name, message in params.problems(grouped=grouped):
        flag = f"--{name.replace('_', '-')}" if name in overrides else name
        raise UsageError(f"{what}: {flag} {message}")


def _replay_plan(args: argparse.Namespace, config: Config) -> tuple[list[str], Config]:
    overrides = _overrides(args)
    filters = [overrides.get("filter", config.controller.filter)]
    if args.compare:
        filters = [f.strip() for f in args.compare.split(",") if f.strip()]
        unknown = [f for f in filters if f not in (*FILTERS, ORACLE)]
        if unknown or not filters:
            raise UsageError(
                f"--compare: unknown filter(s) {', '.join(unknown) or '(none)'}; "
                f"choose from {', '.join((*FILTERS, ORACLE))}"
            )
    controller = replace(config.controller, **overrides)
    domains = {d: replace(p, **overrides) for d, p in config.domains.items()}
    groups = [replace(g, params=replace(g.params, **overrides)) for g in config.groups]
    taken = {d for g in groups for d in g.domains}
    for spec in args.group:
        name, sep, members = spec.partition("=")
        doms = tuple(d.strip() for d in members.split(",") if d.strip())
        if not sep or not name or len(doms) < 2:
            raise UsageError(f"--group {spec!r}: expected NAME=DOM1,DOM2[,...] with 2+ domains")
        if taken & set(doms):
            raise UsageError(
                f"--group {spec!r}: {', '.join(sorted(taken & set(doms)))} already in a group"
            )
        taken |= set(doms)
        groups.append(GroupSpec(name, doms, group_params(config.controller, overrides)))
    for f in filters:
        checks: list[tuple[str, FilterParams, bool]] = [("controller", controller, False)]
        checks += [(f"domain {d}", p, False) for d, p in domains.items()]
        checks += [(f"group {g.name}", g.params, True) for g in groups]
        for what, params, grouped in checks:
            candidate = params if f == ORACLE else replace(params, filter=f)
            _refuse_problems(what, candidate, overrides, grouped)
    plan = replace(config, controller=controller, domains=domains, groups=tuple(groups))
    return filters, plan


def _experiment_params(args: argparse.Namespace, controllers: list[str]) -> FilterParams:
    """--config's controller: (else the defaults) with the parameter flags, checked for each
    of the paper's filters among the controllers."""
    base = load(args.experiment_config).controller if args.experiment_config else FilterParams()
    overrides = _overrides(args)
    params = replace(base, **overrides)
    for ctl in controllers:
        candidate = replace(params, filter=ctl) if ctl in FILTERS else params
        _refuse_problems(f"controller {ctl}", candidate, overrides)
    return params


def _add_fleet_flags(parser: argparse.ArgumentParser) -> None:
    from viresad.fleet.cli import add_flags

    add_flags(parser)


def _run_replay(args: argparse.Namespace) -> int:
    config = load(args.replay_config) if args.replay_config else Config()
    filters, plan = _replay_plan(args, config)
    from viresad.fleet.cli import run_replay, wanted

    if wanted(args):  # Arrow, when installed, or what only it reads (Parquet, Dask)
        return run_replay(args, filters, plan)
    args.trace = args.trace[0]
    trace = read_trace(args.trace)
    grouped = {d for g in plan.groups for d in g.domains}
    absent = sorted(grouped - set(trace.domains()))
    if absent:
        raise UsageError(f"group domain(s) {', '.join(absent)} do not occur in {trace.path}")
    runs = [replay(trace, f, plan.params_for, plan.groups) for f in filters]
    summaries = [summarize(trace, r) for r in runs]
    if args.out:
        write_runs_csv(args.out, trace, runs)
    if args.format == "json":
        print(
            json.dumps(
                {
                    "trace": trace.path,
                    "domains": len(trace.domains()),
                    "filters": [s.as_dict() for s in summaries],
                },
                indent=2,
            )
        )
    else:
        print(format_table(trace.path, summaries))
    return 0


def _run_frontier(args: argparse.Namespace) -> int:
    from viresad.fleet.cli import run_frontier

    config = load(args.replay_config) if args.replay_config else Config()
    args.compare = args.filters
    filters, plan = _replay_plan(args, config)
    if plan.groups:
        raise UsageError("frontier: MIMO groups (from --config) are not swept; replay them")
    return run_frontier(args, filters, plan)


def _run_experiment(args: argparse.Namespace) -> int:
    from pathlib import Path

    from viresad.lab import experiment

    controllers = [f.strip() for f in args.filters.split(",") if f.strip()]
    unknown = [c for c in controllers if c not in experiment.CONTROLLERS]
    if unknown or not controllers:
        raise UsageError(
            f"--filters: unknown controller(s) {', '.join(unknown) or '(none)'}; "
            f"choose from {', '.join(experiment.CONTROLLERS)}"
        )
    if args.repeat < 1:
        raise UsageError("--repeat must be >= 1")
    if args.backend == "cgroup" and args.sweep:
        raise UsageError("--sweep runs on the simulated host only")
    runner = experiment.run_controller
    if args.backend == "cgroup":
        from viresad.lab.testbed.run import run_testbed_controller, testbed_unavailable_reason

        if "oracle" in controllers:
            raise UsageError("--backend cgroup: 'oracle' exists only on the simulated host")
        reason = testbed_unavailable_reason()
        if reason:
            raise UsageError(f"--backend cgroup: {reason}")
        runner = run_testbed_controller
    params = _experiment_params(args, controllers)
    if args.static_clients != (args.clients is not None) or (args.clients or 1) < 1:
        raise UsageError("--static-clients and --clients N >= 1 go together")
    # --theta with --mimo: the group's (else GROUP_DEFAULT_THETA)
    theta = _overrides(args).get("theta")
    if args.mimo:
        for ctl in controllers:
            if experiment.uses_group(ctl, True):
                own = {} if theta is None else {"theta": theta}
                grouped = group_params(replace(params, filter=ctl), own)
                _refuse_problems(f"MIMO {ctl}", grouped, _overrides(args), grouped=True)
    seeds = [args.seed + k for k in range(args.repeat)]
    out = Path(args.out) if args.out else None
    try:
        sweep = experiment.parse_sweep(args.sweep) if args.sweep else None
    except ValueError as err:
        raise UsageError(str(err)) from None
    kw = {"mimo": args.mimo, "static_clients": args.clients, "out": out, "group_theta": theta}
    if sweep:
        text = experiment.run_sweep(*sweep, controllers, args.workload, seeds, params, **kw)
    else:
        args_ = (runner, controllers, args.workload, seeds, params)
        text = experiment.run_table(*args_, backend=args.backend, **kw)
    print(text)
    return 0


RESTORE_CHUNK = 16  # writes between two polls: Xen refuses writes on a mapping 30 s old


def _apply_in_chunks(
    backend: Backend, mode: str, targets: Mapping[DomainRef, int], caps: Mapping[DomainRef, int]
) -> ExitResult:
    """apply_targets a chunk at a time, polling between chunks (which refreshes the
    backend's name <-> domid mapping), without a deadline: each call has its timeout."""
    from viresad.caps import ExitResult, apply_targets

    items = list(targets.items())
    done: list[DomainRef] = []
    failed: dict[DomainRef, str] = {}
    for i in range(0, len(items), RESTORE_CHUNK):
        part = apply_targets(
            backend, mode, dict(items[i : i + RESTORE_CHUNK]), None, in_force=caps, label="viresad"
        )
        done += part.done
        failed.update(part.failed)
        try:
            backend.poll()
        except BackendError as err:
            print(f"viresad: warning: {mode}: {err}", file=sys.stderr)
    return ExitResult(mode, tuple(done), failed)


def _run_state_command(mode: str, config_path: str) -> int:
    """`viresad restore|uncap`: apply the state file's originals (or no cap) to the domains
    viresad capped, for an operator removing viresad. 0 when every one is done."""
    from viresad.caps import exit_targets, split_absent
    from viresad.daemon import make_backend, setup_logging
    from viresad.state import Identity, StateStore

    config = load(config_path)
    if not config.state_file:
        raise UsageError(f'{config_path}: state_file is "": there is no state file to {mode} from')
    setup_logging(config.log_level)
    store = StateStore(Path(config.state_file), Identity.here(config.backend))
    if not store.path or not store.path.exists():
        print(f"viresad {mode}: no state file {config.state_file}: nothing to do")
        return 0
    if not store.lock():
        print(
            f"viresad: error: {config.state_file} is locked: viresad is running; "
            "stop it first (its on_exit applies the same)",
            file=sys.stderr,
        )
        return EXIT_FAILED
    problem = store.load()  # a corrupt or foreign file is set aside (logged)
    if problem is not None:
        print(f"viresad: error: {config.state_file}: {problem}: nothing done", file=sys.stderr)
        return EXIT_FAILED
    entries = store.entries()
    if not entries:
        print(f"viresad {mode}: the state file lists no domain: nothing to do")
        return 0
    backend, _clock = make_backend(config)
    try:
        try:
            backend.start()
            caps = backend.read_caps()
        except BackendError as err:
            print(f"viresad: error: {mode}: cannot read the domains: {err}", file=sys.stderr)
            return EXIT_FAILED
        # The daemon's rule: an entry goes when its instance is surely gone; one simply not
        # listed (a row skipped as malformed) is kept for the next run.
        gone, unlisted = split_absent(entries, caps)
        for ref in gone:
            print(f"viresad {mode}: {ref.name} (domid {ref.domid}): gone, nothing to do")
        for ref in unlisted:
            print(
                f"viresad: error: {mode}: {ref.name} (domid {ref.domid}): not listed (a row "
                "skipped?): kept in the state file; run this again once it is listed",
                file=sys.stderr,
            )
        present = [e for r, e in entries.items() if r in caps]
        targets = exit_targets(mode, present)
        result = _apply_in_chunks(backend, mode, targets, caps)
    finally:
        backend.close()
    for ref in result.done:
        cap = targets[ref]
        print(
            f"viresad {mode}: {ref.name} (domid {ref.domid}): {f'cap {cap}' if cap else 'no cap'}"
        )
    for ref, why in result.failed.items():
        print(f"viresad: error: {mode}: {ref.name} (domid {ref.domid}): {why}", file=sys.stderr)
    unwritten = [e.ref for e in present if not e.written]
    store.drop((*result.done, *gone, *unwritten))
    if not store.save():
        print(f"viresad: error: {config.state_file} could not be updated", file=sys.stderr)
        return EXIT_FAILED
    return 0 if result.complete and not unlisted else EXIT_FAILED


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command in ("restore", "uncap"):
            return _run_state_command(args.command, args.state_config)
        if args.command == "replay":
            return _run_replay(args)
        if args.command == "experiment":
            return _run_experiment(args)
        if args.command == "frontier":
            return _run_frontier(args)
        if args.command == "record":
            from viresad.record import RecordError, record

            if args.intervals is not None and args.intervals < 1:
                raise UsageError(f"record: --intervals must be >= 1, got {args.intervals}")
            try:
                got = record(load(args.record_config), args.out, max_intervals=args.intervals)
            except RecordError as exc:
                raise UsageError(str(exc)) from exc
            print(f"{args.out}: {got.rows} rows, {got.intervals} intervals", file=sys.stderr)
            return 0
        if not args.config:
            _parser().error("--config FILE is required to run the daemon (see config/demo.yaml)")
        config = load(args.config)
        if args.check:
            from viresad.backends import host_problems

            # Warnings only: a file may be checked on another machine than its host.
            for problem in host_problems(config):
                print(f"viresad: warning: {problem}", file=sys.stderr)
            print(f"{args.config}: configuration is valid")
            return 0
        from viresad.daemon import run_daemon

        return run_daemon(config, config_path=args.config)
    except ConfigError as exc:
        for problem in exc.problems:
            print(f"viresad: error: {problem}", file=sys.stderr)
        return EXIT_USAGE
    except (TraceError, UsageError) as exc:
        print(f"viresad: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"viresad: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # Ctrl-C in replay or experiment (the daemon handles SIGINT)
        print("viresad: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
