"""Filter state for every domain of a host: a vectorised SISO bank and small MIMO groups.

One call per control interval follows Algorithm 1 for every domain at once:
  1. noise    z(k) = y(k) - y(k-1); W(k) by eq. (variance) / (covariance), W0 until T z's exist
  2. update   K(k) and P(k|k) of the domain's filter (the registry in filters/__init__.py),
              x(k|k) = x(k|k-1) + K(k) (y(k) - x(k|k-1)), then optional clamp to [0, a_max]
  3. predict  x(k+1|k) = x(k|k), P(k+1|k) = P(k|k) + W(k)   (A = I)
  4. allocate a(k+1) by eq. (stoch4) (allocation.py)
Before the first interval: x = x0, P = P0, x(1|0) = x0, P(1|0) = P0 + W0, a(1) from x0.
Domains with `filter: adaptive` run their predictor through the same steps, with the
saturation, censoring, V estimate, headroom and move limits of adaptive.py around them.
`equations: code` runs a filter module's `*_gain_code` in step 2 (gain_function), and
`process_noise: fixed` holds W(k) = W0 in step 1.

NaN-proof per domain: a domain whose usage is not finite is not stepped (it keeps its
state and allocation), and a SISO domain whose new state or allocation is not finite (a
float overflow) starts over and reports NaN as its allocation, which the cap path refuses
(the cap in force stays). Rows are independent, so no other domain is touched.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from viresad import filters
from viresad.allocation import allocate
from viresad.filters import adaptive as ad
from viresad.filters import guard as gd
from viresad.filters.guard import Guard, GuardStep
from viresad.filters.history import History
from viresad.filters.noise import mimo_process_noise, siso_w
from viresad.params import ADAPTIVE, EQUATIONS, FilterParams, GroupSpec

GainFunction = Callable[..., tuple[np.ndarray, np.ndarray]]


@functools.cache
def gain_function(name: str, equations: str, form: str) -> GainFunction:
    """Filter `name`'s update phase, `form` "siso" or "mimo", in `equations` (EQUATIONS).

    `equations: code` takes the module's `<form>_gain_code` where it has one; a module without
    it has the same equations in both (kalman, last); `<form>_gain_code = None` means the
    authors' code form is not known (refused, as FilterParams.problems does for a group).
    """
    module = filters.get(name)
    printed = getattr(module, f"{form}_gain")
    if equations == EQUATIONS[0]:
        return printed
    if equations != "code":
        raise ValueError(f"unknown equations {equations!r}: one of {', '.join(EQUATIONS)}")
    code = getattr(module, f"{form}_gain_code", printed)
    if code is None:
        raise ValueError(f"{name} has no {form.upper()} form for equations: code")
    return code


@dataclass(frozen=True)
class StepResult:
    """Per stepped domain, aligned arrays (percent of one pCPU)."""

    allocation_in_force: np.ndarray  # a(k): what had been set for the interval just measured
    prediction: np.ndarray  # x(k+1|k)
    allocation: np.ndarray  # a(k+1)
    gain: np.ndarray  # K(k) (the diagonal of K for MIMO groups)
    c: np.ndarray  # the c of a(k+1) = x(k+1|k) / c: the configured one, or adaptive's
    saturated: np.ndarray  # adaptive: usage was at the cap in force (censored); else False
    # the saturation guard (guard.py): a probe in flight; the learned pinned reading r
    probing: np.ndarray | None = None
    pinned_ratio: np.ndarray | None = None


def siso_update(
    filter_index: np.ndarray,
    x_prior: np.ndarray,
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    theta: np.ndarray,
    sigma: np.ndarray,
    equations_index: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Update phase for a bank of SISO filters; returns (x(k|k), P(k|k), K(k)), unclamped.

    `filter_index` is each domain's filter as an index into PAPER_FILTERS, `equations_index`
    its equations as an index into EQUATIONS (None: all printed); domains are grouped by the
    pair, and each group goes through that pair's gain_function.
    """
    innovation = y - x_prior
    n_filters = len(filters.PAPER_FILTERS)
    form = filter_index if equations_index is None else filter_index + n_filters * equations_index
    first = form[0] if len(form) else 0
    if np.all(form == first):  # one filter on the whole host (the usual case)
        gain, p_post = _siso_gain(int(first))(p_prior, p_post_old, innovation, v, theta, sigma)
        return x_prior + gain * innovation, p_post, gain
    gain = np.empty_like(x_prior)
    p_post = np.empty_like(p_prior)
    for index in np.unique(form):
        m = form == index
        gain[m], p_post[m] = _siso_gain(int(index))(
            p_prior[m], p_post_old[m], innovation[m], v[m], theta[m], sigma[m]
        )
    return x_prior + gain * innovation, p_post, gain


