"""Filter state for every domain of a host: a vectorised SISO bank and small MIMO groups.

One call per control interval follows Algorithm 1 for every domain at once:
  1. noise    z(k) = y(k) - y(k-1); W(k) by eq. (variance) / (covariance), W0 until T z's exist
  2. update   K, x(k|k), P(k|k) (filters.py), then optional clamp of x(k|k) to [0, a_max]
  3. predict  x(k+1|k) = x(k|k), P(k+1|k) = P(k|k) + W(k)   (A = I)
  4. allocate a(k+1) by eq. (stoch4) (allocation.py)
Before the first interval: x = x0, P = P0, x(1|0) = x0, P(1|0) = P0 + W0, a(1) from x0.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from viresad.allocation import allocate
from viresad.filters import (
    KIND_CODES,
    mimo_process_noise,
    mimo_update,
    siso_process_noise,
    siso_update,
)
from viresad.params import FilterParams


@dataclass(frozen=True)
class StepResult:
    """Per stepped domain, aligned arrays (percent of one pCPU)."""

    allocation_in_force: np.ndarray  # a(k): what had been set for the interval just measured
    prediction: np.ndarray  # x(k+1|k)
    allocation: np.ndarray  # a(k+1)
    gain: np.ndarray  # K(k) (the diagonal of K for MIMO groups)


class SisoBank:
    """Independent SISO filters, one array element per slot; slots are reused after removal."""

    _PARAM_FIELDS = ("p0", "w0", "v", "theta", "sigma", "c", "a_min", "a_max", "x0")

    def __init__(self, capacity: int = 16) -> None:
        self._size = 0
        self._free: list[int] = []
        self._tmax = 2
        self._alloc_arrays(max(capacity, 1))

    def _alloc_arrays(self, cap: int) -> None:
        f = lambda: np.zeros(cap)  # noqa: E731
        self.kind = np.zeros(cap, dtype=np.int8)
        self.window = np.full(cap, 2, dtype=np.int64)
        self.clamp = np.zeros(cap, dtype=bool)
        self.floor = np.zeros(cap, dtype=bool)
        self.par = {name: f() for name in self._PARAM_FIELDS}
        self.x_post, self.p_post, self.x_prior, self.p_prior = f(), f(), f(), f()
        self.y_prev, self.alloc, self.gain = f(), f(), f()
        self.has_prev = np.zeros(cap, dtype=bool)
        self.z_count = np.zeros(cap, dtype=np.int64)
        self.z_hist = np.zeros((cap, self._tmax))  # newest first
        self.in_use = np.zeros(cap, dtype=bool)

    def _grow(self, cap: int, tmax: int) -> None:
        old = {k: v for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        old_par = self.par
        n_old = len(self.kind)
        self._tmax = tmax
        self._alloc_arrays(cap)
        for name, arr in old.items():
            new = getattr(self, name)
            if name == "z_hist":
                new[:n_old, : arr.shape[1]] = arr
            else:
                new[:n_old] = arr
        for name, arr in old_par.items():
            self.par[name][:n_old] = arr

    @property
    def capacity(self) -> int:
        return len(self.kind)

    def add(self, params: FilterParams) -> int:
        """Register a domain; returns its slot, initialised as before the first interval."""
        if self._free:
            slot = self._free.pop()
        else:
            slot = self._size
            self._size += 1
        need_cap = max(self.capacity, 2 * self.capacity if slot >= self.capacity else 0)
        need_t = max(self._tmax, params.window)
        if need_cap != self.capacity or need_t != self._tmax:
            self._grow(need_cap, need_t)
        self.kind[slot] = KIND_CODES[params.filter]
        self.window[slot] = params.window
        self.clamp[slot] = params.clamp_state
        self.floor[slot] = params.floor_at_usage
        for name in self._PARAM_FIELDS:
            self.par[name][slot] = (
                params.initial_estimate if name == "x0" else getattr(params, name)
            )
        self.in_use[slot] = True
        self.reset(slot)
        return slot

    def remove(self, slot: int) -> None:
        if not self.in_use[slot]:
            raise KeyError(f"slot {slot} is not in use")
        self.in_use[slot] = False
        self._free.append(slot)

    def reset(self, slot: int) -> None:
        """Start one domain over (a reboot) without touching the others."""
        p = self.par
        self.x_post[slot] = self.x_prior[slot] = p["x0"][slot]
        self.p_post[slot] = p["p0"][slot]
        self.p_prior[slot] = p["p0"][slot] + p["w0"][slot]
        self.has_prev[slot] = False
        self.z_count[slot] = 0
        self.z_hist[slot] = 0.0
        self.gain[slot] = 0.0
        self.y_prev[slot] = 0.0
        self.alloc[slot] = allocate(
            p["x0"][slot], 0.0, p["c"][slot], p["a_min"][slot], p["a_max"][slot], False
        )

    def step(self, slots: np.ndarray, y: np.ndarray) -> StepResult:
        """Consume one interval's mean usage `y` for each slot in `slots` (distinct)."""
        slots = np.asarray(slots, dtype=np.int64)
        y = np.asarray(y, dtype=float)
        m = len(slots)
        # The usual case, every domain in slot order, works on views instead of copies.
        contiguous = (
            m > 0
            and slots[0] == 0
            and slots[-1] == m - 1
            and (m == 1 or bool(np.all(np.diff(slots) == 1)))
        )
        s: slice | np.ndarray = slice(0, m) if contiguous else slots
        p = {name: arr[s] for name, arr in self.par.items()}
        in_force = self.alloc[s].copy()

        # 1. noise. A domain without a previous measurement shifts in z = 0 (its history is
        # all zeros after reset, and W = W0 until it has T differences, so this is inert).
        has_prev = self.has_prev[s]
        hist = self.z_hist[s]
        z = np.where(has_prev, y - self.y_prev[s], 0.0)
        hist[:, 1:] = hist[:, :-1]
        hist[:, 0] = z
        window = self.window[s]
        short = np.flatnonzero(window < self._tmax)
        if len(short):  # forget what just left a shorter window
            hist[short, window[short]] = 0.0
        count = np.minimum(self.z_count[s] + has_prev, self._tmax)
        w = np.where(count >= window, siso_process_noise(hist, window), p["w0"])

        # 2. update
        x, p_post, gain = siso_update(
            self.kind[s], self.x_prior[s], self.p_prior[s], self.p_post[s], y,
            p["v"], p["theta"], p["sigma"],
        )  # fmt: skip
        x = np.where(self.clamp[s], np.clip(x, 0.0, p["a_max"]), x)

        # 3. predict (A = I) and 4. allocate
        alloc = allocate(x, y, p["c"], p["a_min"], p["a_max"], self.floor[s])

        if not contiguous:
            self.z_hist[s] = hist
        self.z_count[s] = count
        self.has_prev[s] = True
        self.y_prev[s] = y
        self.x_post[s] = x
        self.p_post[s] = p_post
        self.x_prior[s] = x
        self.p_prior[s] = p_post + w
        self.gain[s] = gain
        self.alloc[s] = alloc
        return StepResult(in_force, x, alloc, gain)


