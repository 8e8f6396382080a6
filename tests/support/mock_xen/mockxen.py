"""Shared code of the mock `xl` and `xentop` used by the tests (never by the daemon).

Both mocks reproduce the output formats and error texts of Xen 4.17's tools (see
docs/xen-tools.md and tests/data/xen/) and are driven by a JSON state file whose path
is in $VIRESAD_MOCK_XEN_STATE. The state is re-read on every `xl` call and before every
`xentop` frame, so a test may change it while the daemon runs. Only fcntl, json, os,
signal, sys and time are imported, to keep start-up fast.

State schema (every key but `domains` is optional)::

    {
      "pools": {"Pool-0": {"sched": "credit2", "cpus": 4}},   # order = cpupool order
      "total_mem_mib": 16384,
      "free_cpus": 0,                        # xl info: CPUs in no pool (nr_cpus counts them)
      "calls_log": "/tmp/x/calls.jsonl",     # else $VIRESAD_MOCK_XEN_CALLS, else STATE.calls.jsonl
      "xentop": {"delay_s": 0.2},            # mock-only: override the -d sleep (fast tests)
      "domains": [
        {"name": "Domain-0", "domid": 0, "mem": 1024, "vcpus": 2, "max_vcpus": 2,
         "pool": "Pool-0", "cpu_seconds": 40.0, "demand_pct": 10.0, "cap": 0, "weight": 256,
         "state": "running", "maxmem_mib": null}
      ],
      "faults": {
        "list": {"exit_code": 1, "stderr": "...", "stdout": "", "hang_s": 3,
                 "hang_after_s": 0, "garbage": true, "truncate": true,
                 "every": 2, "times": 1, "match": ["-c"]},
        "sched-credit2": {...}, "sched-credit": {...}, "cpupool-list": {...}, "info": {...},
        "*": {...},                          # any xl subcommand
        "xentop": {"die_after_frames": 3, "exit_code": 1, "stall_after_frames": 2,
                   "stall_s": 3600, "partial_frame_at": 2, "partial_then": "die",
                   "bad_row": true, "garbage_row": true, "duplicate_rows": true,
                   "unknown_domain": "ghost",
                   "cpu_pct_text": {"name": "web", "text": "1111.0"}}  # that CPU(%) cell
      }
    }

Domain keys: `name` (null = no xenstore name: `(null)` in xl, absent from xentop),
`domid`, `mem` (MiB, 512), `vcpus` (online, 1), `max_vcpus` (= vcpus), `pool` (first
pool), `cpu_seconds` (0; xentop restarts its counter whenever this value changes),
`demand_pct` (CPU wanted, percent of one pCPU; xentop advances the CPU counter by
min(demand, cap or inf, 100 * vcpus) per second), `cap` (0), `weight` (256), `state`
(running/blocked/paused/idle), `maxmem_mib` (mem + 1; null = "no limit", the default
for domid 0).

xl faults: `hang_s` sleeps first; `exit_code`/`stderr`/`stdout` replace the command;
`garbage` prints junk and exits 0; `truncate` (true = half, or a byte count) cuts the
real output; `hang_after_s` runs the command (a cap is written) and then sleeps;
`match` limits the fault to calls containing all those arguments; `every` N fires on
every Nth matching call, `times` N at most N times.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import sys
import time

STATE_ENV = "VIRESAD_MOCK_XEN_STATE"
CALLS_ENV = "VIRESAD_MOCK_XEN_CALLS"

NO_XEN_STDERR = (
    "xencall: error: Could not obtain handle on privileged command interface: "
    "No such file or directory\n"
    "libxl: error: libxl.c:102:libxl_ctx_alloc: cannot open libxc handle: "
    "No such file or directory\n"
    "cannot init xl context\n"
)
GARBAGE = b"\x00\xff<html>502 Bad Gateway</html>\nName ID\n  ?? -- ;$(reboot)\n"

XL_LIST_HEADER = b"Name                                        ID   Mem VCPUs\tState\tTime(s)"
SCHED_HEADER = b"%-33s %4s %6s %4s\n" % (b"Name", b"ID", b"Weight", b"Cap")
# libxl_sched.c line numbers in 4.17's error texts: (get failed, cap range)
_SCHED_LINES = {"credit": (232, 248), "credit2": (439, 455)}
_XENTOP_FIELDS = (
    ("NAME", 10),
    ("STATE", 6),
    ("CPU(sec)", 10),
    ("CPU(%)", 6),
    ("MEM(k)", 10),
    ("MEM(%)", 6),
    ("MAXMEM(k)", 10),
    ("MAXMEM(%)", 9),
    ("VCPUS", 5),
    ("NETS", 4),
    ("NETTX(k)", 8),
    ("NETRX(k)", 8),
    ("VBDS", 4),
    ("VBD_OO", 8),
    ("VBD_RD", 8),
    ("VBD_WR", 8),
    ("VBD_RSECT", 10),
    ("VBD_WSECT", 10),
    ("SSID", 4),
)


# ---------------------------------------------------------------- state and call log


def state_path() -> str:
    path = os.environ.get(STATE_ENV)
    if not path:
        raise SystemExit(f"mock xen: ${STATE_ENV} is not set")
    return path


def read_state(path: str) -> dict:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def write_state(path: str, state: dict) -> None:
    """Replace the state file atomically (a reader sees the old or the new state)."""
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(state, fh, indent=1, ensure_ascii=False)
    os.replace(tmp, path)


def calls_log_path(state: dict, spath: str) -> str:
    return state.get("calls_log") or os.environ.get(CALLS_ENV) or spath + ".calls.jsonl"


def read_calls(path: str) -> list[dict]:
    """All logged `xl` calls, oldest first: [{"argv": [...], "time": ...}, ...]."""
    try:
        with open(path, encoding="utf-8") as fh:
            return [json.loads(line) for line in fh if line.strip()]
    except FileNotFoundError:
        return []


def sched_set_calls(path: str) -> list[list[str]]:
    """argv of every logged `xl sched-credit[2] ... -c N` call (argv[0] is "xl")."""
    out = []
    for call in read_calls(path):
        argv = call["argv"]
        if len(argv) > 1 and argv[1] in ("sched-credit", "sched-credit2") and "-c" in argv:
            out.append(argv)
    return out


def _log_call(log: str, argv: list[str]) -> None:
    line = json.dumps({"argv": argv, "time": time.time()}, ensure_ascii=False) + "\n"
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode("utf-8", "surrogateescape"))
    finally:
        os.close(fd)


# ---------------------------------------------------------------- C formatting helpers


def cbytes(text: str) -> bytes:
    return text.encode("utf-8", "surrogateescape")


def ljust(text: str | None, width: int) -> bytes:
    """printf("%-*s"): pads by BYTES; NULL prints as (null) (glibc)."""
    return cbytes("(null)" if text is None else text).ljust(width)


def rjust(text: str | None, width: int) -> bytes:
    return cbytes("(null)" if text is None else text).rjust(width)


def c_strtol_int(text: str) -> int:
    """`int x = strtol(text, NULL, 10)` on x86-64: no digits -> 0, clamp, truncate to 32 bits."""
    s = text.lstrip(" \t\n\v\f\r")
    sign = 1
    if s[:1] in ("+", "-"):
        sign = -1 if s[0] == "-" else 1
        s = s[1:]
    digits = ""
    for ch in s:
        if "0" <= ch <= "9":
            digits += ch
        else:
            break
    value = sign * int(digits) if digits else 0
    value = max(-(2**63), min(2**63 - 1, value))
    return ((value + 2**31) % 2**32) - 2**31


def c_atoi(text: str) -> int:
    return c_strtol_int(text)


# ---------------------------------------------------------------- the modelled host


def pools(state: dict) -> dict[str, dict]:
    return state.get("pools") or {"Pool-0": {"sched": "credit2", "cpus": 4}}


def pool_of(state: dict, dom: dict) -> str:
    return dom.get("pool") or next(iter(pools(state)))


def sched_of(state: dict, dom: dict) -> str:
    return pools(state).get(pool_of(state, dom), {}).get("sched", "credit2")


def domains(state: dict) -> list[dict]:
    return sorted(state.get("domains", []), key=lambda d: d["domid"])


def online_vcpus(dom: dict) -> int:
    return int(dom.get("vcpus", 1))


def max_vcpus(dom: dict) -> int:
    return int(dom.get("max_vcpus", online_vcpus(dom)))


def run_state(dom: dict) -> str:
    return dom.get("state") or ("running" if dom.get("demand_pct", 0) else "blocked")


def xl_state_letters(dom: dict) -> str:
    st = run_state(dom)
    return {"running": "r-----", "blocked": "-b----", "paused": "--p---"}.get(st, "------")


def xentop_state_letters(dom: dict) -> str:
    st = run_state(dom)
    return {"running": "-----r", "blocked": "--b---", "paused": "----p-"}.get(st, "------")


def find_by_domid(state: dict, domid: int) -> dict | None:
    for dom in state.get("domains", []):
        if dom["domid"] == domid:
            return dom
    return None


# ---------------------------------------------------------------- xl


def xl_list(state: dict, with_pool: bool) -> bytes:
    out = [XL_LIST_HEADER + (b"         Cpupool" if with_pool else b"") + b"\n"]
    for dom in domains(state):
        row = ljust(dom.get("name"), 40) + b" %5d %5d %5d     %s  %8.1f" % (
            dom["domid"],
            int(dom.get("mem", 512)),
            online_vcpus(dom),
            xl_state_letters(dom).encode(),
            float(dom.get("cpu_seconds", 0.0)),
        )
        if with_pool:
            row += rjust(pool_of(state, dom), 16)
        out.append(row + b"\n")
    return b"".join(out)


def xl_cpupool_list(state: dict) -> bytes:
    out = [ljust("Name", 19) + b"CPUs   Sched     Active   Domain count\n"]
    for name, pool in pools(state).items():
        ndom = sum(1 for d in state.get("domains", []) if pool_of(state, d) == name)
        sched = pool.get("sched", "credit2")
        out.append(
            ljust(name, 19)
            + b"%3d %9s       y       %4d\n" % (int(pool.get("cpus", 1)), sched.encode(), ndom)
        )
    return b"".join(out)


def xl_info(state: dict) -> bytes:
    """`xl info` in xl_info.c's order (print_info: node, physinfo, xeninfo), a subset of the
    lines; nr_cpus is the pools' CPUs plus `free_cpus` (CPUs in no pool)."""
    sched = next(iter(pools(state).values())).get("sched", "credit2")
    free = int(state.get("free_cpus", 0))
    ncpus = sum(int(p.get("cpus", 1)) for p in pools(state).values()) + free
    lines = [
        ("host", "mockhost"),
        ("release", "6.1.0-28-amd64"),
        ("machine", "x86_64"),
        ("nr_cpus", str(ncpus)),
        ("max_cpu_id", str(ncpus - 1)),
        ("nr_nodes", "1"),
        ("cores_per_socket", str(ncpus)),
        ("threads_per_core", "1"),
        ("cpu_mhz", "2394.454"),
        ("hw_caps", "178bfbff:f6fa3203:2e500800:040001f3:0000000f:f1bf07a9:00405f4e:00000100"),
        ("virt_caps", "pv hvm hap"),
        ("total_memory", str(state.get("total_mem_mib", 16384))),
        ("free_cpus", str(free)),
        ("xen_major", "4"),
        ("xen_minor", "17"),
        ("xen_version", "4.17.7"),
        ("xen_scheduler", sched),
        ("xen_commandline", "dom0_mem=1024M,max:1024M"),
        ("xend_config_format", "4"),
    ]
    return b"".join(b"%-23s: %s\n" % (k.encode(), cbytes(v)) for k, v in lines)


