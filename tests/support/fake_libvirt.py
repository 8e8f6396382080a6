"""A stand-in for libvirt-python: the few calls viresad's libvirt backend makes, on a model host.

`FakeHost` holds its CPU count (`cpus`, what `getInfo` reports) and domains (name, UUID,
libvirt ID, vCPUs, CPU demand in % of one CPU) with libvirt's scheduler parameters for
each; a domain's `cpu.time` grows at min(demand, cap) on the host's clock (time.monotonic
by default, or a test's own), where the cap is what its global_quota (or vcpu_quota times
its vCPUs) allows. `module(host)` is a module object
to put in `sys.modules["libvirt"]`: `open`, `libvirtError`, the constants, the event-loop
functions. Faults: `fail_next(code, message)` makes the next call of the named method
raise; `hang(method)` blocks it until `release()`; `restart_daemon()` closes every
connection (isAlive 0, calls fail with VIR_ERR_SYSTEM_ERROR) as a libvirtd restart does.
Every call is logged in `host.calls` as (method, args).
"""

from __future__ import annotations

import threading
import time
import types
import uuid as uuidlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

# libvirt's values (libvirt-python 9.x)
VIR_DOMAIN_AFFECT_LIVE = 1
VIR_DOMAIN_STATS_CPU_TOTAL = 2
VIR_DOMAIN_STATS_VCPU = 8
VIR_CONNECT_GET_ALL_DOMAINS_STATS_ACTIVE = 1
VIR_CONNECT_GET_ALL_DOMAINS_STATS_NOWAIT = 1 << 29
VIR_ERR_INTERNAL_ERROR = 1
VIR_ERR_NO_SUPPORT = 3
VIR_ERR_NO_CONNECT = 5
VIR_ERR_INVALID_ARG = 8
VIR_ERR_OPERATION_DENIED = 33
VIR_ERR_SYSTEM_ERROR = 38
VIR_ERR_NO_DOMAIN = 42
VIR_ERR_AUTH_FAILED = 45
VIR_ERR_OPERATION_INVALID = 55
VIR_ERR_OPERATION_TIMEOUT = 68
VIR_ERR_ARGUMENT_UNSUPPORTED = 74
VIR_ERR_OPERATION_UNSUPPORTED = 84
VIR_ERR_ACCESS_DENIED = 88
QUOTA_MAX = 17_592_186_044_415  # VIR_CGROUP_CPU_QUOTA_MAX: libvirt's value of cgroup v2's "max"


class libvirtError(Exception):
    def __init__(self, message: str, code: int = VIR_ERR_INTERNAL_ERROR) -> None:
        super().__init__(message)
        self.code = code

    def get_error_code(self) -> int:
        return self.code

    def get_error_message(self) -> str:
        return str(self)


@dataclass
class FakeDomain:
    name: str
    demand_pct: float
    vcpus: int = 1
    uuid: str = field(default_factory=lambda: str(uuidlib.uuid4()))
    libvirt_id: int = -1  # -1: not running
    sched: dict[str, int] = field(
        default_factory=lambda: {
            "cpu_shares": 1024,
            "vcpu_period": 100_000,
            "vcpu_quota": -1,
            "emulator_period": 100_000,
            "emulator_quota": -1,
            "global_period": 100_000,
            "global_quota": -1,
        }
    )
    cpu_ns: float = 0.0
    since_s: float = 0.0

    def rate_pct(self) -> float:
        """CPU use now: the demand within the quotas in force."""
        limit = self.demand_pct
        gq, gp = self.sched.get("global_quota", -1), self.sched.get("global_period", 0)
        if 0 < gq < QUOTA_MAX and gp > 0:
            limit = min(limit, 100.0 * gq / gp)
        vq, vp = self.sched.get("vcpu_quota", -1), self.sched.get("vcpu_period", 0)
        if 0 < vq < QUOTA_MAX and vp > 0:
            limit = min(limit, 100.0 * self.vcpus * vq / vp)
        return min(limit, 100.0 * self.vcpus)