class MimoGroup:
    """One group of n domains estimated jointly (A = C = I, V = v I), shared parameters."""

    def __init__(self, params: FilterParams, n: int) -> None:
        if n < 1:
            raise ValueError("a MIMO group needs at least one domain")
        self.params = params
        self.n = n
        self.kind = KIND_CODES[params.filter]
        self.reset()

    def reset(self) -> None:
        p, n = self.params, self.n
        x0 = p.initial_estimate
        self.x_post = np.full(n, x0)
        self.x_prior = self.x_post.copy()
        self.p_post = p.p0 * np.eye(n)
        self.p_prior = (p.p0 + p.w0) * np.eye(n)
        self.y_prev: np.ndarray | None = None
        self.z_hist: list[np.ndarray] = []
        self.gain = np.zeros((n, n))
        self.alloc = np.full(n, allocate(x0, 0.0, p.c, p.a_min, p.a_max, False))

    def process_noise(self) -> np.ndarray:
        if len(self.z_hist) >= self.params.window:
            return mimo_process_noise(np.asarray(self.z_hist))
        return self.params.w0 * np.eye(self.n)

    def step(self, y: np.ndarray) -> StepResult:
        p = self.params
        y = np.asarray(y, dtype=float)
        in_force = self.alloc.copy()
        if self.y_prev is not None:
            self.z_hist.append(y - self.y_prev)
            del self.z_hist[: -p.window]
        w = self.process_noise()
        x, p_post, k = mimo_update(
            self.kind, self.x_prior, self.p_prior, self.p_post, y, p.v, p.theta, p.sigma
        )
        if p.clamp_state:
            x = np.clip(x, 0.0, p.a_max)
        self.alloc = allocate(x, y, p.c, p.a_min, p.a_max, p.floor_at_usage)
        self.y_prev = y
        self.x_post = x
        self.x_prior = x.copy()
        self.p_post = p_post
        self.p_prior = p_post + w
        self.gain = k
        return StepResult(in_force, x.copy(), self.alloc.copy(), np.diag(k).copy())