def sched_pool_line(name: str, sched: str) -> bytes:
    if sched == "credit":
        return b"Cpupool %s: tslice=30ms ratelimit=1000us migration-delay=0us\n" % cbytes(name)
    return b"Cpupool %s: ratelimit=1000us\n" % cbytes(name)


def sched_row(dom: dict) -> bytes:
    return ljust(dom.get("name"), 33) + b" %4d %6d %4d\n" % (
        dom["domid"],
        int(dom.get("weight", 256)),
        int(dom.get("cap", 0)),
    )


def _getopt(args: list[str], with_value: dict[str, str], flags: dict[str, str]):
    """Tiny getopt_long: returns ({canonical option: value}, positional) or raises ValueError."""
    opts: dict[str, str] = {}
    rest: list[str] = []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg.startswith("--") and len(arg) > 2:
            key, eq, val = arg[2:].partition("=")
            short = next((s for s, long in {**with_value, **flags}.items() if long == key), None)
            if short is None:
                raise ValueError(arg)
            if short in with_value and not eq:
                i += 1
                if i >= len(args):
                    raise ValueError(arg)
                val = args[i]
            opts[short] = val
        elif arg.startswith("-") and len(arg) > 1:
            short = arg[1]
            if short in flags:
                opts[short] = ""
            elif short in with_value:
                if len(arg) > 2:
                    opts[short] = arg[2:]
                else:
                    i += 1
                    if i >= len(args):
                        raise ValueError(arg)
                    opts[short] = args[i]
            else:
                raise ValueError(arg)
        else:
            rest.append(arg)
        i += 1
    return opts, rest


