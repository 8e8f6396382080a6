"""libvirt backend: the running domains of a libvirtd (KVM or QEMU hosts), through libvirt-python.

Capping a libvirt guest goes through libvirt: a quota written into its cgroup behind
libvirt's back is undone by libvirt (at a vCPU hot-plug, a restart of libvirtd, a
`virsh schedinfo`). The Python binding is imported when the backend is created, not with
this module, so the daemon runs without it; `backend: libvirt` without it is a
configuration error naming the package (`pip install 'viresad[libvirt]'`).

Domains: every active domain of the connection (`libvirt.uri`). A domain is known by its
name, and an instance by its UUID and libvirt's domain ID (the `Id` of `virsh list`, new
at every start): a domain stopped and started again, or undefined and defined again under
the same name (a new UUID), is a new instance. `DomainRef.domid` is a stable number of the
instance, `instance_id(uuid, id)`: 31 bits of SHA-256 of "UUID/ID", never 0 (Domain-0's
domid), the same in every viresad process (the state file relies on that). Lifecycle is
polled: each `poll()` is one `getAllDomainStats` call (active domains only); a domain that
is gone is absent from the next `Poll.domains`. When the call fails (libvirtd restarting,
a timeout), the poll keeps the domains of the previous poll without a sample and records
the error; the connection is opened again at the next poll.

Usage: the stats' `cpu.time` (ns of CPU of the whole domain: vCPUs, emulator and I/O
threads), as the delta over the clock between two polls, in percent of ONE CPU, like every
viresad backend. The first sight of an instance, a poll less than `MIN_ELAPSED_FRACTION` of
`sample_period_s` after the previous one (the baseline is kept) and a counter that went
backwards give no sample. `DomainInfo.max_vcpus` is the stats' `vcpu.current`.

Caps: `setSchedulerParametersFlags(..., VIR_DOMAIN_AFFECT_LIVE)`, in the mode `cap_mode`:

* `global` (default): `global_period` = `period_us`, `global_quota` = C / 100 * period, at
  least 1000 us (the kernel's minimum; `period_us` is at least 100000, so 1 % is 1000 us).
  libvirt puts it on the domain's own cgroup, which holds every thread `cpu.time` counts,
  so cap and usage are the same quantity. A cap reads back as quota / period * 100, rounded
  (at least 1).
* `vcpu`: `vcpu_period` = `period_us`, `vcpu_quota` = C / 100 * period / n for a domain of
  n vCPUs (at least 1000 us: a cap below n % at 100000 us is in force as n %, and reads
  back as the cap written while the quota is viresad's last write), on each vCPU's cgroup.
  The domain then gets at most C % of one CPU in vCPU time, but only when its vCPUs are
  equally busy (one busy vCPU of n gets C / n), and its emulator threads are not capped.
  For hosts whose libvirt lacks `global_quota` (older than 1.3.3). A cap reads back as n *
  quota / period * 100.

viresad writes only the knob of its mode; what an operator set on the others (say a
`vcpu_quota` in global mode) stays in force under viresad's cap. `read_caps` reports that
knob: 0 when its quota is negative (libvirt's "no limit", -1) or at least libvirt's maximum
(17592186044415, VIR_CGROUP_CPU_QUOTA_MAX: what libvirt reports for cgroup v2's "max"; older
versions report 2**64 // 1000); `remove_cap` writes
quota -1 (libvirt's docs: a negative quota is "infinite bandwidth"; 0 means "no value" and
changes nothing). `read_caps` at start is what `on_exit: restore` puts back. A cap is only
written to the instance the last poll saw: the domain is looked up by UUID and its ID
checked first (else kind "identity"; a domain that is no longer running: "not_found").

Time: every libvirt call runs on a worker thread and is waited for at most `timeout_s`
(kind "timeout"; at most 20 s, well within the unit's WatchdogSec=60). A timed-out call
cannot be cancelled: its worker and its connection are abandoned (a daemon thread, still
blocked) and the next call opens a new connection on a new worker; with `MAX_ABANDONED` of
them still blocked, calls fail at once until one returns. With `keepalive_s` > 0 libvirt's
default event loop runs in a daemon thread and the connection sends keepalive messages
every `keepalive_s` (3 unanswered close it), so a hung libvirtd also ends the abandoned
calls, with an error.

Host CPUs: `getInfo()`'s CPU count (the node's active CPUs), read at start and again every
`HostCpus.EVERY_POLLS` polls (after a failure, `HostCpus.RETRY_POLLS`); a failure is
recorded as operation "host_info" and leaves `Poll.host_cpus` None.

Errors (`BackendError`, operation: connect, poll, read_caps, set_cap, remove_cap,
host_info), kinds by libvirt's error code: no such domain, not running -> not_found; access
or authentication denied -> permission; unsupported operation or argument -> unsupported;
operation or agent timeout, and our own deadline -> timeout; a connection that cannot be
opened -> spawn; any other -> read (poll, read_caps, host_info) or write (set_cap,
remove_cap). During polling they are
recorded for `drain_errors()`, never raised. `read_caps` is all or nothing: a domain that
is gone (not_found, identity) is left out and its error recorded, any other failure (a
timeout, no connection, a refused read) is raised, and the whole read has one deadline of
`timeout_s` (a partial answer would read as domains gone, whose originals would be
dropped). libvirt's default handler, which prints every error on stderr, is replaced by one
that does nothing: the errors are raised and counted instead.

Configuration: `LibvirtConfig`, the `libvirt:` section (registered as backend "libvirt" at
the end of this module).
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import importlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from prometheus_client.registry import Collector

from viresad.backends import BackendSpec, register
from viresad.clock import Clock, RealClock
from viresad.config import Check, Config, ConfigError, Path_, declared_problems, field_names
from viresad.declare import setting

from .base import BackendError, DomainInfo, DomainRef, Frame, HostCpus, Poll

__all__ = [
    "CAP_MODES",
    "MAX_QUOTA_US",
    "MIN_QUOTA_US",
    "LibvirtBackend",
    "LibvirtConfig",
    "import_libvirt",
    "instance_id",
]

CAP_MODES = ("global", "vcpu")
MIN_QUOTA_US = 1000  # the kernel refuses a CFS quota below 1 ms
MAX_QUOTA_US = 17_592_186_044_415  # libvirt's largest quota: cgroup v2's "max" reads as it
MAX_ABANDONED = 4  # timed-out calls still blocked before calls fail at once
_MAX_ERRORS = 1000  # undrained errors kept (oldest dropped)
_KEEPALIVE_COUNT = 3  # unanswered keepalive messages before libvirt closes the connection
_INSTALL_HINT = "pip install 'viresad[libvirt]' (or Debian's python3-libvirt)"

T = TypeVar("T")


@dataclass(frozen=True)
class LibvirtConfig:
    """`backend: libvirt`: the active domains of a libvirtd (KVM hosts); every key needs a
    restart."""

    uri: str = setting(
        "qemu:///system",
        "libvirt connection URI (read-write: caps are written).",
        restart=True,
    )
    timeout_s: float = setting(
        5.0,
        "Time limit of one libvirt call, and of one read of every domain's cap (well within "
        "the systemd unit's WatchdogSec=60).",
        unit="s",
        minimum=0,
        maximum=20,
        min_open=True,
        restart=True,
    )
    cap_mode: str = setting(
        "global",
        "global: one quota on the whole domain (global_quota); vcpu: vcpu_quota = cap / vCPUs "
        "on each vCPU (libvirt older than 1.3.3).",
        choices=CAP_MODES,
        restart=True,
    )
    period_us: int = setting(
        100_000,
        "CFS period written with a quota (global_period or vcpu_period); at least 100 ms, so "
        "that a 1 % cap is the kernel's smallest quota (1 ms).",
        unit="us",
        minimum=100_000,
        maximum=1_000_000,
        restart=True,
    )
    keepalive_s: int = setting(
        5,
        "Seconds between keepalive messages to libvirtd (3 unanswered close the connection); "
        "0 sends none.",
        unit="s",
        minimum=0,
        maximum=3600,
        restart=True,
    )


def config_problems(section: LibvirtConfig) -> list[tuple[Path_, str]]:
    """Every rule of a `libvirt:` section, as (key path, message)."""
    out = declared_problems(section)
    if isinstance(section.uri, str) and not section.uri.strip():
        out.append((("uri",), "must be a libvirt URI, got an empty string"))
    return out


def import_libvirt() -> Any:
    """The libvirt-python module; ImportError with the package to install otherwise."""
    try:
        return importlib.import_module("libvirt")
    except ImportError as exc:
        raise ImportError(
            f"the libvirt backend needs libvirt-python: {_INSTALL_HINT} ({exc})"
        ) from exc


def instance_id(uuid: str, libvirt_id: int) -> int:
    """`DomainRef.domid` of one domain instance: 31 bits of SHA-256 of "UUID/ID", never 0."""
    digest = hashlib.sha256(f"{uuid.lower()}/{libvirt_id}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFF_FFFF or 1


def _quota_pct(quota_us: int, period_us: int, vcpus: int) -> int:
    """A quota (per vCPU when vcpus > 1) in percent of one CPU; 0 for no limit."""
    if quota_us < 0 or quota_us >= MAX_QUOTA_US or period_us <= 0:
        return 0
    return max(1, (200 * vcpus * quota_us + period_us) // (2 * period_us))


def _pct_quota(cap_pct: int, period_us: int, vcpus: int) -> int:
    """The quota that caps a domain at `cap_pct` (divided over `vcpus`), rounded half up."""
    return max(MIN_QUOTA_US, (2 * cap_pct * period_us + 100 * vcpus) // (200 * vcpus))


# --- calls with a deadline ------------------------------------------------------------------


class _Worker:
    """One daemon thread running calls in order; the caller waits for each up to a deadline."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[tuple[Callable[[], Any], queue.SimpleQueue] | None] = (
            queue.SimpleQueue()
        )
        self._running = threading.Event()  # set while a call runs (an abandoned one stays set)
        self._thread = threading.Thread(target=self._run, name="viresad-libvirt", daemon=True)
        self._thread.start()

    @property
    def blocked(self) -> bool:
        """A call is still running (of an abandoned worker: the one that timed out)."""
        return self._running.is_set()

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            job, reply = item
            try:
                reply.put((True, job()))
            except Exception as exc:  # handed to the caller, raised there
                reply.put((False, exc))
            finally:
                self._running.clear()

    def call(self, fn: Callable[[], T], timeout_s: float) -> T:
        """fn's result or exception; TimeoutError when it has not returned in time."""
        reply: queue.SimpleQueue = queue.SimpleQueue()
        self._running.set()
        self._jobs.put((fn, reply))
        try:
            ok, value = reply.get(timeout=timeout_s)
        except queue.Empty:
            raise TimeoutError(f"no answer within {timeout_s:g} s") from None
        if ok:
            return value
        raise value

    def stop(self) -> None:
        """End the thread once its current call returns (if ever: it is a daemon thread)."""
        self._jobs.put(None)