@dataclass(frozen=True)
class GroupSpec:
    name: str
    domains: tuple[str, ...]
    params: FilterParams


@dataclass(frozen=True)
class BankStep:
    """Result of one interval, aligned arrays over the domains that were stepped."""

    names: tuple[str, ...]
    usage: np.ndarray
    allocation_in_force: np.ndarray
    prediction: np.ndarray
    allocation: np.ndarray
    gain: np.ndarray


class DomainBank:
    """Filters keyed by domain name: SISO by default, MIMO for domains listed in a group.

    Domains are added on first sight with `params_for(name)`. A group is stepped only in an
    interval where every member has a measurement (its filter needs the whole vector); its
    members otherwise keep their state and allocation.
    """

    def __init__(
        self,
        params_for: Callable[[str], FilterParams],
        groups: Sequence[GroupSpec] = (),
    ) -> None:
        self._params_for = params_for
        self._siso = SisoBank()
        self._slot: dict[str, int] = {}
        self._groups: dict[str, MimoGroup] = {}
        self._group_members: dict[str, tuple[str, ...]] = {}
        self._group_of: dict[str, tuple[str, int]] = {}
        for g in groups:
            self._groups[g.name] = MimoGroup(g.params, len(g.domains))
            self._group_members[g.name] = g.domains
            for i, d in enumerate(g.domains):
                self._group_of[d] = (g.name, i)

    def __contains__(self, name: str) -> bool:
        return name in self._slot or name in self._group_of

    def names(self) -> list[str]:
        return [*self._slot, *self._group_of]

    def _ensure(self, name: str) -> None:
        if name not in self._slot and name not in self._group_of:
            self._slot[name] = self._siso.add(self._params_for(name))

    def reset(self, name: str) -> None:
        """Start a domain over; a grouped domain restarts its whole group."""
        if name in self._group_of:
            self._groups[self._group_of[name][0]].reset()
        elif name in self._slot:
            self._siso.reset(self._slot[name])

    def remove(self, name: str) -> None:
        """Drop a SISO domain's state (a grouped domain's group is reset instead)."""
        if name in self._slot:
            self._siso.remove(self._slot.pop(name))
        elif name in self._group_of:
            self.reset(name)

    def allocation(self, name: str) -> float:
        """The allocation currently in force for `name` (a(1) before any measurement)."""
        self._ensure(name)
        if name in self._group_of:
            g, i = self._group_of[name]
            return float(self._groups[g].alloc[i])
        return float(self._siso.alloc[self._slot[name]])

    def step(self, names: Sequence[str], usage: np.ndarray) -> BankStep:
        usage = np.asarray(usage, dtype=float)
        siso_idx: list[int] = []
        grouped: dict[str, dict[int, int]] = {}
        for i, name in enumerate(names):
            self._ensure(name)
            if name in self._group_of:
                g, pos = self._group_of[name]
                grouped.setdefault(g, {})[pos] = i
            else:
                siso_idx.append(i)
        order = np.asarray(siso_idx, dtype=np.int64)
        parts = []
        if len(order):
            slots = np.fromiter((self._slot[names[i]] for i in order), np.int64, len(order))
            parts.append((order, self._siso.step(slots, usage[order])))
        for g, positions in grouped.items():
            group = self._groups[g]
            if len(positions) < group.n:
                continue
            idx = np.asarray([positions[j] for j in range(group.n)], dtype=np.int64)
            parts.append((idx, group.step(usage[idx])))
        if not parts:
            empty = np.zeros(0)
            return BankStep((), empty, empty, empty, empty, empty)
        idx = np.concatenate([i for i, _ in parts])
        cat = lambda attr: np.concatenate([getattr(r, attr) for _, r in parts])  # noqa: E731
        return BankStep(
            tuple(names[i] for i in idx),
            usage[idx],
            cat("allocation_in_force"),
            cat("prediction"),
            cat("allocation"),
            cat("gain"),
        )