def _libxl_err(sched: str, domid: int, which: int, text: str) -> str:
    prefix = f"Domain {domid}:" if domid != 0 else ""
    line = _SCHED_LINES[sched][which]
    return f"libxl: error: libxl_sched.c:{line}:sched_{sched}_domain_set: {prefix}{text}\n"


def xl_sched(state: dict, spath: str, sched: str, args: list[str]) -> tuple[int, bytes, str]:
    try:
        opts, rest = _getopt(
            args,
            {"d": "domain", "w": "weight", "c": "cap", "p": "cpupool"},
            {"s": "schedparam"},
        )
    except ValueError as exc:
        return 2, b"", f"mock xl sched-{sched}: unsupported option {exc}\n"
    if rest or "p" in opts or "s" in opts:
        return 2, b"", f"mock xl sched-{sched}: -p/-s and arguments are not modelled\n"
    dom_arg = opts.get("d")
    setting = "c" in opts or "w" in opts
    if dom_arg is None:
        if setting:
            return 1, b"", "Must specify a domain.\n"
        out = []
        for name, pool in pools(state).items():
            if pool.get("sched", "credit2") != sched:
                continue
            out.append(sched_pool_line(name, sched))
            out.append(SCHED_HEADER)
            for dom in domains(state):
                if pool_of(state, dom) == name:
                    out.append(sched_row(dom))
        return 0, b"".join(out), ""
    # find_domain(): digits are a domid (no existence check), else a name.
    if dom_arg.isdigit() and dom_arg.isascii():
        domid = int(dom_arg)
        dom = find_by_domid(state, domid)
    else:
        dom = next((d for d in state.get("domains", []) if d.get("name") == dom_arg), None)
        if dom is None:
            return 1, b"", f"{dom_arg} is an invalid domain identifier (rc=-6)\n"
        domid = dom["domid"]
    if not setting:
        if dom is None:
            return 1, SCHED_HEADER, "libxl_domain_sched_params_get failed.\n"
        actual = sched_of(state, dom)
        if actual != sched:
            return (
                1,
                SCHED_HEADER,
                f"libxl_domain_sched_params_get returned {actual} not {sched}.\n",
            )
        return 0, SCHED_HEADER + sched_row(dom), ""
    failed = "libxl_domain_sched_params_set failed.\n"
    if dom is None:
        return 1, b"", failed
    if sched_of(state, dom) != sched:
        err = _libxl_err(sched, domid, 0, f"Getting domain sched {sched}: Invalid argument")
        return 1, b"", err + failed
    weight = c_strtol_int(opts["w"]) if "w" in opts else -1
    cap = c_strtol_int(opts["c"]) if "c" in opts else -1
    if weight != -1 and not 1 <= weight <= 65535:
        err = _libxl_err(
            sched,
            domid,
            1,
            "Cpu weight out of range, valid values are within range from 1 to 65535",
        )
        return 1, b"", err + failed
    limit = 100 * max_vcpus(dom)
    if cap != -1 and not 0 <= cap <= limit:
        err = _libxl_err(
            sched,
            domid,
            1,
            f"Cpu cap out of range, valid range is from 0 to {limit} for specified number of vcpus",
        )
        return 1, b"", err + failed
    if weight != -1 or cap != -1:
        # read-modify-write as late as possible, one xl at a time (parallel writes lose none)
        lock = os.open(spath + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX)
            fresh = read_state(spath)
            target = find_by_domid(fresh, domid)
            if target is not None:
                if weight != -1:
                    target["weight"] = weight
                if cap != -1:
                    target["cap"] = cap
                write_state(spath, fresh)
        finally:
            os.close(lock)
    return 0, b"", ""


