"""An in-process simulated Xen host behind the Backend protocol (`backend: fake`).

It is the default on a machine without Xen, Xen's stand-in in tests, and the plant of
closed-loop experiments, so everything is deterministic given `FakeConfig.seed` and the
clock: virtual time starts at `clock.now()` when `start()` is called and advances in whole
`sample_period_s` steps when the backend is polled (or touched: a cap write or a lifecycle
change first simulates up to the clock, so it takes effect from that moment on).

Domains. Domain-0 (domid 0) has a constant usage of `DOM0_USAGE_PCT` and no cap. Each
`FakeConfig.domains` entry becomes a guest with domids 1, 2, ... in order; created (or
rebooted) domains get the next domid, never reused. Like xentop, the first period after
`start()` gives no sample for anyone and the first period of a new or rebooted domain
gives none for it (it is simulated, just not reported). The domains never contend for
CPU: the simulated host has one pCPU per vCPU of Domain-0 and of the configured guests
(`host_cpus`, in every Poll; a domain added later does not change it).

Demand, percent of one pCPU, from `DemandConfig.model`, evaluated at the middle of each
sample period, model time t = seconds since `start()` (the same for all domains, so a
created or rebooted domain joins the running schedule):

* `constant`: `pct`; `step`: `pct` before `at_s`, `step_pct` from then on;
  `sine`: `pct + amplitude_pct * sin(2 pi t / period_s)`.
* `trace`: the rows of `trace_domain` (or the file's first domain) of a `read_trace` CSV;
  each row's usage holds until the next row's time, the last row for the median row
  spacing; then the trace wraps around. The trace's first row is at model time 0.
* `wl1`, `wl2` (the workloads of viresad/workloads.py, by name): the workload's client
  schedule with this domain's counts: `clients`, plus `step_clients` during the step
  windows (the paper's: samples 10-25 and 30-45 of 5 s, t mod 250 s in [50, 125) or
  [150, 225)); demand = clients * `pct_per_client` * the workload's `request_rate_factor`
  (7 s / its mean think time: a WL2 client, 3.95 s, issues 1.77x the requests of a WL1
  one; `pct_per_client` is a WL1 client's). The aggregate of hundreds of clients is smooth:
  the schedule plus the additive noise below.
  The closed-loop host of `viresad experiment` is viresad.lab.plant, not this model.

Then Gaussian noise of std `noise_pct` is added per sample, and demand is clipped to
[0, 100 * vcpus]. Randomness is counter-based: the normals of domain D for samples
[256 b, 256 (b + 1)) come from a Generator seeded with (seed, hash of D's name, b). A
domain's demand therefore depends only on the seed, its name and its config: adding a
domain does not change another's, a reboot keeps the workload, and `true_demand_pct` can
look at any window (past or future) without disturbing the simulation.

Caps and backlog. The effective limit is the cap x `pinned_ratio` (1.0 unless set: a real
host's pinned guest may read 0.7-0.9 of its cap), or 100 * vcpus when uncapped (a cap
written in the middle of a period counts for the rest of that period, time-weighted).
served = min(demand + backlog, limit); the unserved part is carried as backlog and served
later, when the limit allows. The backlog is bounded at `BACKLOG_BOUND_S` = 60 s worth of
the domain's nominal mean demand (`DomainStats.backlog_bound_pct_s`; constant: pct, step:
the larger level, sine: pct, trace: its time-weighted mean, wl1/wl2: the schedule's time
average, at least 1 %): older requests time out and their work is dropped (counted in
`DomainStats.dropped_pct_s`). So demand = served + backlog + dropped, always.

Response time: the authors' own simulation plant (docs/paper-notes.md, "Their simulation
plant"), with the backlog counted as offered load: g = (demand + backlog) / limit, and
mRT = exp(gamma (g - f)) if g < 0.8 else 1 + gamma (g - f), f = 0.8, gamma = 10 s
(continuous at g = 0.8, where mRT = 1 s; the paper's SLO is mRT < 0.5 s, i.e. g < 0.73).

Configuration: `FakeConfig` is the `fake:` section, registered as backend "fake" at the end
of this module; `config_problems` holds its rules, for the YAML and for a FakeConfig built
in code alike.

Cost: state lives in numpy arrays over domains; a poll costs a few dozen vector
operations per elapsed sample period plus building the frames.
"""

from __future__ import annotations

import gc
import hashlib
import math
import numbers
import os
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from prometheus_client.registry import Collector

from viresad.backends import BackendSpec, register
from viresad.backends.base import BackendError, DomainInfo, DomainRef, Frame, Poll
from viresad.clock import Clock, RealClock, ScaledClock
from viresad.config import Check, Config, Path_, declared_problems, field_names
from viresad.declare import setting
from viresad.params import MAX_ALLOCATION_PCT
from viresad.trace import Trace, read_trace
from viresad.workloads import WL1, WORKLOADS

__all__ = [
    "BACKLOG_BOUND_S",
    "DEMAND_MODELS",
    "DOM0_REF",
    "DOM0_USAGE_PCT",
    "FAULT_OPERATIONS",
    "RT_F",
    "RT_GAMMA",
    "DemandConfig",
    "DomainStats",
    "FakeBackend",
    "FakeConfig",
    "FakeDomainConfig",
    "response_time_s",
]

