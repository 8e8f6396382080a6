"""The closed-loop simulated host of `viresad experiment`: RUBiS-like clients, two tiers.

Think model (viresad.workloads): WL1 draws min(Exp(7 s), 70 s); WL2 walks the RUBiS
transition table (viresad/lab/testbed/browse_only_transitions.txt) and waits the table's
"Transition waiting time" of the page it goes to before requesting it (deterministic per
page), 0 when the page is reached by a Back transition or is the Home page of a new session
after End of Session (RUBiS's client with its TPC-W think time off).
"""

from __future__ import annotations

import functools
import math
import random
from dataclasses import dataclass

import numpy as np
from prometheus_client.registry import Collector

from viresad.backends.base import BackendError, DomainInfo, DomainRef, Frame, Poll
from viresad.backends.fake import DOM0_REF, DOM0_USAGE_PCT
from viresad.clock import Clock
from viresad.lab.testbed.client import BACK, TransitionTable

WALK_SEED = 20170518  # the transition-walk pool is the same for every run (see _wait_pool)
WALK_LENGTH = 200_000  # requests in the pool: a run of 1,200 clients x 250 s uses ~75,000


def transition_waits_s(table: TransitionTable, n: int, seed: int) -> np.ndarray:
    """The think time before each of n successive requests of one client walking the table."""
    rng = random.Random(seed)
    out = np.empty(n)
    state: str | None = None
    stack: list[str] = []
    for i in range(n):
        if state is None:
            state, wait_s = "Home", 0.0  # the first request of a walk, or after End
            stack.clear()
        else:
            nxt = table.draw(rng, state)
            if nxt is None:
                state, wait_s = "Home", 0.0
                stack.clear()
            elif nxt == BACK:
                state, wait_s = (stack.pop() if stack else "Home"), 0.0
            else:
                stack.append(state)
                del stack[:-50]  # RUBiS's client keeps a bounded history too
                state, wait_s = nxt, table.wait_ms[nxt] / 1000.0
        out[i] = wait_s
    return out


@functools.cache
def _wait_pool() -> np.ndarray:
    # One long walk, drawn once per process; clients read it from seeded random offsets.
    return transition_waits_s(TransitionTable.packaged(), WALK_LENGTH, WALK_SEED)


def transition_mean_think_s() -> float:
    """Mean think time per request of the transition table's walk (WL2's `think_s`)."""
    return float(_wait_pool().mean())


# --- the closed-loop host ----------------------------------------------------------------


@dataclass(frozen=True)
class Tier:
    """One tier of the application: a 1-vCPU domain serving every request once."""

    name: str
    cpu_s: float  # mean CPU time of one request, seconds of one CPU
    base_rt_s: float  # a request's time on the idle tier; stretched by 1 / (1 - utilisation)
    vcpus: int = 1


# Calibration (docs/research.md, "The simulated host"; tests/unit/test_plant.py): cpu_s
# from the paper's WL1 table (CR 34,044 in 250 s = 136 req/s at 62.8 % web and 17.3 % db
# usage: 4.6 ms and 1.27 ms), raised 6 % so that with base_rt_s the knee (mRT = 0.5 s with
# 100 % allocation, Fig. 3) falls at ~1,370 static clients; WORK_CV2 (squared coefficient
# of variation of one request's CPU time) gives a 5-s usage-difference std inside the
# 4-7 points of the authors' uncapped traces (docs/experiment/calibration.png).
TIERS_MODEL = (Tier("web", 0.0049, 0.032), Tier("db", 0.00132, 0.008))
WORK_CV2 = 1.0
RHO_MAX = 0.97  # the 1 / (1 - rho) stretch is bounded here: past it the queue term rules
NOISE_BLOCK = 256  # seconds per counter-based block of normals
N_NORMALS = 2  # per second: web work, db work


@dataclass(frozen=True)
class PlantConfig:
    workload: str = "wl1"
    seed: int = 1
    tiers: tuple[Tier, ...] = TIERS_MODEL
    work_cv2: float = WORK_CV2
    static_clients: int | None = None  # a constant client count instead of the schedule
    think_s: float | None = None  # None: the workload's mean think time


@dataclass
class _State:
    k: int  # seconds simulated since start
    queue: list[float]  # requests waiting per tier
    wake_s: np.ndarray  # per client: when it sends its next request (inf: not a client now)
    cursor: np.ndarray  # per client: its position in the transition walk (think model)
    active: int = 0  # clients 0..active-1 take part

    def copy(self) -> _State:
        return _State(self.k, list(self.queue), self.wake_s.copy(), self.cursor.copy(), self.active)