def xl_run(state: dict, spath: str, args: list[str]) -> tuple[int, bytes, str]:
    if not args:
        return 1, b"", "Usage xl [-vfNtT] <subcommand> [args]\n"
    sub, rest = args[0], args[1:]
    if sub == "list":
        if any(a not in ("-c", "--cpupool") for a in rest):
            return 2, b"", "mock xl list: only -c is modelled\n"
        return 0, xl_list(state, bool(rest)), ""
    if sub == "cpupool-list":
        if rest:
            return 2, b"", "mock xl cpupool-list: no options are modelled\n"
        return 0, xl_cpupool_list(state), ""
    if sub == "info":
        if rest:
            return 2, b"", "mock xl info: no options are modelled\n"
        return 0, xl_info(state), ""
    if sub in ("sched-credit", "sched-credit2"):
        return xl_sched(state, spath, "credit" if sub == "sched-credit" else "credit2", rest)
    return 1, b"", "command not implemented\n"


def _pick_fault(state: dict, log: str, argv: list[str]) -> dict | None:
    faults = state.get("faults") or {}
    sub = argv[1] if len(argv) > 1 else ""
    for key in (sub, "*"):
        fault = faults.get(key)
        if not fault or key == "xentop":
            continue
        match = fault.get("match") or []
        if any(tok not in argv[1:] for tok in match):
            continue

        def relevant(call_argv: list[str], key: str = key, match: list = match) -> bool:
            if key != "*" and (len(call_argv) < 2 or call_argv[1] != key):
                return False
            return all(tok in call_argv[1:] for tok in match)

        n = sum(1 for c in read_calls(log) if relevant(c["argv"]))  # includes this call
        every = max(1, int(fault.get("every", 1)))
        if n % every:
            continue
        times = fault.get("times")
        if times is not None and n // every > int(times):
            continue
        return fault
    return None