class FakeHost:
    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.domains: dict[str, FakeDomain] = {}  # defined domains, by UUID
        self.next_id = 1
        self.generation = 0  # a libvirtd restart ends the connections of older generations
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.failures: dict[str, list[libvirtError]] = {}
        self.hung: set[str] = set()
        self.unhang = threading.Event()
        self.lock = threading.RLock()
        self.has_global = True  # False: an old libvirt without global_quota
        self.cpus = 4  # the node's active CPUs, as getInfo reports them

    # ---------------------------------------------------------------- the host's side

    def define(self, name: str, demand_pct: float, vcpus: int = 1) -> FakeDomain:
        with self.lock:
            dom = FakeDomain(name, demand_pct, vcpus)
            self.domains[dom.uuid] = dom
            return dom

    def start(self, name: str) -> FakeDomain:
        """Start the defined domain `name`: a new ID, counters from 0, no quota."""
        with self.lock:
            dom = self._named(name)
            dom.libvirt_id, self.next_id = self.next_id, self.next_id + 1
            dom.cpu_ns, dom.since_s = 0.0, self.clock()
            dom.sched.update(vcpu_quota=-1, emulator_quota=-1, global_quota=-1)
            return dom

    def run(self, name: str, demand_pct: float, vcpus: int = 1) -> FakeDomain:
        self.define(name, demand_pct, vcpus)
        return self.start(name)

    def stop(self, name: str) -> None:
        with self.lock:
            self._named(name).libvirt_id = -1

    def undefine(self, name: str) -> None:
        with self.lock:
            del self.domains[self._named(name).uuid]

    def set_demand(self, name: str, demand_pct: float) -> None:
        with self.lock:
            dom = self._named(name)
            self._integrate(dom)
            dom.demand_pct = demand_pct

    def fail_next(self, method: str, code: int, message: str = "injected") -> None:
        self.failures.setdefault(method, []).append(libvirtError(message, code))

    def hang(self, method: str) -> None:
        self.unhang.clear()
        self.hung.add(method)

    def release(self) -> None:
        self.hung.clear()
        self.unhang.set()

    def restart_daemon(self) -> None:
        with self.lock:
            self.generation += 1

    def _named(self, name: str) -> FakeDomain:
        for dom in self.domains.values():
            if dom.name == name:
                return dom
        raise KeyError(name)

    def _integrate(self, dom: FakeDomain) -> None:
        now = self.clock()
        if dom.libvirt_id > 0:
            dom.cpu_ns += dom.rate_pct() / 100.0 * (now - dom.since_s) * 1e9
        dom.since_s = now

    def _enter(self, method: str, conn: FakeConnection, *args: Any) -> None:
        self.calls.append((method, args))
        if method in self.hung:
            self.unhang.wait(60)
        if conn.generation != self.generation or conn.closed:
            raise libvirtError("Cannot write data: Broken pipe", VIR_ERR_SYSTEM_ERROR)
        queued = self.failures.get(method)
        if queued:
            raise queued.pop(0)


class FakeConnection:
    def __init__(self, host: FakeHost, uri: str) -> None:
        self.host = host
        self.uri = uri
        self.generation = host.generation
        self.closed = False
        self.keepalive: tuple[int, int] | None = None

    def getAllDomainStats(self, stats: int, flags: int) -> list[tuple[FakeDomainRef, dict]]:
        host = self.host
        host._enter("getAllDomainStats", self, stats, flags)
        with host.lock:
            out = []
            for dom in host.domains.values():
                if flags & VIR_CONNECT_GET_ALL_DOMAINS_STATS_ACTIVE and dom.libvirt_id < 0:
                    continue
                host._integrate(dom)
                values: dict[str, Any] = {}
                if stats & VIR_DOMAIN_STATS_CPU_TOTAL:
                    values["cpu.time"] = int(dom.cpu_ns)
                if stats & VIR_DOMAIN_STATS_VCPU:
                    values["vcpu.current"] = dom.vcpus
                    values["vcpu.maximum"] = dom.vcpus
                out.append((FakeDomainRef(self, dom.uuid, dom.name, dom.libvirt_id), values))
            return out

    def getInfo(self) -> list[Any]:
        """virNodeInfo as libvirt-python gives it: model, memory (MiB), active CPUs, MHz,
        NUMA nodes, sockets per node, cores per socket, threads per core."""
        host = self.host
        host._enter("getInfo", self)
        with host.lock:
            return ["x86_64", 16384, host.cpus, 2400, 1, 1, host.cpus, 1]

    def lookupByUUIDString(self, uuid: str) -> FakeDomainRef:
        host = self.host
        host._enter("lookupByUUIDString", self, uuid)
        with host.lock:
            dom = host.domains.get(uuid)
            if dom is None:
                raise libvirtError(
                    f"Domain not found: no domain with UUID {uuid}", VIR_ERR_NO_DOMAIN
                )
            return FakeDomainRef(self, uuid, dom.name, dom.libvirt_id)

    def setKeepAlive(self, interval: int, count: int) -> int:
        self.keepalive = (interval, count)
        return 0

    def isAlive(self) -> int:
        return int(not self.closed and self.generation == self.host.generation)

    def close(self) -> int:
        self.host.calls.append(("close", ()))
        self.closed = True
        return 0