@dataclass(frozen=True)
class Second:
    """What one simulated second did (the plant's own record, for the experiment's rows)."""

    t_s: float  # end of the second, backend clock
    clients: float
    completed: float  # requests completed in this second
    rt_s: float  # their mean response time
    usage_pct: tuple[float, ...]  # per tier
    cap_pct: tuple[float, ...]  # per tier, in force


class PlantBackend:
    """The closed-loop two-tier host behind the Backend protocol (virtual clock).

    Per simulated second k: the first N(t) clients of the workload's schedule take part
    (a client added starts with a think, as the testbed's do; one removed sends no more).
    Each client sends a request when its think ends; the second's requests need CPU at the
    web tier, then at the db tier, `cpu_s` x f each, f a mean-one factor with variance
    WORK_CV2 / n (n requests of independent size). A tier serves at most cap / (cpu_s f)
    requests a second; the rest wait in its queue (FIFO, carried to the next second). The
    second's response time is the sum over tiers of base_rt_s / (1 - rho) (rho the
    second's utilisation of the cap, bounded at RHO_MAX) plus the tier's queue ahead / its
    service rate. A client thinks again only once answered (its next request at send time
    + the response time x a mean-one exponential factor + its next think): that is the
    closed loop, a slow tier lowers the request rate. Think times: the workload's model
    (module docstring), WL2's from one transition walk read by each client from its own
    seeded place.

    Deterministic per seed: the work factors come from Generators seeded with (seed,
    k // NOISE_BLOCK), the think times of second k from one seeded with (seed, 1, k), so
    the oracle's look-ahead (`uncapped_usage_pct`) sees the draws the run will.
    """

    name = "plant"

    def __init__(self, config: PlantConfig, clock: Clock) -> None:
        from viresad.workloads import WORKLOADS

        self.config = config
        self.clock = clock
        self.workload = WORKLOADS[config.workload]
        self.think_s = self.workload.think_s if config.think_s is None else config.think_s
        self.tiers = config.tiers
        self.refs = tuple(DomainRef(t.name, i + 1) for i, t in enumerate(self.tiers))
        self._infos = (
            DomainInfo(DOM0_REF, 1),
            *(DomainInfo(r, t.vcpus) for r, t in zip(self.refs, self.tiers, strict=True)),
        )
        self.cap = [0] * len(self.tiers)  # 0 = uncapped
        self.record: list[Second] = []
        wl = self.workload
        most = config.static_clients if config.static_clients is not None else None
        most = most if most is not None else wl.base_clients + max(wl.step_clients, 0)
        self._pool = np.zeros(1)
        if wl.think_model == "transition":  # scaled when think_s is set otherwise
            self._pool = _wait_pool() * (self.think_s / transition_mean_think_s())
        rng = np.random.default_rng([*self._seed_words(), 2])
        cursor = rng.integers(0, len(self._pool), most)  # each client's place in the walk
        self._state = _State(0, [0.0] * len(self.tiers), np.full(most, math.inf), cursor)
        self._blocks: dict[int, np.ndarray] = {}
        self._t0 = 0.0
        self._started = False
        self._pending: list[Frame] = []

    # Backend protocol
    def start(self) -> None:
        if not self._started:
            self._t0 = float(self.clock.now())
            self._started = True

    def poll(self) -> Poll:
        if not self._started:
            return Poll(domains=self._infos)
        target = math.floor(float(self.clock.now()) - self._t0 + 1e-9)
        while self._state.k < target:
            self.step_second()
        frames, self._pending = tuple(self._pending), []
        return Poll(domains=self._infos, frames=frames)

    def read_caps(self) -> dict[DomainRef, int]:
        return {DOM0_REF: 0, **dict(zip(self.refs, self.cap, strict=True))}

    def set_cap(self, domain: DomainRef, cap_pct: int) -> None:
        i = self.refs.index(domain)
        limit = 100 * self.tiers[i].vcpus
        if not 1 <= cap_pct <= limit:
            raise ValueError(f"cap {cap_pct} outside 1..{limit} for {domain.name!r}")
        self.cap[i] = int(cap_pct)

    def remove_cap(self, domain: DomainRef) -> None:
        self.cap[self.refs.index(domain)] = 0

    def drain_errors(self) -> list[BackendError]:
        return []

    def collectors(self) -> tuple[Collector, ...]:
        return ()

    def close(self) -> None:
        pass

    # the model
    def clients_at(self, t_s: float) -> float:
        if self.config.static_clients is not None:
            return float(self.config.static_clients)
        return float(self.workload.clients(np.asarray(t_s)))

    def _seed_words(self) -> tuple[int, int]:
        return abs(self.config.seed), int(self.config.seed < 0)

    def _thinks(self, state: _State, who: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The next think time of each client in `who` (the workload's think model)."""
        if self.workload.think_model == "transition":
            out = self._pool[state.cursor[who] % len(self._pool)]
            state.cursor[who] += 1
            return out
        return np.minimum(rng.exponential(self.think_s, len(who)), self.workload.think_max_s)

    def _normals(self, k: int) -> np.ndarray:
        b = k // NOISE_BLOCK
        block = self._blocks.get(b)
        if block is None:
            rng = np.random.default_rng([*self._seed_words(), b])
            block = rng.standard_normal((NOISE_BLOCK, N_NORMALS))
            self._blocks = {b: block}  # one block at a time: a run only moves forward
        return block[k - b * NOISE_BLOCK]

    def _step(self, state: _State, caps_pct: list[float]) -> Second:
        """Advance `state` by one second under the caps; returns the second's record."""
        k = state.k
        z = self._normals(k)
        rng = np.random.default_rng([*self._seed_words(), 1, k])  # this second's think times
        n = min(round(self.clients_at(k + 0.5)), len(state.wake_s))
        if n > state.active:  # new clients start with a think, so they do not fire at once
            new = np.arange(state.active, n)
            state.wake_s[new] = k + self._thinks(state, new, rng)
        elif n < state.active:  # leaving clients send nothing more
            state.wake_s[n : state.active] = math.inf
        state.active = n
        due = np.flatnonzero(state.wake_s[:n] < k + 1)
        arrivals = float(len(due))
        flow = arrivals  # requests reaching the next tier
        rt = 0.0
        usage = []
        for i, tier in enumerate(self.tiers):
            offered = state.queue[i] + flow
            f = max(1.0 + math.sqrt(self.config.work_cv2 / max(offered, 1.0)) * z[i], 0.05)
            capacity = caps_pct[i] / 100.0 / (tier.cpu_s * f)  # requests this second
            done = min(offered, capacity)
            state.queue[i] = offered - done
            rho = min(done / capacity, RHO_MAX) if capacity > 0 else RHO_MAX
            stretch = tier.base_rt_s / (1.0 - rho)
            rt += stretch + state.queue[i] / max(capacity, 1e-9)
            usage.append(100.0 * done * tier.cpu_s * f)
            flow = done
        # each request of this second is answered after rt times a mean-one exponential
        # factor (a queue's response times spread; without it, clients with WL2's fixed
        # page waits answered in the same second stay in step), then its client thinks
        answered = np.maximum(state.wake_s[due], k) + rt * rng.exponential(1.0, len(due))
        state.wake_s[due] = answered + self._thinks(state, due, rng)
        state.k = k + 1
        return Second(
            self._t0 + k + 1.0, n, flow, rt, tuple(usage), tuple(float(c) for c in caps_pct)
        )

    def _limits(self) -> list[float]:
        return [float(c or 100 * t.vcpus) for c, t in zip(self.cap, self.tiers, strict=True)]

    def step_second(self) -> None:
        sec = self._step(self._state, self._limits())
        self.record.append(sec)
        if self._state.k == 1:
            return  # like xentop (and the fake backend): no sample for the first second
        self._pending.append(
            Frame(
                time_s=sec.t_s,
                usage_pct=((DOM0_REF, DOM0_USAGE_PCT), *zip(self.refs, sec.usage_pct, strict=True)),
                response_time_s=tuple((r, sec.rt_s) for r in self.refs),
            )
        )

    def uncapped_usage_pct(self, seconds: int) -> tuple[float, ...]:
        """Mean usage per tier over the next `seconds` if every tier were uncapped from now,
        with the same random draws: the demand the oracle allocates for."""
        state = self._state.copy()
        limits = [100.0 * t.vcpus for t in self.tiers]
        total = [0.0] * len(self.tiers)
        for _ in range(seconds):
            for i, u in enumerate(self._step(state, limits).usage_pct):
                total[i] += u
        return tuple(x / seconds for x in total)