def _write_out(data: bytes, err: str) -> None:
    if data:
        sys.stdout.buffer.write(data)
        sys.stdout.buffer.flush()
    if err:
        sys.stderr.write(err)
        sys.stderr.flush()


def xl_main(argv: list[str]) -> int:
    spath = state_path()
    try:
        state = read_state(spath)
    except (OSError, ValueError):
        _write_out(b"", NO_XEN_STDERR)
        return 1
    args = argv[1:]
    logged = ["xl", *args]
    log = calls_log_path(state, spath)
    _log_call(log, logged)
    fault = _pick_fault(state, log, logged)
    if fault and fault.get("hang_s"):
        time.sleep(float(fault["hang_s"]))
    if fault and ("exit_code" in fault or "stderr" in fault or "stdout" in fault):
        _write_out(cbytes(fault.get("stdout", "")), fault.get("stderr", ""))
        return int(fault.get("exit_code", 1))
    if fault and fault.get("garbage"):
        _write_out(GARBAGE, "")
        return 0
    rc, out, err = xl_run(state, spath, args)
    if fault and fault.get("truncate"):
        keep = fault["truncate"]
        cut = len(out) // 2 if keep is True else int(keep)
        if 0 < cut < len(out) and out[cut - 1 : cut] == b"\n":
            cut += 1  # make sure the last line is cut in the middle
        out = out[:cut]
    _write_out(out, err)
    if fault and fault.get("hang_after_s"):
        time.sleep(float(fault["hang_after_s"]))
    return rc