DOM0_NAME = "Domain-0"
DOM0_REF = DomainRef(DOM0_NAME, 0)
DOM0_VCPUS = 1
DOM0_USAGE_PCT = 2.0  # Domain-0's own constant usage (xenstored, backends), % of one pCPU

RT_F = 0.8  # the plant's knee, utilisation
RT_GAMMA = 10.0  # seconds

BACKLOG_BOUND_S = 60.0  # requests older than this time out
MIN_MEAN_PCT = 1.0  # floor of the nominal mean demand used for the backlog bound

NOISE_BLOCK = 256  # samples per counter-based random block
FAULT_OPERATIONS = ("poll", "read_caps", "set_cap", "remove_cap")
_EPS = 1e-9  # tolerance, in periods, when counting completed periods of a float clock
# The per-domain arrays of FakeBackend, one row per domain in domid order.
_STATE_ARRAYS = (
    "_vcpus",
    "_cap",
    "_backlog",
    "_first_valid",
    "_lim_dirty",
    "_lim_acc",
    "_lim_since",
    "_demand_sum",
    "_served_sum",
    "_dropped_sum",
)

# --- the `fake:` section -------------------------------------------------------------------

DEMAND_MODELS = ("constant", "step", "sine", "trace", *WORKLOADS)
# The keys each demand model reads (others are refused in the YAML).
DEMAND_KEYS = {
    "constant": ("pct",),
    "step": ("pct", "step_pct", "at_s"),
    "sine": ("pct", "amplitude_pct", "period_s"),
    "trace": ("path", "trace_domain"),
    **{name: ("clients", "step_clients", "pct_per_client") for name in WORKLOADS},
}
_PCT = "% of one pCPU"
_YEAR_S = 365 * 86400.0  # longest step time or sine period
_MAX_CLIENTS = 10_000_000
_MAX_VCPUS = 4096  # as params.MAX_ALLOCATION_PCT


@dataclass(frozen=True)
class DemandConfig:
    """A simulated domain's CPU demand (the models: see the module docstring)."""

    model: str = setting("constant", "Demand model.", choices=DEMAND_MODELS, restart=True)
    pct: float = setting(
        30.0,
        "constant: the level; step: the level before at_s; sine: the mean.",
        unit=_PCT,
        minimum=0,
        maximum=MAX_ALLOCATION_PCT,
        restart=True,
    )
    step_pct: float = setting(
        60.0,
        "step: the level from at_s on.",
        unit=_PCT,
        minimum=0,
        maximum=MAX_ALLOCATION_PCT,
        restart=True,
    )
    at_s: float = setting(
        60.0, "step: when the level changes.", unit="s", minimum=0, maximum=_YEAR_S, restart=True
    )
    amplitude_pct: float = setting(
        20.0,
        "sine: the amplitude.",
        unit=_PCT,
        minimum=0,
        maximum=MAX_ALLOCATION_PCT,
        restart=True,
    )
    period_s: float = setting(
        120.0,
        "sine: the period.",
        unit="s",
        minimum=0,
        min_open=True,
        maximum=_YEAR_S,
        restart=True,
    )
    path: str = setting("", "trace: absolute path of a replay-format CSV trace.", restart=True)
    trace_domain: str = setting(
        "", 'trace: which domain of the file ("" = the first).', restart=True
    )
    clients: int = setting(
        WL1.base_clients,
        "wl1/wl2: the base client count.",
        minimum=0,
        maximum=_MAX_CLIENTS,
        restart=True,
    )
    step_clients: int = setting(
        WL1.step_clients,
        "wl1/wl2: clients added during the steps.",
        minimum=0,
        maximum=_MAX_CLIENTS,
        restart=True,
    )
    pct_per_client: float = setting(
        0.05,
        "wl1/wl2: CPU demand of one WL1 client (WL2's ask 7 s / 3.95 s times as much).",
        unit=_PCT,
        minimum=0,
        maximum=100,
        restart=True,
    )


@dataclass(frozen=True)
class FakeDomainConfig:
    """One simulated guest (an entry of `fake.domains`, keyed by its name); like every key
    of the section, each of its keys needs a restart."""

    name: str = setting(help="The domain's name (its key under fake.domains).", restart=True)
    vcpus: int = setting(
        1, "vCPUs: the cap limit is 100 x vcpus.", minimum=1, maximum=_MAX_VCPUS, restart=True
    )
    # A frozen dataclass: the factory makes an immutable default (ruff cannot tell).
    demand: DemandConfig = setting(help="Its CPU demand.", factory=DemandConfig, restart=True)
    noise_pct: float = setting(
        2.0,
        "Std-dev of the Gaussian noise added to each sample's demand.",
        unit=_PCT,
        minimum=0,
        maximum=MAX_ALLOCATION_PCT,
        restart=True,
    )
    cap_pct: int = setting(
        0,
        "Cap found at start, at most 100 x vcpus (0 = uncapped).",
        unit=_PCT,
        minimum=0,
        restart=True,
    )
    service_time_s: float = setting(
        0.04,
        "rt_model queue: one request's time on an idle domain.",
        unit="s",
        minimum=0,
        min_open=True,
        maximum=3600,
        restart=True,
    )
    # A real host's pinned guest reads below its cap (Xen under load: 0.7-0.9 of it).
    pinned_ratio: float = setting(
        1.0,
        "A capped domain at its limit serves, and reads, this share of its cap.",
        minimum=0,
        min_open=True,
        maximum=1.0,
        restart=True,
    )