def _siso_gain(form: int) -> GainFunction:
    """The SISO gain of filter_index + len(PAPER_FILTERS) * equations_index."""
    equations, name = divmod(form, len(filters.PAPER_FILTERS))
    return gain_function(filters.PAPER_FILTERS[name], EQUATIONS[equations], "siso")


class SisoBank:
    """Independent SISO filters, one array element per slot; slots are reused after removal."""

    # FilterParams' numeric fields, one array each (x0 holds the initial estimate): the
    # bank's, then those the guard reads (guard.PARAM_FIELDS), each once
    _PARAM_FIELDS = tuple(
        dict.fromkeys(
            (
                "p0",
                "w0",
                "v",
                "theta",
                "sigma",
                "c",
                "a_min",
                "a_max",
                "x0",
                "target_exceedance",
                "c_min",
                "c_max",
                "calibration_gain",
                "saturation_margin",
                "throttle_threshold",
                "saturation_growth",
                "max_drop",
                *gd.PARAM_FIELDS,
            )
        )
    )

    def __init__(self, capacity: int = 16) -> None:
        self._size = 0
        self._free: list[int] = []
        self._tmax = 2  # columns of z_hist: the longest window in use
        self._alloc_arrays(max(capacity, 1))
        self.e_hist = History(self.capacity, 0)  # adaptive's errors: longest error_window
        self.guard = Guard(self.capacity)

    def _alloc_arrays(self, cap: int) -> None:
        f = lambda: np.zeros(cap)  # noqa: E731
        self.filter_index = np.zeros(cap, dtype=np.int8)  # into filters.PAPER_FILTERS
        self.equations_index = np.zeros(cap, dtype=np.int8)  # into params.EQUATIONS
        self.fixed_w = np.zeros(cap, dtype=bool)  # process_noise: fixed
        self.window = np.full(cap, 2, dtype=np.int64)
        self.clamp = np.zeros(cap, dtype=bool)
        self.floor = np.zeros(cap, dtype=bool)
        self.adaptive = np.zeros(cap, dtype=bool)
        self.estimate_v = np.zeros(cap, dtype=bool)
        self.v_window = np.full(cap, 3, dtype=np.int64)
        self.v_max = np.full(cap, np.inf)
        self.error_window = np.full(cap, 5, dtype=np.int64)
        self.debt = np.zeros(cap)  # adaptive's D(k)
        self.z_center, self.z_mad = f(), f()  # adaptive's tracked median and MAD of z
        self.par = {name: f() for name in self._PARAM_FIELDS}
        self.p_post, self.x_prior, self.p_prior = f(), f(), f()
        self.y_prev, self.alloc = f(), f()
        self.has_prev = np.zeros(cap, dtype=bool)
        self.z_count = np.zeros(cap, dtype=np.int64)
        self.z_hist = np.zeros((cap, self._tmax))  # newest first
        self.in_use = np.zeros(cap, dtype=bool)
        self.guard_on = np.zeros(cap, dtype=bool)

    def _grow(self, cap: int, tmax: int, emax: int) -> None:
        old = {k: v for k, v in vars(self).items() if isinstance(v, np.ndarray)}
        old_par = self.par
        n_old = len(self.filter_index)
        self._tmax = tmax
        self._alloc_arrays(cap)
        self.e_hist = self.e_hist.grown(cap, emax)
        for name, arr in old.items():
            new = getattr(self, name)
            if arr.ndim == 2:  # the histories: more columns, the old ones first
                new[:n_old, : arr.shape[1]] = arr
            else:
                new[:n_old] = arr
        for name, arr in old_par.items():
            self.par[name][:n_old] = arr
        self.guard.grow(cap)

    @property
    def capacity(self) -> int:
        return len(self.filter_index)

    def add(self, params: FilterParams) -> int:
        """Register a domain; returns its slot, initialised as before the first interval."""
        return int(self.add_many(params, 1)[0])

    def add_many(self, params: FilterParams, n: int) -> np.ndarray:
        """Register n domains with the same parameters at once (a fleet's replay: one
        Python call instead of n); returns their slots, each as add() would leave it."""
        reused = [self._free.pop() for _ in range(min(n, len(self._free)))]
        start = self._size
        self._size += n - len(reused)
        slot = np.array([*reused, *range(start, self._size)], dtype=np.int64)
        need_cap = self.capacity
        while n and int(slot.max()) >= need_cap:
            need_cap = max(1, 2 * need_cap)
        is_adaptive = params.filter == ADAPTIVE
        need_t = max(self._tmax, params.window)
        need_e = max(self.e_hist.width, params.error_window if is_adaptive else 0)
        widths = (self._tmax, self.e_hist.width)
        if need_cap != self.capacity or (need_t, need_e) != widths:
            self._grow(need_cap, need_t, need_e)
        self.filter_index[slot] = filters.PAPER_FILTERS.index(params.predicting)
        self.equations_index[slot] = EQUATIONS.index(params.equations)
        self.fixed_w[slot] = params.process_noise == "fixed"
        self.window[slot] = params.window
        self.clamp[slot] = params.clamp_state
        self.floor[slot] = params.floor_at_usage
        self.adaptive[slot] = is_adaptive
        self.estimate_v[slot] = params.estimate_v
        self.v_window[slot] = params.v_window
        self.v_max[slot] = ad.v_ceiling(params)
        self.error_window[slot] = params.error_window
        self.guard_on[slot] = params.guard == "probe"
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
        self.guard.forget(slot)
        self._free.append(slot)

    def reset(self, slot: int) -> None:
        """Start one domain over (a reboot) without touching the others."""
        p = self.par
        self.x_prior[slot] = p["x0"][slot]
        self.p_post[slot] = p["p0"][slot]
        self.p_prior[slot] = p["p0"][slot] + p["w0"][slot]
        self.has_prev[slot] = False
        self.z_count[slot] = 0
        self.z_hist[slot] = 0.0
        self.y_prev[slot] = 0.0
        self.z_center[slot] = 0.0
        self.z_mad[slot] = ad.mad_floor(p["v"][slot])
        self.e_hist.reset(slot)
        self.debt[slot] = 0.0
        self.guard.reset(slot)
        self.alloc[slot] = allocate(
            p["x0"][slot], 0.0, p["c"][slot], p["a_min"][slot], p["a_max"][slot], False
        )

    def step(
        self,
        slots: np.ndarray,
        y: np.ndarray,
        cap: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
        usage_std: np.ndarray | None = None,
    ) -> StepResult:
        """Consume one interval's mean usage `y` for each slot in `slots` (distinct).

        `cap` is the cap in force during the interval (NaN where unknown or uncapped: the
        bank's own allocation stands in, as in replay) and `throttled` the interval's
        throttled share of CFS periods (NaN where the backend does not count it); only
        adaptive domains read them. `usage_std` is the standard deviation of the interval's
        1-s samples (NaN or None where unknown; the guard's flatness test).
        """
        s = _rows(np.asarray(slots, dtype=np.int64))
        y = np.asarray(y, dtype=float)
        p = {name: arr[s] for name, arr in self.par.items()}
        in_force = self.alloc[s].copy()
        x_prior, p_prior, p_post_old = self.x_prior[s], self.p_prior[s], self.p_post[s]
        window = self.window[s]
        # adaptive.py steps 1-2: a saturated domain's usage is only a bound on its demand
        adapt = self._adaptive_steps(s, p, y, x_prior, cap, throttled, in_force)
        # guard.py steps 1 and 3 (None: off, or no cap known, as in replay)
        guard = self.guard.start(s, self.guard_on[s], p, y, cap, usage_std, throttled)
        y_seen = adapt.y_seen  # what the filters are given

        # 1. noise: z(k) joins the history; W(k) by eq. (variance), W0 until T z's exist
        fresh = self.has_prev[s].copy()  # z(k) is a difference (not the first usage)
        z_hist, count = self._push_difference(s, y_seen, window)
        w = siso_w(z_hist, count, window, p["w0"], self.fixed_w[s])
        v = adapt.noise_variance(p["v"], z_hist[:, 0], fresh)  # adaptive.py step 3

        # 2. update (a censored measurement: adaptive.py's Tobit update), then x's range
        x, p_post, gain = siso_update(
            self.filter_index[s],
            x_prior,
            p_prior,
            p_post_old,
            y_seen,
            v,
            p["theta"],
            p["sigma"],
            self.equations_index[s],
        )
        x, p_post, gain = adapt.censored((x, p_post, gain), (x_prior, p_prior), y, v)
        if guard is not None:  # guard.py step 4: a pinned domain's demand >= its usage
            x = guard.bound(x, y)
        x = np.where(self.clamp[s], np.clip(x, 0.0, p["a_max"]), x)

        # 3. predict (A = I): x(k+1|k) = x(k|k), P(k+1|k) = P(k|k) + W(k)
        prediction, p_next = x, p_post + w

        # 4. allocate a(k+1), eq. (stoch4), with adaptive's headroom c and move limits
        c = adapt.headroom(p["c"], x_prior, y, prediction)
        alloc = adapt.shape(allocate(prediction, y, c, p["a_min"], p["a_max"], self.floor[s]))
        if guard is not None:  # guard.py steps 5 and 2: keep apart from pinned, probe
            alloc = guard.allocate(alloc, prediction, p)

        self.x_prior[s], self.p_prior[s], self.p_post[s] = prediction, p_next, p_post
        self.alloc[s] = alloc
        broken = ~(np.isfinite(prediction) & np.isfinite(p_next) & np.isfinite(alloc))
        if broken.any():  # an overflow: that domain starts over, its allocation unusable
            rows = np.arange(self.capacity)[s][broken]
            for slot in rows:
                self.reset(int(slot))
            alloc = alloc.copy()
            alloc[broken] = np.nan
        return _with_guard(
            StepResult(in_force, prediction, alloc, gain, c.copy(), adapt.saturated), guard
        )

    def _adaptive_steps(
        self,
        s: slice | np.ndarray,
        p: dict[str, np.ndarray],
        y: np.ndarray,
        x_prior: np.ndarray,
        cap: np.ndarray | None,
        throttled: np.ndarray | None,
        in_force: np.ndarray,
    ) -> ad.Steps | ad.Inactive:
        adaptive = self.adaptive[s]
        if not adaptive.any():
            return ad.Inactive(y)
        return ad.Steps.start(
            adaptive,
            p,
            y,
            x_prior,
            cap,
            throttled,
            in_force,
            v_window=self.v_window[s],
            v_max=self.v_max[s],
            estimate_v=self.estimate_v[s],
            error_window=self.error_window[s],
            z_center=self.z_center,
            z_mad=self.z_mad,
            e_hist=self.e_hist,
            debt=self.debt,
            rows=s,
        )

    def _push_difference(
        self, s: slice | np.ndarray, y: np.ndarray, window: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """z(k) = y(k) - y(k-1) into each row's history (newest first; `window`: the rows'
        T, as step read it); returns the rows and how many differences each has. A domain
        without a previous measurement shifts in z = 0 (its history is all zeros after
        reset, and W = W0 until it has T differences, so this is inert)."""
        has_prev = self.has_prev[s]
        z_hist = self.z_hist[s]
        z = np.where(has_prev, y - self.y_prev[s], 0.0)
        z_hist[:, 1:] = z_hist[:, :-1]
        z_hist[:, 0] = z
        count = np.minimum(self.z_count[s] + has_prev, self._tmax)
        short = np.flatnonzero(window < self._tmax)
        if len(short):  # forget what just left the longest window a domain uses
            z_hist[short, window[short]] = 0.0
        if not isinstance(s, slice):  # fancy indexing made a copy
            self.z_hist[s] = z_hist
        self.z_count[s] = count
        self.has_prev[s] = True
        self.y_prev[s] = y
        return z_hist, count


def _with_guard(result: StepResult, guard: GuardStep | None) -> StepResult:
    """The guard's state joins the step's result (saturated: adaptive's or the guard's)."""
    if guard is None:
        return result
    return StepResult(
        result.allocation_in_force,
        result.prediction,
        result.allocation,
        result.gain,
        result.c,
        result.saturated | guard.sure,
        guard.probing,
        guard.own_ratio,
    )


def _rows(slots: np.ndarray) -> slice | np.ndarray:
    """The usual case, every domain in slot order, as a slice: the step works on views."""
    m = len(slots)
    contiguous = (
        m > 0
        and slots[0] == 0
        and slots[-1] == m - 1
        and (m == 1 or bool(np.all(np.diff(slots) == 1)))
    )
    return slice(0, m) if contiguous else slots


class MimoGroup:
    """One group of n domains estimated jointly (A = C = I, V = v I), shared parameters."""

    def __init__(self, params: FilterParams, n: int) -> None:
        if n < 1:
            raise ValueError("a MIMO group needs at least one domain")
        self.params = params
        self.n = n
        # the saturation guard per member (guard.py), with the group's parameters
        self.guard = Guard(n)
        self._guard_on = np.full(n, params.guard == "probe")
        self._guard_par = {f: np.full(n, float(getattr(params, f))) for f in gd.PARAM_FIELDS}
        self.mimo_gain = gain_function(params.filter, params.equations, "mimo")
        self.reset()

    def reset(self) -> None:
        p, n = self.params, self.n
        x0 = p.initial_estimate
        self.x_prior = np.full(n, x0)
        self.p_post = p.p0 * np.eye(n)
        self.p_prior = (p.p0 + p.w0) * np.eye(n)
        self.y_prev: np.ndarray | None = None
        self.z_hist: list[np.ndarray] = []
        self.alloc = np.full(n, allocate(x0, 0.0, p.c, p.a_min, p.a_max, False))
        if hasattr(self, "guard"):
            self.guard.reset(slice(0, n))

    def process_noise(self) -> np.ndarray:
        """W(k) by eq. (covariance) over the last T difference vectors, W0 until T exist
        (and at every interval with process_noise: fixed)."""
        if self.params.process_noise == "window" and len(self.z_hist) >= self.params.window:
            return mimo_process_noise(np.asarray(self.z_hist))
        return self.params.w0 * np.eye(self.n)

    def step(
        self,
        y: np.ndarray,
        cap: np.ndarray | None = None,
        usage_std: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
    ) -> StepResult:
        """One interval; `cap`, `usage_std` and `throttled` per member, for the guard."""
        p = self.params
        y = np.asarray(y, dtype=float)
        in_force = self.alloc.copy()
        rows = slice(0, self.n)
        guard = self.guard.start(
            rows, self._guard_on, self._guard_par, y, cap, usage_std, throttled
        )

        # 1. noise
        if self.y_prev is not None:
            self.z_hist.append(y - self.y_prev)
            del self.z_hist[: -p.window]
        self.y_prev = y
        w = self.process_noise()

        # 2. update; P is symmetrised against rounding drift; then the model's range of x
        e = y - self.x_prior
        k, p_post = self.mimo_gain(self.p_prior, self.p_post, e, p.v, p.theta, p.sigma)
        p_post = 0.5 * (p_post + p_post.T)
        x = self.x_prior + k @ e
        if guard is not None:  # guard.py step 4, per member
            x = guard.bound(x, y)
        if p.clamp_state:
            x = np.clip(x, 0.0, p.a_max)

        # 3. predict (A = I): x(k+1|k) = x(k|k), P(k+1|k) = P(k|k) + W(k)
        self.x_prior, self.p_prior, self.p_post = x, p_post + w, p_post

        # 4. allocate a(k+1), eq. (stoch4)
        self.alloc = allocate(x, y, p.c, p.a_min, p.a_max, p.floor_at_usage)
        if guard is not None:  # guard.py steps 5 and 2, per member
            self.alloc = guard.allocate(self.alloc, x, self._guard_par)
        result = StepResult(
            in_force,
            x.copy(),
            self.alloc.copy(),
            np.diag(k).copy(),
            np.full(self.n, p.c),
            np.zeros(self.n, dtype=bool),
        )
        return _with_guard(result, guard)


@dataclass(frozen=True)
class BankStep:
    """Result of one interval, aligned arrays over the domains that were stepped."""

    names: tuple[str, ...]
    usage: np.ndarray
    allocation_in_force: np.ndarray
    prediction: np.ndarray
    allocation: np.ndarray
    gain: np.ndarray
    c: np.ndarray
    saturated: np.ndarray
    # the saturation guard: a probe in flight, the learned pinned ratio r (NaN: not learned)
    probing: np.ndarray | None = None
    pinned_ratio: np.ndarray | None = None

    @classmethod
    def empty(cls) -> BankStep:
        e = np.zeros(0)
        return cls((), e, e, e, e, e, e, np.zeros(0, dtype=bool))


class Estimator(Protocol):
    """What the loop needs from the filters: the DomainBank, or an experiment's oracle."""

    def step(
        self,
        names: Sequence[str],
        usage: np.ndarray,
        cap: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
        usage_std: np.ndarray | None = None,
    ) -> BankStep: ...

    def remove(self, name: str) -> None: ...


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

    def step(
        self,
        names: Sequence[str],
        usage: np.ndarray,
        cap: np.ndarray | None = None,
        throttled: np.ndarray | None = None,
        usage_std: np.ndarray | None = None,
    ) -> BankStep:
        """One interval; `cap`, `throttled` and `usage_std` as in SisoBank.step."""
        usage = np.asarray(usage, dtype=float)
        siso_idx: list[int] = []
        grouped: dict[str, dict[int, int]] = {}
        finite = np.isfinite(usage)
        for i, name in enumerate(names):
            if not finite[i]:  # not stepped: its state and allocation stay as they were
                continue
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
            cap_s, throttled_s, std_s = (_pick(a, order) for a in (cap, throttled, usage_std))
            parts.append(
                (order, self._siso.step(slots, usage[order], cap_s, throttled_s, usage_std=std_s))
            )
        for g, positions in grouped.items():
            group = self._groups[g]
            if len(positions) < group.n:
                continue
            idx = np.asarray([positions[j] for j in range(group.n)], dtype=np.int64)
            result = group.step(
                usage[idx], _pick(cap, idx), _pick(usage_std, idx), _pick(throttled, idx)
            )
            if not (np.isfinite(result.allocation).all() and np.isfinite(group.p_prior).all()):
                group.reset()  # an overflow: the group starts over, its allocations unusable
                result.allocation[:] = np.nan
            parts.append((idx, result))
        if not parts:
            return BankStep.empty()
        idx = np.concatenate([i for i, _ in parts])
        cat = lambda attr: np.concatenate([getattr(r, attr) for _, r in parts])  # noqa: E731
        return BankStep(
            tuple(names[i] for i in idx),
            usage[idx],
            cat("allocation_in_force"),
            cat("prediction"),
            cat("allocation"),
            cat("gain"),
            cat("c"),
            cat("saturated"),
            _cat_optional([r.probing for _, r in parts], [len(i) for i, _ in parts], False),
            _cat_optional([r.pinned_ratio for _, r in parts], [len(i) for i, _ in parts], np.nan),
        )


def _pick(values: np.ndarray | None, idx: np.ndarray) -> np.ndarray | None:
    return None if values is None else np.asarray(values, dtype=float)[idx]


def _cat_optional(
    arrays: Sequence[np.ndarray | None], sizes: Sequence[int], fill: float
) -> np.ndarray | None:
    """The parts' optional arrays end to end (a part without one: `fill`); None if none has."""
    if all(a is None for a in arrays):
        return None
    return np.concatenate(
        [
            np.full(n, fill) if a is None else np.asarray(a, dtype=float)
            for a, n in zip(arrays, sizes, strict=True)
        ]
    )