# ---------------------------------------------------------------- xentop


def xentop_header(name_width: int) -> bytes:
    cells = [b"%*s" % (name_width, b"NAME")]
    cells += [b"%*s" % (w, h.encode()) for h, w in _XENTOP_FIELDS[1:]]
    return b" ".join(cells) + b"\n"


def xentop_row(
    dom: dict,
    name_width: int,
    full: bool,
    cpu_s: int,
    cpu_pct: float,
    total_mib: float,
    pct_text: bytes | None = None,
) -> bytes:
    name = cbytes(dom.get("name") or "")
    name_cell = name.rjust(name_width) if full else name[:10].rjust(10)
    mem_k = int(dom.get("mem", 512)) * 1024
    default_max = None if dom["domid"] == 0 else int(dom.get("mem", 512)) + 1
    maxmem = dom.get("maxmem_mib", default_max)
    if maxmem is None:
        max_cells = b"%10s %9s" % (b"no limit", b"n/a")
    else:
        max_cells = b"%10d %9.1f" % (int(maxmem) * 1024, int(maxmem) / total_mib * 100)
    return (
        name_cell
        + b" %s %10d %6s %10d %6.1f %s %5d %4d %8d %8d %4d %8d %8d %8d %10d %10d %4d\n"
        % (
            xentop_state_letters(dom).encode(),
            cpu_s,
            b"%6.1f" % cpu_pct if pct_text is None else pct_text,
            mem_k,
            mem_k / (total_mib * 1024) * 100,
            max_cells,
            max_vcpus(dom),
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )
    )


def _strcasecmp_key(dom: dict) -> bytes:
    return cbytes(dom.get("name") or "").lower()  # bytes.lower(): ASCII only, like C


def _exit_on_sigterm(signum, frame) -> None:  # xentop -b exits 0 on SIGTERM/SIGINT
    os._exit(0)