@dataclass(frozen=True)
class FakeConfig:
    """`backend: fake`, the simulated host; every key needs a restart."""

    # Each virtual sample period is simulated: a speedup beyond this would spend the real
    # second on simulation instead of control.
    speedup: float = setting(
        1.0,
        "Virtual seconds per real second.",
        minimum=0,
        min_open=True,
        maximum=1000,
        restart=True,
    )
    seed: int = setting(
        1, "Seed of the simulation's random numbers.", minimum=0, maximum=2**63 - 1, restart=True
    )
    rt_model: str = setting(
        "queue",
        "Response-time model: queue (processor sharing) or plant (the authors' simulation).",
        choices=("queue", "plant"),
        restart=True,
    )
    domains: tuple[FakeDomainConfig, ...] = setting(
        (FakeDomainConfig("web", demand=DemandConfig(model="wl1")),),
        "The simulated guests, by name (at least one).",
        restart=True,
    )


@dataclass(frozen=True)
class DomainStats:
    """Accounting of one domain instance since it was created (work in %·s)."""

    ref: DomainRef
    vcpus: int
    cap_pct: int  # 0 = uncapped
    limit_pct: float  # cap, or 100 * vcpus
    demand_pct_s: float  # total demand of the completed periods
    served_pct_s: float
    backlog_pct_s: float  # carried into the period in progress
    dropped_pct_s: float  # timed out (backlog above the bound)
    backlog_bound_pct_s: float


@dataclass
class _Fault:  # mutable bookkeeping, not a snapshot
    kind: str
    remaining: int
    every: int
    calls: int = 0


def response_time_s(offered_pct: np.ndarray, limit_pct: np.ndarray) -> np.ndarray:
    """The authors' plant: mean response time for offered load (demand + backlog)."""
    g = np.asarray(offered_pct, dtype=float) / limit_pct
    low = np.exp(RT_GAMMA * (np.minimum(g, RT_F) - RT_F))
    return np.where(g < RT_F, low, 1.0 + RT_GAMMA * (g - RT_F))


QUEUE_RHO_MAX = 0.98  # the queueing term saturates here; beyond it the backlog term grows


def queue_response_time_s(
    demand_pct: np.ndarray, backlog_pct: np.ndarray, limit_pct: np.ndarray, service_s: np.ndarray
) -> np.ndarray:
    """A processor-sharing queue per tier: RT = S / (1 - rho) + backlog / limit.

    rho = demand / limit is the utilisation the arrivals ask for, S the service time of one
    request on an idle tier, and the second term the time to work off requests left over
    from earlier periods (the cap was too low). With S = 0.04 s: 0.2 s at rho = 0.8, the
    paper's operating point (c = 0.8), and 0.5 s near rho = 0.92.
    """
    rho = np.minimum(np.asarray(demand_pct, dtype=float) / limit_pct, QUEUE_RHO_MAX)
    return service_s / (1.0 - rho) + np.asarray(backlog_pct, dtype=float) / limit_pct