_event_loops: set[int] = set()  # id() of the libvirt modules whose event loop runs
_event_loop_lock = threading.Lock()


def _start_event_loop(libvirt: Any) -> None:
    """libvirt's default event loop in a daemon thread (keepalive needs one); once a process,
    before the first connection that uses it."""
    with _event_loop_lock:
        if id(libvirt) in _event_loops:
            return
        libvirt.virEventRegisterDefaultImpl()

        def run() -> None:
            while True:
                libvirt.virEventRunDefaultImpl()

        threading.Thread(target=run, name="viresad-libvirt-events", daemon=True).start()
        _event_loops.add(id(libvirt))


def _quiet(libvirt: Any) -> None:
    """No copy of each error on stderr (libvirt's default handler): they are raised, and the
    daemon counts and logs them."""
    with _event_loop_lock:
        libvirt.registerErrorHandler(_ignore_error, None)


def _ignore_error(_ctx: object, _err: object) -> None:
    return None


# --- error mapping --------------------------------------------------------------------------

_KIND_BY_CODE = {
    "VIR_ERR_NO_DOMAIN": "not_found",
    "VIR_ERR_OPERATION_INVALID": "not_found",  # "domain is not running"
    "VIR_ERR_ACCESS_DENIED": "permission",
    "VIR_ERR_OPERATION_DENIED": "permission",
    "VIR_ERR_AUTH_FAILED": "permission",
    "VIR_ERR_AUTH_CANCELLED": "permission",
    "VIR_ERR_AUTH_UNAVAILABLE": "permission",
    "VIR_ERR_NO_SUPPORT": "unsupported",
    "VIR_ERR_OPERATION_UNSUPPORTED": "unsupported",
    "VIR_ERR_ARGUMENT_UNSUPPORTED": "unsupported",
    "VIR_ERR_CONFIG_UNSUPPORTED": "unsupported",
    "VIR_ERR_OPERATION_TIMEOUT": "timeout",
    "VIR_ERR_AGENT_UNRESPONSIVE": "timeout",
}
_WRITES = frozenset({"set_cap", "remove_cap"})