class FakeDomainRef:
    """A virDomain: name, UUID and ID are the client's copies (no call to the daemon)."""

    def __init__(self, conn: FakeConnection, uuid: str, name: str, libvirt_id: int) -> None:
        self._conn, self._uuid, self._name, self._id = conn, uuid, name, libvirt_id

    def name(self) -> str:
        return self._name

    def UUIDString(self) -> str:
        return self._uuid

    def ID(self) -> int:
        return self._id

    def _live(self, method: str, *args: Any) -> FakeDomain:
        host = self._conn.host
        host._enter(method, self._conn, *args)
        dom = host.domains.get(self._uuid)
        if dom is None:
            raise libvirtError("Domain not found", VIR_ERR_NO_DOMAIN)
        if dom.libvirt_id < 0:
            message = "Requested operation is not valid: domain is not running"
            raise libvirtError(message, VIR_ERR_OPERATION_INVALID)
        return dom

    def schedulerParametersFlags(self, flags: int) -> dict[str, int]:
        with self._conn.host.lock:
            dom = self._live("schedulerParametersFlags", flags)
            params = dict(dom.sched)
            if not self._conn.host.has_global:
                params = {k: v for k, v in params.items() if not k.startswith("global_")}
            return params

    def setSchedulerParametersFlags(self, params: dict[str, int], flags: int) -> int:
        host = self._conn.host
        with host.lock:
            dom = self._live("setSchedulerParametersFlags", dict(params), flags)
            for key, value in params.items():
                if key not in dom.sched or (key.startswith("global_") and not host.has_global):
                    raise libvirtError(f"Invalid parameter '{key}'", VIR_ERR_INVALID_ARG)
                if key.endswith("_quota") and 0 < value < 1000:
                    raise libvirtError(f"value of '{key}' is out of range", VIR_ERR_INVALID_ARG)
            host._integrate(dom)
            for key, value in params.items():
                if key.endswith("_quota") and value == 0:
                    continue  # libvirt: 0 is "no value", nothing changes
                dom.sched[key] = -1 if key.endswith("_quota") and value < 0 else value
            return 0


def module(host: FakeHost) -> types.ModuleType:
    """A `libvirt` module whose connections are to `host`."""
    mod = types.ModuleType("libvirt")
    for name, value in globals().items():
        if name.startswith("VIR_"):
            setattr(mod, name, value)
    mod.libvirtError = libvirtError
    mod.host = host
    opened: list[FakeConnection] = []
    mod.connections = opened
    stop = threading.Event()

    def open_(uri: str) -> FakeConnection:
        host.calls.append(("open", (uri,)))
        queued = host.failures.get("open")
        if queued:
            raise queued.pop(0)
        if "open" in host.hung:
            host.unhang.wait(60)
        conn = FakeConnection(host, uri)
        opened.append(conn)
        return conn

    mod.open = open_
    mod.registerErrorHandler = lambda f, ctx: host.calls.append(("registerErrorHandler", (f,)))
    mod.virEventRegisterDefaultImpl = lambda: 0
    mod.virEventRunDefaultImpl = lambda: stop.wait(1.0) and 0
    return mod