def xentop_main(argv: list[str]) -> int:
    try:
        opts, _rest = _getopt(
            argv[1:],
            {"d": "delay", "i": "iterations"},
            {
                "b": "batch",
                "f": "full-name",
                "h": "help",
                "V": "version",
                "n": "networks",
                "x": "vbds",
                "r": "repeat-header",
                "v": "vcpus",
                "z": "dom0-first",
            },
        )
    except ValueError:
        sys.stderr.write(f"Usage: {argv[0]} [OPTION]\n")
        return 1
    if "b" not in opts:
        sys.stderr.write("mock xentop: only batch mode (-b) is modelled\n")
        return 2
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    signal.signal(signal.SIGINT, _exit_on_sigterm)
    delay = c_atoi(opts["d"]) if "d" in opts else 3
    iterations = c_atoi(opts["i"]) if "i" in opts else None
    full = "f" in opts
    spath = state_path()
    state: dict | None = None
    counters: dict[int, float] = {}  # domid -> CPU seconds of this instance
    bases: dict[int, float] = {}  # domid -> the state's cpu_seconds it started from
    prev: dict[int, float] | None = None
    prev_t = 0.0
    name_width = 10
    frames = 0
    out = sys.stdout.buffer
    while True:
        try:
            state = read_state(spath)
        except (OSError, ValueError):
            if state is None:
                sys.stderr.write("Failed to initialize xenstat library\n")
                return 1
        assert state is not None
        fault = (state.get("faults") or {}).get("xentop") or {}
        if "die_after_frames" in fault and frames >= int(fault["die_after_frames"]):
            sys.stderr.write("Failed to retrieve statistics from libxenstat\n")
            return int(fault.get("exit_code", 1))
        now = time.monotonic()
        total_mib = float(state.get("total_mem_mib", 16384))
        listed = []
        current: dict[int, float] = {}
        for dom in state.get("domains", []):
            domid = dom["domid"]
            base = float(dom.get("cpu_seconds", 0.0))
            fresh = domid not in counters or bases.get(domid) != base
            if fresh:
                counters[domid] = base
                bases[domid] = base
            elif prev is not None:
                cap = float(dom.get("cap", 0)) or float("inf")
                rate = min(float(dom.get("demand_pct", 0.0)), cap, 100.0 * online_vcpus(dom))
                counters[domid] += max(0.0, rate) / 100.0 * (now - prev_t)
            current[domid] = counters[domid]
            if prev is None or fresh or domid not in prev or now <= prev_t:
                pct = 0.0
            else:
                pct = (counters[domid] - prev[domid]) / (now - prev_t) * 100.0
            if dom.get("name"):
                listed.append((dom, int(counters[domid]), pct))
        for domid in list(counters):
            if domid not in current:
                del counters[domid], bases[domid]
        listed.sort(key=lambda item: _strcasecmp_key(item[0]))
        if fault.get("unknown_domain"):
            ghost = {"name": fault["unknown_domain"], "domid": 0x7FEF, "mem": 256}
            listed.append((ghost, 0, 0.0))
        if full:
            for dom, _, _ in listed:
                name_width = max(name_width, len(cbytes(dom.get("name") or "")))
        odd = fault.get("cpu_pct_text") or {}  # {"name": N, "text": "1111....0"}: N's CPU(%)
        rows = [
            xentop_row(
                d,
                name_width,
                full,
                s,
                p,
                total_mib,
                cbytes(odd["text"]) if odd and d.get("name") == odd.get("name") else None,
            )
            for d, s, p in listed
        ]
        if fault.get("duplicate_rows"):
            rows += rows
        if fault.get("bad_row") and rows:
            rows.insert(len(rows) // 2, rows[0][: len(rows[0]) // 2] + b"\n")
        if fault.get("garbage_row"):
            rows.insert(0, b"\xff\xfe not a row ;$(reboot) `id` 'q' \"x\"\n")
        frames += 1
        partial = fault.get("partial_frame_at") == frames
        if partial:
            rows = rows[: max(1, len(rows) // 2)]
            rows[-1] = rows[-1][: len(rows[-1]) // 2]  # cut mid-line, no newline
        try:
            out.write(xentop_header(name_width) + b"".join(rows))
            out.flush()
        except BrokenPipeError:
            os._exit(0)
        prev, prev_t = current, now
        if partial:
            then = fault.get("partial_then", "die")
            if then == "die":
                return int(fault.get("exit_code", 1))
            if then == "stall":
                time.sleep(float(fault.get("stall_s", 3600)))
        if "stall_after_frames" in fault and frames == int(fault["stall_after_frames"]):
            time.sleep(float(fault.get("stall_s", 3600)))
        if iterations is not None and iterations > 0 and frames >= iterations:
            return 0
        sleep_s = (state.get("xentop") or {}).get("delay_s")
        time.sleep(float(sleep_s) if sleep_s is not None else max(0, delay))