def _kind_of(libvirt: Any, exc: BaseException, operation: str) -> str:
    code = exc.get_error_code() if hasattr(exc, "get_error_code") else None
    for name, kind in _KIND_BY_CODE.items():
        if code is not None and code == getattr(libvirt, name, object()):
            return kind
    return "write" if operation in _WRITES else "read"


def _message(exc: BaseException) -> str:
    text = exc.get_error_message() if hasattr(exc, "get_error_message") else None
    return str(text or exc or type(exc).__name__)


# --- the backend ----------------------------------------------------------------------------


@dataclass
class _Instance:  # mutable bookkeeping of one running domain instance, not a snapshot
    ref: DomainRef
    uuid: str
    libvirt_id: int
    vcpus: int
    cpu_ns: int | None = None
    read_at: float | None = None
    written: tuple[int, int] | None = None  # (quota, cap) of viresad's last set_cap


class LibvirtBackend:
    """The `Backend` protocol over one libvirt connection."""

    name = "libvirt"

    # A poll less than this fraction of sample_period_s after an instance's previous read
    # gives no sample for it (and keeps that read as the baseline).
    MIN_ELAPSED_FRACTION = 0.25

    def __init__(
        self,
        config: LibvirtConfig,
        sample_period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
        libvirt: Any = None,
    ) -> None:
        if isinstance(sample_period_s, bool) or not sample_period_s > 0:
            raise ValueError(f"sample_period_s must be > 0, got {sample_period_s!r}")
        problems = config_problems(config)
        if problems:
            key, message = problems[0]
            raise ValueError(f"libvirt.{'.'.join(key)}: {message}")
        self.config = config
        self.sample_period_s = float(sample_period_s)
        self._lv = libvirt if libvirt is not None else import_libvirt()
        self._clock = clock
        self._lock = threading.RLock()
        self._worker: _Worker | None = None
        self._abandoned: list[_Worker] = []
        self._conn: Any = None
        self._instances: dict[str, _Instance] = {}  # by name: the last poll's instances
        self._errors: collections.deque[BackendError] = collections.deque(maxlen=_MAX_ERRORS)
        self._quota_key, self._period_key = {
            "global": ("global_quota", "global_period"),
            "vcpu": ("vcpu_quota", "vcpu_period"),
        }[config.cap_mode]
        self._started = False
        self._closed = False
        self._host_cpus = HostCpus(self._read_host_cpus)

    # ------------------------------------------------------------------ public API

    def start(self) -> None:
        """Connect and read every active domain's counter once (BackendError if that fails)."""
        with self._lock:
            if self._closed:
                raise RuntimeError("LibvirtBackend is closed")
            if self._started:
                return
            self._refresh("connect")
            self._started = True
            self._host_cpus.poll(self._record)  # never fatal: the count is only reported

    def poll(self) -> Poll:
        with self._lock:
            if not self._started or self._closed:
                return Poll(domains=())
            try:
                now, usage = self._refresh("poll")
            except BackendError as exc:  # keep the instances seen last, without a sample
                self._record(exc)
                return Poll(domains=self._infos(), host_cpus=self._host_cpus.value)
            frames = (Frame(time_s=now, usage_pct=tuple(usage)),) if usage else ()
            host_cpus = self._host_cpus.poll(self._record)
            return Poll(domains=self._infos(), frames=frames, host_cpus=host_cpus)

    def read_caps(self) -> dict[DomainRef, int]:
        """The cap of each domain the last poll saw, within one deadline of timeout_s.

        A domain that is gone (not_found, or restarted: identity) is absent and its error
        recorded; any other failure fails the whole read (BackendError): a partial answer
        would read as domains gone, and the caller would drop their originals."""
        with self._lock:
            caps: dict[DomainRef, int] = {}
            if not self._started or self._closed:
                return caps
            deadline = time.monotonic() + self.config.timeout_s
            for inst in list(self._instances.values()):
                left_s = deadline - time.monotonic()
                if left_s <= 0:
                    raise BackendError(
                        "read_caps",
                        "timeout",
                        f"{len(caps)} of {len(self._instances)} domains read within "
                        f"{self.config.timeout_s:g} s: not answering a partial read",
                    )
                try:
                    params = self._read_sched(inst, left_s)
                except BackendError as exc:
                    if exc.kind not in ("not_found", "identity"):
                        raise
                    self._record(exc)
                    continue
                caps[inst.ref] = self._cap_of(params, inst)
            return caps

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        """Write a cap of `cap_pct` % of one CPU (1 .. 100 * vCPUs of the domain)."""
        self._write_cap(domain, cap_pct, "set_cap")

    def remove_cap(self, domain: DomainRef) -> None:
        """No cap: quota -1 (libvirt's "infinite bandwidth")."""
        self._write_cap(domain, 0, "remove_cap")

    def drain_errors(self) -> list[BackendError]:
        with self._lock:
            out = list(self._errors)
            self._errors.clear()
        return out

    def collectors(self) -> tuple[Collector, ...]:
        return ()

    def close(self) -> None:
        """Close the connection (bounded by timeout_s) and end the worker; safe twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._conn is not None and self._worker is not None:
                conn = self._conn
                with contextlib.suppress(BackendError):  # abandoned like any hung call
                    self._call("close", conn.close)
            self._conn = None
            if self._worker is not None:
                self._worker.stop()
                self._worker = None
            self._instances = {}

    def __enter__(self) -> LibvirtBackend:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ calls

    def _call(self, operation: str, fn: Callable[[], T], timeout_s: float | None = None) -> T:
        """fn on the worker within timeout_s (the config's by default); every failure as a
        BackendError."""
        self._abandoned = [w for w in self._abandoned if w.blocked]
        if self._worker is None:
            if len(self._abandoned) >= MAX_ABANDONED:
                raise BackendError(
                    operation,
                    "timeout",
                    f"{len(self._abandoned)} libvirt calls are still blocked: not calling",
                )
            self._worker = _Worker()
        try:
            return self._worker.call(fn, timeout_s or self.config.timeout_s)
        except TimeoutError as exc:
            # The blocked call cannot be cancelled: leave it its worker and connection.
            self._worker.stop()
            self._abandoned.append(self._worker)
            self._worker = None
            self._conn = None
            raise BackendError(operation, "timeout", f"libvirt call: {exc}") from None
        except BackendError:
            raise
        except Exception as exc:
            if isinstance(exc, self._lv.libvirtError):
                self._drop_dead_connection()
                kind = _kind_of(self._lv, exc, operation)
                raise BackendError(operation, kind, _message(exc)) from None
            kind = "write" if operation in _WRITES else "read"
            raise BackendError(operation, kind, f"{type(exc).__name__}: {exc}") from None

    def _drop_dead_connection(self) -> None:
        """After a libvirt error: forget a connection that libvirt says is closed."""
        conn = self._conn
        if conn is None:
            return
        try:
            alive = self._worker.call(conn.isAlive, self.config.timeout_s) if self._worker else 0
        except Exception:
            alive = 0
        if not alive:
            self._conn = None

    def _connection(self, operation: str) -> Any:
        if self._conn is not None:
            return self._conn
        lv, cfg = self._lv, self.config

        def connect() -> Any:
            _quiet(lv)
            if cfg.keepalive_s > 0:
                _start_event_loop(lv)
            conn = lv.open(cfg.uri)
            if conn is None:  # old bindings return None instead of raising
                raise lv.libvirtError(f"cannot connect to {cfg.uri}")
            if cfg.keepalive_s > 0:
                with contextlib.suppress(lv.libvirtError):  # a safety net, not a must
                    conn.setKeepAlive(cfg.keepalive_s, _KEEPALIVE_COUNT)
            return conn

        try:
            self._conn = self._call(operation, connect)
        except BackendError as exc:
            kind = "spawn" if exc.kind in ("read", "write") else exc.kind
            raise BackendError(operation, kind, f"{cfg.uri}: {exc.message}") from None
        return self._conn

    # ------------------------------------------------------------------ sampling

    def _refresh(self, operation: str) -> tuple[float, list[tuple[DomainRef, float]]]:
        """One stats call: the active instances now, and the usage of those seen before."""
        lv = self._lv
        conn = self._connection(operation)
        stats = lv.VIR_DOMAIN_STATS_CPU_TOTAL | lv.VIR_DOMAIN_STATS_VCPU
        flags = lv.VIR_CONNECT_GET_ALL_DOMAINS_STATS_ACTIVE
        # NOWAIT (libvirt >= 4.5): a domain busy with another job gives fewer stats, at once.
        flags |= getattr(lv, "VIR_CONNECT_GET_ALL_DOMAINS_STATS_NOWAIT", 0)

        def read() -> list[tuple[str, str, int, dict[str, Any]]]:
            return [
                (dom.name(), dom.UUIDString(), dom.ID(), dict(values))
                for dom, values in conn.getAllDomainStats(stats, flags)
            ]

        before = self._clock()
        rows = self._call(operation, read)
        now = (before + self._clock()) / 2  # the counters were read during the call
        seen: dict[str, _Instance] = {}
        usage: list[tuple[DomainRef, float]] = []
        for name, uuid, libvirt_id, values in rows:
            if not isinstance(name, str) or not name or libvirt_id is None or libvirt_id < 0:
                continue
            known = self._instances.get(name)
            if known is None or (known.uuid, known.libvirt_id) != (uuid, libvirt_id):
                ref = DomainRef(name, instance_id(uuid, libvirt_id))
                known = _Instance(ref, uuid, libvirt_id, vcpus=1)
            vcpus = values.get("vcpu.current")
            if isinstance(vcpus, int) and vcpus >= 1:
                known.vcpus = vcpus
            seen[name] = known
            pct = self._sample(known, values.get("cpu.time"), now)
            if pct is not None:
                usage.append((known.ref, pct))
        self._instances = seen
        return now, usage

    def _sample(self, inst: _Instance, cpu_ns: Any, now: float) -> float | None:
        if not isinstance(cpu_ns, int) or isinstance(cpu_ns, bool):
            return None  # NOWAIT skipped it, or a driver without CPU stats
        previous, since = inst.cpu_ns, inst.read_at
        too_soon = (
            since is not None and now - since < self.MIN_ELAPSED_FRACTION * self.sample_period_s
        )
        if previous is not None and too_soon:
            return None  # too short to be a sample: keep the older baseline
        inst.cpu_ns, inst.read_at = cpu_ns, now
        if previous is None or since is None or cpu_ns < previous or now <= since:
            return None
        return 100.0 * (cpu_ns - previous) / (1e9 * (now - since))

    def _read_host_cpus(self) -> int:
        """The node's active CPUs: item 2 of virConnectGetInfo's list (virNodeInfo.cpus)."""
        conn = self._connection("host_info")
        info = self._call("host_info", conn.getInfo)
        cpus = info[2] if isinstance(info, list | tuple) and len(info) > 2 else None
        if not isinstance(cpus, int) or isinstance(cpus, bool) or cpus < 1:
            raise BackendError("host_info", "parse", f"getInfo() gave no CPU count: {info!r}")
        return cpus

    def _infos(self) -> tuple[DomainInfo, ...]:
        return tuple(DomainInfo(i.ref, i.vcpus) for i in self._instances.values())

    def _record(self, error: BackendError) -> None:
        self._errors.append(error)

    # ------------------------------------------------------------------ caps

    def _domain(self, inst: _Instance, operation: str) -> Any:
        """The libvirt domain of `inst`, checked to be that instance (same UUID, same ID)."""
        conn = self._connection(operation)
        dom, libvirt_id = self._call(operation, lambda: _by_uuid(conn, inst.uuid))
        self._check_id(inst, libvirt_id, operation)
        return dom

    @staticmethod
    def _check_id(inst: _Instance, libvirt_id: int | None, operation: str) -> None:
        if libvirt_id != inst.libvirt_id:
            if libvirt_id is None or libvirt_id < 0:
                raise BackendError(
                    operation, "not_found", f"domain {inst.ref.name!r} is no longer running"
                )
            raise BackendError(
                operation,
                "identity",
                f"domain {inst.ref.name!r} was restarted (libvirt id {inst.libvirt_id} -> "
                f"{libvirt_id}) since the last poll: not writing",
            )

    def _read_sched(self, inst: _Instance, timeout_s: float) -> dict[str, Any]:
        """The live scheduler parameters of `inst`: lookup, ID check and read in one call."""
        conn = self._connection("read_caps")
        flags = self._lv.VIR_DOMAIN_AFFECT_LIVE

        def read() -> tuple[int | None, dict[str, Any]]:
            dom, libvirt_id = _by_uuid(conn, inst.uuid)
            if libvirt_id != inst.libvirt_id:
                return libvirt_id, {}
            return libvirt_id, dict(dom.schedulerParametersFlags(flags))

        libvirt_id, params = self._call("read_caps", read, timeout_s)
        self._check_id(inst, libvirt_id, "read_caps")
        return params

    def _cap_of(self, params: dict[str, Any], inst: _Instance) -> int:
        quota, period = params.get(self._quota_key), params.get(self._period_key)
        if not isinstance(quota, int) or not isinstance(period, int):
            raise BackendError(
                "read_caps",
                "unsupported",
                f"domain {inst.ref.name!r} has no {self._quota_key}/{self._period_key} "
                f"(libvirt gives: {', '.join(sorted(params)) or 'nothing'})",
            )
        if inst.written is not None and (quota, period) == (inst.written[0], self.config.period_us):
            # viresad's own write: a cap under the kernel's 1 ms floor (vcpu mode, below n %)
            # is in force a little higher; read back as written, not as a change to undo.
            return inst.written[1]
        return _quota_pct(quota, period, inst.vcpus if self.config.cap_mode == "vcpu" else 1)

    def _write_cap(self, domain: DomainRef, cap_pct: int, operation: str) -> None:
        if isinstance(cap_pct, bool) or not isinstance(cap_pct, int):
            raise ValueError(f"cap must be an int, got {cap_pct!r}")
        if not isinstance(domain, DomainRef):
            raise ValueError(f"not a DomainRef: {domain!r}")
        with self._lock:
            if not self._started or self._closed:
                raise BackendError(operation, "not_found", "the libvirt backend is not started")
            inst = self._instances.get(domain.name)
            if inst is None:
                raise BackendError(
                    operation, "not_found", f"no active domain {domain.name!r} at the last poll"
                )
            if inst.ref != domain:
                raise BackendError(
                    operation,
                    "identity",
                    f"domain {domain.name!r} is instance {inst.ref.domid} since the last poll, "
                    f"not {domain.domid}: not writing",
                )
            if operation == "set_cap" and not 1 <= cap_pct <= 100 * inst.vcpus:
                raise ValueError(f"cap {cap_pct} outside 1..{100 * inst.vcpus} for {domain.name!r}")
            period = self.config.period_us
            vcpus = inst.vcpus if self.config.cap_mode == "vcpu" else 1
            quota = _pct_quota(cap_pct, period, vcpus) if cap_pct else -1
            params = {self._period_key: period, self._quota_key: quota}
            dom = self._domain(inst, operation)
            flags = self._lv.VIR_DOMAIN_AFFECT_LIVE
            inst.written = None  # unknown until the write succeeds
            self._call(operation, lambda: dom.setSchedulerParametersFlags(params, flags))
            inst.written = (quota, cap_pct) if cap_pct else None


def _by_uuid(conn: Any, uuid: str) -> tuple[Any, int | None]:
    dom = conn.lookupByUUIDString(uuid)
    return dom, dom.ID()


# --- registration --------------------------------------------------------------------------


def _parse(chk: Check, raw: Any, path: Path_) -> LibvirtConfig:
    sec = chk.mapping(raw, path, field_names(LibvirtConfig))
    section = LibvirtConfig(**chk.declared(LibvirtConfig, sec, path))
    chk.report(path, config_problems(section))
    return section


def _create(config: Config) -> tuple[LibvirtBackend, Clock]:
    section: LibvirtConfig = config.section("libvirt")
    try:
        libvirt = import_libvirt()
    except ImportError as exc:
        raise ConfigError([f"{config.source}: backend: {exc}"]) from None
    backend = LibvirtBackend(section, sample_period_s=config.sample_period, libvirt=libvirt)
    return backend, RealClock()


def _check(config: Config) -> list[str]:
    """libvirt-python is importable (the connection itself is tried at start)."""
    try:
        import_libvirt()
    except ImportError as exc:
        return [f"{config.source}: backend: {exc}"]
    return []


register(BackendSpec("libvirt", LibvirtConfig, parse=_parse, create=_create, check=_check))