def _name_key(name: str) -> int:
    digest = hashlib.blake2b(name.encode("utf-8", "surrogateescape"), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def _noise_block(seed_words: tuple[int, int], key: int, block: int) -> np.ndarray:
    """Standard normals (NOISE_BLOCK,) of one domain's additive noise."""
    rng = np.random.default_rng([*seed_words, key, block])
    return rng.standard_normal(NOISE_BLOCK)


def _trace_rows(trace: Trace, domain: str) -> tuple[np.ndarray, np.ndarray]:
    names = trace.domains()
    wanted = domain or names[0]
    rows = [i for i, d in enumerate(trace.domain) if d == wanted]
    if not rows:
        raise ValueError(
            f"{trace.path}: no rows for domain {wanted!r} (domains: {', '.join(names[:10])})"
        )
    idx = np.asarray(rows, dtype=np.intp)
    return trace.time_s[idx].astype(float), trace.usage_pct[idx].astype(float)


class _DemandTable:
    """Vectorised demand of a fixed list of domains at sample indices [k0, k1)."""

    def __init__(
        self,
        specs: Sequence[FakeDomainConfig],
        *,
        seed_words: tuple[int, int],
        sample_period_s: float,
        load_trace: Callable[[str], Trace],
        noise_cache: dict[int, tuple[int, np.ndarray]],
    ) -> None:
        n = len(specs)
        self.n = n
        self._sp = sample_period_s
        self._seed_words = seed_words
        self._keys = [_name_key(s.name) for s in specs]
        self._cache = noise_cache
        self._zblock = -1
        self._z = np.zeros((n, NOISE_BLOCK))
        self._noisy = [s.noise_pct > 0 for s in specs]
        self.noise_pct = np.array([s.noise_pct for s in specs], dtype=float)
        self.max_pct = np.array([100.0 * s.vcpus for s in specs], dtype=float)
        self.mean_pct = np.zeros(n)
        by_model: dict[str, list[int]] = {}
        for i, s in enumerate(specs):
            by_model.setdefault(s.demand.model, []).append(i)
        self._groups: list[tuple[str, np.ndarray, dict[str, np.ndarray]]] = []
        for model, rows in by_model.items():
            idx = np.asarray(rows, dtype=np.intp)
            dem = [specs[i].demand for i in rows]

            def col(field: str, dem: list = dem) -> np.ndarray:
                return np.array([float(getattr(d, field)) for d in dem])

            p: dict[str, np.ndarray] = {}
            if model == "constant":
                p["pct"] = col("pct")
                mean = p["pct"]
            elif model == "step":
                p.update(pct=col("pct"), step_pct=col("step_pct"), at_s=col("at_s"))
                mean = np.maximum(p["pct"], p["step_pct"])
            elif model == "sine":
                p.update(pct=col("pct"), amp=col("amplitude_pct"), period=col("period_s"))
                mean = p["pct"]
            elif model in WORKLOADS:
                wl = WORKLOADS[model]
                # demand per client: a WL1 client's, times the workload's request rate
                ppc = col("pct_per_client") * wl.request_rate_factor
                p.update(base=col("clients"), step=col("step_clients"), ppc=ppc)
                mean = (p["base"] + wl.step_fraction * p["step"]) * p["ppc"]
            else:  # trace
                p, mean = self._trace_params(dem, load_trace)
            self.mean_pct[idx] = mean
            self._groups.append((model, idx, p))
        self.mean_pct = np.clip(self.mean_pct, MIN_MEAN_PCT, np.maximum(self.max_pct, 1.0))

    @staticmethod
    def _trace_params(
        dem: list, load_trace: Callable[[str], Trace]
    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        # All traces of the group in one flat array: domain j's rows sit at keys
        # offset_j + (time - first time), in [offset_j, offset_j + duration_j).
        keys, usage, offsets, durations, means = [], [], [], [], []
        offset = 0.0
        for d in dem:
            times, u = _trace_rows(load_trace(d.path), d.trace_domain)
            rel = times - times[0]
            hold = float(np.median(np.diff(times))) if len(times) > 1 else 1.0
            duration = float(rel[-1] + hold)
            keys.append(offset + rel)
            usage.append(u)
            offsets.append(offset)
            durations.append(duration)
            means.append(float(np.sum(u * np.diff(np.append(rel, duration))) / duration))
            offset += duration + 1.0
        p = {
            "keys": np.concatenate(keys),
            "usage": np.concatenate(usage),
            "offset": np.asarray(offsets),
            "duration": np.asarray(durations),
        }
        return p, np.asarray(means)

    def _block(self, block: int) -> np.ndarray:
        if block != self._zblock:
            for i, key in enumerate(self._keys):
                if not self._noisy[i]:
                    continue
                hit = self._cache.get(key)
                if hit is None or hit[0] != block:
                    hit = (block, _noise_block(self._seed_words, key, block))
                    self._cache[key] = hit
                self._z[i] = hit[1]
            self._zblock = block
        return self._z

    def normals(self, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, n) standard normals of samples [k0, k1)."""
        parts = []
        k = k0
        while k < k1:
            b = k // NOISE_BLOCK
            end = min(k1, (b + 1) * NOISE_BLOCK)
            parts.append(self._block(b)[:, k - b * NOISE_BLOCK : end - b * NOISE_BLOCK])
            k = end
        z = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
        return z.T

    def demand(self, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, n) demand, % of one pCPU, of samples [k0, k1) (k0 >= 0)."""
        m = k1 - k0
        out = np.empty((m, self.n))
        if self.n == 0 or m <= 0:
            return out
        t = (np.arange(k0, k1, dtype=float) + 0.5) * self._sp
        tt = t[:, None]
        z = self.normals(k0, k1)
        for model, idx, p in self._groups:
            if model == "constant":
                out[:, idx] = p["pct"]
            elif model == "step":
                out[:, idx] = np.where(tt < p["at_s"], p["pct"], p["step_pct"])
            elif model == "sine":
                out[:, idx] = p["pct"] + p["amp"] * np.sin(2.0 * math.pi * tt / p["period"])
            elif model in WORKLOADS:
                wl = WORKLOADS[model]
                out[:, idx] = wl.clients(tt, p["base"], p["step"]) * p["ppc"]
            else:
                q = p["offset"] + np.mod(tt, p["duration"])
                row = np.searchsorted(p["keys"], q, side="right") - 1
                out[:, idx] = p["usage"][row]
        out += self.noise_pct * z
        np.clip(out, 0.0, self.max_pct, out=out)
        return out


def _demand_problems(demand: DemandConfig) -> list[tuple[Path_, str]]:
    out = declared_problems(demand)
    if demand.model == "trace":
        if not demand.path:
            out.append((("path",), "a trace demand needs the path of a CSV trace"))
        elif not os.path.isabs(demand.path):
            out.append((("path",), f"must be an absolute path, got {demand.path!r}"))
    return out


def domain_problems(spec: FakeDomainConfig) -> list[tuple[Path_, str]]:
    """Every rule of one simulated domain as (key path, message), `()` the domain itself:
    the YAML parser reports them with their positions, the backend raises the first."""
    if not isinstance(spec, FakeDomainConfig):
        return [((), f"not a FakeDomainConfig: {spec!r}")]
    out: list[tuple[Path_, str]] = []
    if spec.name == "":
        out.append(((), "a domain name must not be empty"))
    elif spec.name == DOM0_NAME:
        out.append(((), f"{DOM0_NAME!r} is reserved for the simulated host's own domain"))
    declared = declared_problems(spec)
    out += declared
    typed = not {key for key, _ in declared} & {("vcpus",), ("cap_pct",)}
    if typed and spec.cap_pct > 100 * spec.vcpus:
        out.append((("cap_pct",), "must be in [0, 100 x vcpus]"))
    out += [(("demand", *key), message) for key, message in _demand_problems(spec.demand)]
    return out


def config_problems(config: FakeConfig) -> list[tuple[Path_, str]]:
    """Every rule of a `fake:` section, as (key path, message)."""
    out = declared_problems(config)
    seen: set[str] = set()
    for spec in config.domains:
        name = str(getattr(spec, "name", spec))
        if name in seen:
            out.append((("domains", name), "is listed twice"))
        seen.add(name)
        out += [(("domains", name, *key), message) for key, message in domain_problems(spec)]
    return out


def _raise_first(problems: list[tuple[Path_, str]], where: Path_) -> None:
    if problems:
        key, message = problems[0]
        raise ValueError(f"{'.'.join((*where, *key))}: {message}")


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


class FakeBackend:
    """A simulated Xen host; see the module docstring for the model.

    Besides the Backend protocol: `add_domain`, `remove_domain`, `reboot_domain`,
    `inject_fault`/`clear_faults`, `true_demand_pct`, `domain_stats`, `domain_ref`, and
    `cap_writes` (the last `CAP_WRITES_KEPT` successful cap writes as (virtual time, domain,
    cap); 0 = removed).
    """

    name = "fake"
    # Frames kept for the next poll (a virtual day at 1 s); older ones are dropped and
    # counted in `frames_dropped`.
    MAX_QUEUED_FRAMES = 86_400
    CAP_WRITES_KEPT = 100_000

    def __init__(self, config: FakeConfig, clock: Clock, sample_period_s: float = 1.0) -> None:
        sp = float(sample_period_s)
        if not (sp > 0 and math.isfinite(sp)):
            raise ValueError(f"sample_period_s must be > 0, got {sample_period_s!r}")
        _raise_first(config_problems(config), ("fake",))
        self.config = config
        self.clock = clock
        self.sample_period_s = sp
        # Bounded: the demo may run for weeks; tests look at the recent writes only.
        self.cap_writes: deque[tuple[float, DomainRef, int]] = deque(maxlen=self.CAP_WRITES_KEPT)
        self.frames_dropped = 0
        self._lock = threading.RLock()
        seed = int(config.seed)
        self._seed_words = (abs(seed), int(seed < 0))
        self._started = False
        self._closed = False
        self._t0 = 0.0  # virtual time of start()
        self._k = 0  # completed periods; period k is [t0 + k sp, t0 + (k + 1) sp)
        self._next_domid = 1
        self._traces: dict[str, Trace] = {}
        self._noise_cache: dict[int, tuple[int, np.ndarray]] = {}
        self._oracles: dict[FakeDomainConfig, _DemandTable] = {}
        self._faults: dict[str, _Fault] = {}
        self._pending: deque[Frame] = deque(maxlen=self.MAX_QUEUED_FRAMES)
        # per-domain state, in domid order
        self._specs: list[FakeDomainConfig] = []
        self._refs: list[DomainRef] = []
        self._index: dict[str, int] = {}  # name -> row
        self._by_domid: dict[int, int] = {}  # domid -> row
        self._vcpus = np.zeros(0, dtype=np.int64)
        self._cap = np.zeros(0, dtype=np.int64)
        self._backlog = np.zeros(0)  # % over one period (= %·s / sp)
        self._first_valid = np.zeros(0, dtype=np.int64)  # first reported period
        self._lim_dirty = np.zeros(0, dtype=bool)  # limit changed in the period in progress
        self._lim_acc = np.zeros(0)  # integral of the old limits over that period, %·s
        self._lim_since = np.zeros(0)  # time of the last change
        self._demand_sum = np.zeros(0)
        self._served_sum = np.zeros(0)
        self._dropped_sum = np.zeros(0)
        self._infos: tuple[DomainInfo, ...] = ()
        # Domains never contend for CPU here: the host has one pCPU per configured vCPU.
        self.host_cpus = float(DOM0_VCPUS + sum(spec.vcpus for spec in config.domains))
        for spec in config.domains:
            self._append(spec, spec.cap_pct)
        self._rebuild()

    # ------------------------------------------------------------------ Backend protocol

    def start(self) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("FakeBackend is closed")
            if self._started:
                return
            self._t0 = float(self.clock.now())
            self._k = 0
            self._first_valid[:] = 1
            self._lim_dirty[:] = False
            self._started = True

    def poll(self) -> Poll:
        with self._lock:
            if not self._started or self._closed:
                return Poll(domains=self._infos, host_cpus=self.host_cpus)
            self._advance()
            frames = tuple(self._pending)
            self._pending.clear()
            self._maybe_fail("poll")  # the frames of a failed poll are lost
            return Poll(domains=self._infos, frames=frames, host_cpus=self.host_cpus)

    def read_caps(self) -> dict[DomainRef, int]:
        with self._lock:
            self._maybe_fail("read_caps")
            caps = {DOM0_REF: 0}
            caps.update(zip(self._refs, self._cap.tolist(), strict=True))
            return caps

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        if not _is_int(cap_pct):
            raise ValueError(f"cap must be an int, got {cap_pct!r}")
        with self._lock:
            i = self._lookup(domain, "set_cap")
            limit = 100 * int(self._vcpus[i])
            if not 1 <= cap_pct <= limit:
                raise ValueError(f"cap {cap_pct} outside 1..{limit} for {domain.name!r}")
            self._maybe_fail("set_cap")
            self._write_cap(i, int(cap_pct))

    def collectors(self) -> tuple[Collector, ...]:
        """No series of its own."""
        return ()

    def drain_errors(self) -> list[BackendError]:
        """The simulation handles no errors of its own; injected faults are raised."""
        return []

    def remove_cap(self, domain: DomainRef) -> None:
        with self._lock:
            i = self._lookup(domain, "remove_cap")
            self._maybe_fail("remove_cap")
            self._write_cap(i, 0)

    def close(self) -> None:
        with self._lock:
            self._closed = True

    # ------------------------------------------------------------------ test/experiment API

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def simulated_until_s(self) -> float:
        """Virtual time up to which periods have been simulated."""
        return self._t0 + self._k * self.sample_period_s

    def domain_ref(self, name: str) -> DomainRef:
        with self._lock:
            return self._refs[self._require(name)]

    def add_domain(self, spec: FakeDomainConfig) -> DomainRef:
        """Create a domain now (next domid); its first period is not reported."""
        _raise_first(domain_problems(spec), ("fake", "domains", str(getattr(spec, "name", spec))))
        with self._lock:
            if spec.name in self._index:
                raise ValueError(f"domain {spec.name!r} already exists")
            self._advance()
            ref = self._append(spec, spec.cap_pct)
            self._rebuild()
            return ref

    def remove_domain(self, name: str) -> None:
        with self._lock:
            i = self._require(name)
            self._advance()
            self._delete(i)
            self._rebuild()

    def reboot_domain(self, name: str) -> DomainRef:
        """Same name and workload, new domid, cap 0, backlog 0; first period not reported."""
        with self._lock:
            i = self._require(name)
            self._advance()
            spec = self._specs[i]
            self._delete(i)
            ref = self._append(spec, 0)
            self._rebuild()
            return ref

    def inject_fault(
        self, operation: str, kind: str = "exit_status", count: int = 1, every: int = 0
    ) -> None:
        """Make calls of `operation` (poll, read_caps, set_cap, remove_cap) raise
        BackendError(operation, kind): the next `count` calls, or, with every=N > 0,
        every Nth call from now on (count ignored) until `clear_faults`. Replaces an
        earlier fault of the same operation. A failed poll loses its frames (the
        simulation still advances); a failed cap write changes nothing."""
        if operation not in FAULT_OPERATIONS:
            raise ValueError(f"operation must be one of {', '.join(FAULT_OPERATIONS)}")
        if not _is_int(every) or every < 0:
            raise ValueError(f"every must be an int >= 0, got {every!r}")
        if every == 0 and (not _is_int(count) or count < 1):
            raise ValueError(f"count must be an int >= 1, got {count!r}")
        with self._lock:
            self._faults[operation] = _Fault(kind, int(count), int(every))

    def clear_faults(self, operation: str | None = None) -> None:
        with self._lock:
            if operation is None:
                self._faults.clear()
            else:
                self._faults.pop(operation, None)

    def true_demand_pct(self, name: str, t0_s: float, t1_s: float) -> float:
        """Mean demand (noise included, backlog excluded) of a current domain over the
        virtual-time window [t0_s, t1_s), past or future, weighted by overlap with the
        sample periods. Does not touch the simulation's state or random stream."""
        with self._lock:
            spec = self._specs[self._require(name)]
            if not self._started:
                raise RuntimeError("true_demand_pct needs a started backend")
            sp = self.sample_period_s
            a = (float(t0_s) - self._t0) / sp
            b = (float(t1_s) - self._t0) / sp
            if not b > a:
                raise ValueError(f"empty window [{t0_s}, {t1_s})")
            if a < -_EPS:
                raise ValueError(f"window starts before start() at {self._t0:g} s")
            a = max(a, 0.0)
            table = self._oracles.get(spec)
            if table is None:
                table = self._table_for([spec], {})
                self._oracles[spec] = table
            k_lo, k_hi = math.floor(a), math.ceil(b)
            d = table.demand(k_lo, k_hi)[:, 0]
            k = np.arange(k_lo, k_hi, dtype=float)
            w = np.clip(np.minimum(k + 1.0, b) - np.maximum(k, a), 0.0, 1.0)
            return float(np.dot(w, d) / np.sum(w))

    def domain_stats(self, name: str) -> DomainStats:
        """Accounting of a current domain, after simulating up to the clock (the frames
        stay queued for the next poll)."""
        with self._lock:
            self._advance()
            i = self._require(name)
            sp = self.sample_period_s
            return DomainStats(
                ref=self._refs[i],
                vcpus=int(self._vcpus[i]),
                cap_pct=int(self._cap[i]),
                limit_pct=float(self._limits()[i]),
                demand_pct_s=float(self._demand_sum[i]),
                served_pct_s=float(self._served_sum[i]),
                backlog_pct_s=float(self._backlog[i] * sp),
                dropped_pct_s=float(self._dropped_sum[i]),
                backlog_bound_pct_s=float(self._bound[i] * sp),
            )

    # ------------------------------------------------------------------ internals

    def _require(self, name: str) -> int:
        i = self._index.get(name)
        if i is None:
            raise KeyError(f"no domain named {name!r}")
        return i

    def _lookup(self, domain: DomainRef, operation: str) -> int:
        if not isinstance(domain, DomainRef):
            raise ValueError(f"not a DomainRef: {domain!r}")
        if domain.domid == 0:
            raise ValueError(f"refusing to cap domid 0 ({DOM0_NAME})")
        i = self._by_domid.get(domain.domid)
        if i is None:
            raise BackendError(operation, "not_found", f"no domain with domid {domain.domid}")
        ref = self._refs[i]
        if ref.name != domain.name:
            raise BackendError(
                operation, "identity", f"domid {domain.domid} is {ref.name!r}, not {domain.name!r}"
            )
        return i

    def _maybe_fail(self, operation: str) -> None:
        fault = self._faults.get(operation)
        if fault is None:
            return
        fault.calls += 1
        if fault.every > 0:
            fail = fault.calls % fault.every == 0
        else:
            fail = True
            fault.remaining -= 1
            if fault.remaining <= 0:
                del self._faults[operation]
        if fail:
            raise BackendError(operation, fault.kind, "injected fault", command=("fake", operation))

    def _write_cap(self, i: int, cap: int) -> None:
        self._advance()
        now = float(self.clock.now())
        old = int(self._cap[i])
        old_limit = float(old * self._pinned[i] if old > 0 else 100 * int(self._vcpus[i]))
        self._cap[i] = cap
        if self._started:
            start = self.simulated_until_s
            t = min(max(now, start), start + self.sample_period_s)
            if not self._lim_dirty[i]:
                self._lim_dirty[i] = True
                self._lim_acc[i] = 0.0
                self._lim_since[i] = start
            self._lim_acc[i] += old_limit * (t - self._lim_since[i])
            self._lim_since[i] = t
        self.cap_writes.append((now, self._refs[i], cap))

    def _limits(self) -> np.ndarray:
        return np.where(self._cap > 0, self._cap, 100 * self._vcpus).astype(float)

    def _served_limits(self) -> np.ndarray:
        """What a domain at its limit is served: pinned_ratio x its cap (uncapped: all)."""
        return np.where(self._cap > 0, self._cap * self._pinned, 100 * self._vcpus).astype(float)

    def _table_for(
        self, specs: Sequence[FakeDomainConfig], cache: dict[int, tuple[int, np.ndarray]]
    ) -> _DemandTable:
        return _DemandTable(
            specs,
            seed_words=self._seed_words,
            sample_period_s=self.sample_period_s,
            load_trace=self._load_trace,
            noise_cache=cache,
        )

    def _load_trace(self, path: str) -> Trace:
        trace = self._traces.get(path)
        if trace is None:
            trace = read_trace(path)
            self._traces[path] = trace
        return trace

    def _append(self, spec: FakeDomainConfig, cap: int) -> DomainRef:
        ref = DomainRef(spec.name, self._next_domid)
        self._next_domid += 1
        self._index[spec.name] = len(self._refs)
        self._by_domid[ref.domid] = len(self._refs)
        self._specs.append(spec)
        self._refs.append(ref)

        def grow(arr: np.ndarray, value: float) -> np.ndarray:
            return np.append(arr, np.asarray([value], dtype=arr.dtype))

        self._vcpus = grow(self._vcpus, spec.vcpus)
        self._cap = grow(self._cap, cap)
        self._backlog = grow(self._backlog, 0.0)
        self._first_valid = grow(self._first_valid, self._k + 1)
        self._lim_dirty = grow(self._lim_dirty, False)
        self._lim_acc = grow(self._lim_acc, 0.0)
        self._lim_since = grow(self._lim_since, 0.0)
        self._demand_sum = grow(self._demand_sum, 0.0)
        self._served_sum = grow(self._served_sum, 0.0)
        self._dropped_sum = grow(self._dropped_sum, 0.0)
        return ref

    def _delete(self, i: int) -> None:
        for attr in _STATE_ARRAYS:
            setattr(self, attr, np.delete(getattr(self, attr), i))
        del self._specs[i]
        del self._refs[i]
        self._index = {ref.name: j for j, ref in enumerate(self._refs)}
        self._by_domid = {ref.domid: j for j, ref in enumerate(self._refs)}

    def _rebuild(self) -> None:
        self._table = self._table_for(self._specs, self._noise_cache)
        live = {_name_key(s.name) for s in self._specs}
        for key in [k for k in self._noise_cache if k not in live]:
            del self._noise_cache[key]
        self._bound = self._table.mean_pct * (BACKLOG_BOUND_S / self.sample_period_s)
        self._pinned = np.array([s.pinned_ratio for s in self._specs], dtype=float)
        self._infos = (
            DomainInfo(DOM0_REF, DOM0_VCPUS),
            *(DomainInfo(r, int(v)) for r, v in zip(self._refs, self._vcpus, strict=True)),
        )

    def _advance(self) -> None:
        """Simulate every period completed by the clock's current time."""
        if not self._started or self._closed:
            return
        elapsed = (float(self.clock.now()) - self._t0) / self.sample_period_s
        target = math.floor(elapsed + _EPS)
        if self._k >= target:
            return
        # A long batch builds millions of small tuples; the cyclic GC would rescan them
        # over and over (3-4x the cost) although they cannot form cycles.
        enabled = gc.isenabled()
        gc.disable()
        try:
            while self._k < target:
                k0 = self._k
                k1 = min(target, (k0 // NOISE_BLOCK + 1) * NOISE_BLOCK)
                self._run(k0, k1)
                self._k = k1
        finally:
            if enabled:
                gc.enable()

    def _run(self, k0: int, k1: int) -> None:
        sp = self.sample_period_s
        m = k1 - k0
        demand = self._table.demand(k0, k1)
        limit = self._served_limits()
        first_limit = limit
        if self._lim_dirty.any():
            end = self._t0 + (k0 + 1) * sp
            weighted = (self._lim_acc + limit * (end - self._lim_since)) / sp
            first_limit = np.where(self._lim_dirty, weighted, limit)
            self._lim_dirty[:] = False
        offered = np.empty_like(demand)
        left = np.empty_like(demand)  # backlog after each period
        served = np.empty_like(demand)
        backlog = self._backlog
        bound = self._bound
        dropped = np.zeros_like(backlog)
        for s in range(m):
            total = demand[s] + backlog
            offered[s] = total
            done = np.minimum(total, first_limit if s == 0 else limit)
            served[s] = done
            rest = total - done
            backlog = np.minimum(rest, bound)
            left[s] = backlog
            dropped += rest - backlog
        self._backlog = backlog
        self._demand_sum += demand.sum(axis=0) * sp
        self._served_sum += served.sum(axis=0) * sp
        self._dropped_sum += dropped * sp
        if self.config.rt_model == "queue":
            service = np.array([spec.service_time_s for spec in self._specs])
            rt = queue_response_time_s(demand, left, limit, service)
            if m and first_limit is not limit:
                rt[0] = queue_response_time_s(demand[0], left[0], first_limit, service)
        else:
            rt = response_time_s(offered, limit)
            if m and first_limit is not limit:
                rt[0] = response_time_s(offered[0], first_limit)
        self._emit(k0, served, rt)

    def _emit(self, k0: int, served: np.ndarray, rt: np.ndarray) -> None:
        refs = self._refs
        served_rows = served.tolist()
        rt_rows = rt.tolist()
        dom0 = ((DOM0_REF, DOM0_USAGE_PCT),)
        last_invalid = int(self._first_valid.max()) - 1 if len(refs) else -1
        for s, (srv, r) in enumerate(zip(served_rows, rt_rows, strict=True)):
            k = k0 + s
            if k == 0:
                continue  # the first period after start: no sample for anyone
            if k > last_invalid:
                usage = dom0 + tuple(zip(refs, srv, strict=True))
                times = tuple(zip(refs, r, strict=True))
            else:
                ok = np.flatnonzero(self._first_valid <= k).tolist()
                usage = dom0 + tuple((refs[j], srv[j]) for j in ok)
                times = tuple((refs[j], r[j]) for j in ok)
            if len(self._pending) == self._pending.maxlen:
                self.frames_dropped += 1
            self._pending.append(
                Frame(
                    time_s=self._t0 + (k + 1) * self.sample_period_s,
                    usage_pct=usage,
                    response_time_s=times,
                )
            )


# --- registration --------------------------------------------------------------------------


def _parse_demand(chk: Check, raw: Any, path: Path_) -> DemandConfig:
    sec = chk.mapping(raw, path, tuple(raw) if isinstance(raw, dict) else ())
    model = chk.choice(sec.get("model", "constant"), (*path, "model"), DEMAND_MODELS)
    if model is None:
        return DemandConfig()
    sec = chk.mapping(sec, path, ("model", *DEMAND_KEYS[model]))
    return DemandConfig(model=model, **chk.declared(DemandConfig, sec, path, skip=("model",)))


def _parse_domains(chk: Check, raw: Any, path: Path_) -> tuple[FakeDomainConfig, ...]:
    doms = chk.mapping(raw, path, tuple(raw) if isinstance(raw, dict) else ())
    if isinstance(raw, dict) and not doms:
        chk.err(path, "must list at least one simulated domain")
    keys = tuple(k for k in field_names(FakeDomainConfig) if k != "name")
    specs = []
    for name, body in doms.items():
        p = (*path, name)
        sec = chk.mapping(body, p, keys)
        demand = _parse_demand(chk, sec.get("demand"), (*p, "demand"))
        values = chk.declared(FakeDomainConfig, sec, p)
        specs.append(FakeDomainConfig(name, demand=demand, **values))
    return tuple(specs)


def _parse(chk: Check, raw: Any, path: Path_) -> FakeConfig:
    sec = chk.mapping(raw, path, field_names(FakeConfig))
    values = chk.declared(FakeConfig, sec, path)
    if "domains" in sec:
        values["domains"] = _parse_domains(chk, sec["domains"], (*path, "domains"))
    config = FakeConfig(**values)
    chk.report(path, config_problems(config))  # the rules beyond each key's declaration
    return config


def _create(config: Config) -> tuple[FakeBackend, Clock]:
    section: FakeConfig = config.section("fake")
    clock = RealClock() if section.speedup == 1 else ScaledClock(section.speedup)
    return FakeBackend(section, clock, sample_period_s=config.sample_period), clock


register(BackendSpec("fake", FakeConfig, parse=_parse, create=_create))
