"""viresad's own controller, `filter: adaptive`: pure numerics around one of the paper's filters.

The paper fixes the headroom (c = 0.8) and reads a capped domain's usage as its demand. Its
"Future Directions" ask for a headroom that follows the workload's abruptness; and a domain
at its cap shows usage = cap whatever its demand (the measurement is censored). Per
interval k, per domain (aligned arrays, percent of one pCPU):

1. saturation   s(k) = y(k) >= (1 - saturation_margin) cap(k) where a cap was in force, or,
                where the backend counts CFS throttling, throttled(k) >= throttle_threshold
                (without a cap, as in the replay of an uncapped trace, y(k) is the demand).
2. censoring    when s(k), y(k) is only a lower bound on demand: the measurement z = x + noise
                is known only as z >= y(k), and the update is the Tobit one (the moments of
                x given z >= y(k), x ~ N(x(k|k-1), P(k|k-1)), noise ~ N(0, V(k))):
                  S = P(k|k-1) + V(k),  alpha = (y(k) - x(k|k-1)) / sqrt(S),
                  lambda = phi(alpha) / (1 - Phi(alpha))   (the inverse Mills ratio),
                  x(k|k) = x(k|k-1) + P(k|k-1) lambda / sqrt(S),
                  P(k|k) = P(k|k-1) - P(k|k-1)^2 lambda (lambda - alpha) / S,
                so a pin near the estimate raises it (by 0.8 P / sqrt(S) at alpha = 0), one
                far below teaches nothing (lambda -> 0), and one far above moves it about as
                an update to y(k) would (Allik et al. 2016, the Tobit Kalman filter, one
                censored measurement). The noise history (step 3, eq. (variance)) is fed
                max(x(k|k-1), y(k)), a bound on demand.
3. noise V      with estimate_v, V(k) = max(v, (1.4826 MAD(k))^2 / 2), MAD(k) the median
                absolute deviation of the differences z = y(k) - y(k-1), tracked online: the
                spread of y about a slowly moving level. With eta = 2 / v_window,
                  d(k) = |z(k) - m(k-1)|,   m(k) = m(k-1) + eta MAD(k-1) sign(z(k) - m(k-1)),
                  MAD(k) = max(MAD(k-1) exp(eta sign(d(k) - MAD(k-1))), MAD_floor(v)),
                from m = 0 and the MAD at which V = v (the frugal streaming median, Ma,
                Muthukrishnan & Sandler 2013, on a log scale for the MAD). A step's one large
                z moves the MAD by e^eta only, while W of eq. (variance) still sees it, so
                the gain stays near 1 across a step and drops where usage is noisy; its
                cost is O(1) per domain, where a window's median needs a sort.
4. headroom     conformal, additive: e(k) = y(k) - x(k|k-1), the error of the prediction made
                for interval k (a lower bound when saturated), joins the last error_window
                e's; an exceedance is usage above the allocation in force (where the cap is
                known: the saturation test, as the usage cannot pass the cap). The debt
                D(k) = clip(D(k-1) + exceeded(k) - p, -CREDIT, DEBT), p = target_exceedance,
                is the integral of the realised minus the wanted exceedance (adaptive
                conformal inference's feedback, Gibbs & Candes 2021, in its quantile-tracking
                form). The headroom is
                  q(k+1) = Q_{1-p}(e) + calibration_gain x IQR(e) x D(k),
                the (1 - p) quantile of the window, moved by the debt in units of the
                window's interquartile range (at least MIN_SPREAD_PCT).
5. allocation   x(k+1|k) + q(k+1) within [x(k+1|k) / c_max, x(k+1|k) / c_min], given to eq.
                (stoch4) as c(k+1) = x(k+1|k) / that (the configured c until MIN_ERRORS
                e's exist); then raise quickly (a saturated domain gets at least
                saturation_growth x cap(k)) and lower slowly (at least (1 - max_drop) x
                cap(k), once MIN_ERRORS e's exist: before, the cap in force is no choice
                of the controller's, a_max or what the host had, and the first
                allocations fall to the paper's x / c at once); finally [a_min, a_max].
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from viresad.filters.history import History
from viresad.params import FilterParams

# step 2's arrays: the filter's update (x(k|k), P(k|k), K(k)) and the prior (x(k|k-1), P(k|k-1))
Update = tuple[np.ndarray, np.ndarray, np.ndarray]
Prior = tuple[np.ndarray, np.ndarray]

MIN_ERRORS = 5  # errors before the quantile replaces the configured c
MIN_SPREAD_PCT = 1.0  # the debt's unit: an IQR of at least 1 % (integer-percent traces)
# The debt's range, in exceedances: a domain below its target (at a_min, idle) saves at most
# CREDIT exceedances to spend later; one above it (demand past a_max) owes at most DEBT.
CREDIT = 1.0
DEBT = 5.0
MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution x this = its standard deviation
SPREAD_RATE = 2.0  # step 3: eta = SPREAD_RATE / v_window, a factor e^2 per v_window
MIN_MAD_PCT = 0.01  # step 3: a tracked MAD never falls below this, so it can grow again
HINF_V_SHARE = 0.9  # an estimated V stays below 0.9 / theta: H-infinity needs theta V < 1
MILLS_ASYMPTOTIC = 30.0  # step 2: beyond this alpha the inverse Mills ratio by its series


def saturated(
    usage: np.ndarray,
    cap: np.ndarray,
    margin: np.ndarray,
    throttled: np.ndarray,
    threshold: np.ndarray,
    cap_known: np.ndarray | bool = True,
) -> np.ndarray:
    """Step 1. `throttled` is the interval's throttled share of CFS periods, NaN if unknown.
    Without a cap in force (replay of an uncapped trace) the usage is the demand itself."""
    at_cap = cap_known & (usage >= (1.0 - margin) * cap)
    with np.errstate(invalid="ignore"):
        throttling = np.nan_to_num(throttled, nan=0.0) >= threshold
    return at_cap | throttling


def row_quantile(values: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the q-quantile (linear interpolation) of the row's non-NaN values, and their
    count; rows without values give NaN. `q` has one entry per row."""
    count = np.count_nonzero(~np.isnan(values), axis=1)
    ordered = np.sort(values, axis=1)  # NaN sorts last
    return _sorted_quantiles(ordered, count, np.asarray(q, dtype=float)[None, :])[0], count


def track_deviation(
    center: np.ndarray, mad: np.ndarray, z: np.ndarray, eta: np.ndarray, mad_floor: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step 3's online median m and median absolute deviation of the differences `z`: one
    interval's move of each, by eta (in units of the MAD for m, on a log scale for the MAD)."""
    deviation = np.abs(z - center)
    center = center + eta * mad * np.sign(z - center)
    mad = np.maximum(mad * np.exp(eta * np.sign(deviation - mad)), mad_floor)
    return center, mad


def mad_floor(v: np.ndarray | float) -> np.ndarray:
    """Step 3's least MAD: the one at which the estimate is V = v (below it V = v anyway),
    and never below MIN_MAD_PCT, so that a tracked MAD can always grow again."""
    return np.maximum(np.sqrt(2.0 * np.asarray(v, dtype=float)) / MAD_TO_SIGMA, MIN_MAD_PCT)


def noise_from_deviation(mad: np.ndarray, v: np.ndarray, v_max: np.ndarray) -> np.ndarray:
    """Step 3's V = (1.4826 MAD)^2 / 2 within [v, v_max]: for y = level + e with e i.i.d.,
    z = e(k) - e(k-1) has variance 2 var(e), hence the / 2."""
    return np.maximum(v, np.minimum((MAD_TO_SIGMA * mad) ** 2 / 2.0, v_max))


def exceeded(
    usage: np.ndarray, in_force: np.ndarray, cap_known: np.ndarray, is_saturated: np.ndarray
) -> np.ndarray:
    """Step 4's exceedance: usage above the allocation in force; where a cap was in force
    the usage cannot pass it, so there the saturation test says it."""
    return np.where(cap_known, is_saturated, usage > in_force)


def next_debt(debt: np.ndarray, was_exceeded: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Step 4's D(k): the realised minus the wanted exceedance, integrated, in [-CREDIT, DEBT]."""
    return np.clip(debt + was_exceeded - target, -CREDIT, DEBT)


def choose_c(
    e: np.ndarray,
    count: np.ndarray,
    target: np.ndarray,
    debt: np.ndarray,
    gain: np.ndarray,
    prediction: np.ndarray,
    c_default: np.ndarray,
    c_min: np.ndarray,
    c_max: np.ndarray,
) -> np.ndarray:
    """Steps 4-5: c(k+1) = x(k+1|k) / (x(k+1|k) + q(k+1)), within [c_min, c_max], from each
    row's last error_window errors `e` (NaN where there are fewer: `count` of them)."""
    levels = np.stack([1.0 - target, np.full(len(e), 0.25), np.full(len(e), 0.75)])
    quantile, low, high = _sorted_quantiles(np.sort(e, axis=1), count, levels)
    spread = np.maximum(np.nan_to_num(high - low), MIN_SPREAD_PCT)
    wanted = prediction + quantile + gain * spread * debt
    with np.errstate(divide="ignore", invalid="ignore"):
        c = prediction / wanted
    # a non-positive allocation wanted (or prediction): the least headroom
    c = np.where((wanted > 0) & (prediction > 0), c, c_max)
    c = np.where(count >= MIN_ERRORS, c, c_default)
    return np.clip(c, c_min, c_max)


def _sorted_quantiles(ordered: np.ndarray, count: np.ndarray, qs: np.ndarray) -> np.ndarray:
    """Linear-interpolation quantiles at levels qs (levels, rows) of each sorted row's first
    `count` values; NaN for a row without values."""
    if ordered.shape[1] == 0:
        return np.full(qs.shape, np.nan)
    last = np.maximum(count - 1, 0)
    pos = qs * last
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, last)
    start = np.arange(len(ordered)) * ordered.shape[1]  # each row's first in the flat array
    flat, frac = ordered.reshape(-1), pos - lo
    with np.errstate(invalid="ignore"):
        out = flat.take(start + lo) * (1.0 - frac) + flat.take(start + hi) * frac
    return np.where(count > 0, out, np.nan)


def shape_allocation(
    base: np.ndarray,
    cap: np.ndarray,
    is_saturated: np.ndarray,
    growth: np.ndarray,
    max_drop: np.ndarray,
    settled: np.ndarray,
    a_min: np.ndarray,
    a_max: np.ndarray,
) -> np.ndarray:
    """Step 5 after eq. (stoch4): raise quickly when saturated, lower slowly where
    `settled` (MIN_ERRORS errors exist), then bound."""
    alloc = np.where(is_saturated, np.maximum(base, growth * cap), base)
    alloc = np.where(settled, np.maximum(alloc, (1.0 - max_drop) * cap), alloc)
    return np.minimum(np.maximum(alloc, a_min), a_max)


_erfc = np.vectorize(math.erfc, otypes=[float])  # numpy has no erfc; only saturated rows


def inverse_mills(alpha: np.ndarray) -> np.ndarray:
    """Step 2's lambda = phi(alpha) / (1 - Phi(alpha)) of a standard normal; past MILLS_ASYMPTOTIC
    both underflow, and the series alpha + 1 / alpha - 2 / alpha^3 + 10 / alpha^5 is within
    1e-10 of it."""
    alpha = np.asarray(alpha, dtype=float)
    far = alpha > MILLS_ASYMPTOTIC
    near = np.where(far, 0.0, alpha)
    tail = 0.5 * _erfc(near / math.sqrt(2.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = np.exp(-0.5 * near * near) / math.sqrt(2.0 * math.pi) / tail
        series = alpha + 1.0 / alpha - 2.0 / alpha**3 + 10.0 / alpha**5
    return np.where(far, series, exact)


def censored_moments(
    x_prior: np.ndarray, p_prior: np.ndarray, v: np.ndarray, bound: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Step 2: the mean and variance of x given z = x + noise >= bound (Tobit)."""
    s2 = p_prior + v  # S, the measurement's variance
    s = np.sqrt(s2)
    alpha = (bound - x_prior) / s
    lam = inverse_mills(alpha)
    return x_prior + p_prior * lam / s, p_prior - p_prior**2 * lam * (lam - alpha) / s2


def v_ceiling(params: FilterParams) -> float:
    """Step 3's upper bound on an estimated V: H-infinity needs theta V < 1, eq. (condition)."""
    if params.predicting == "hinf" and params.theta > 0:
        return HINF_V_SHARE / params.theta
    return math.inf


class Inactive:
    """No stepped domain is adaptive: every hook hands its input back (the bank's fast path)."""

    def __init__(self, y: np.ndarray) -> None:
        self.saturated = np.zeros(len(y), dtype=bool)
        self.y_seen = y

    def noise_variance(self, v: np.ndarray, z: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        return v

    def censored(self, update: Update, prior: Prior, y: np.ndarray, v: np.ndarray) -> Update:
        return update

    def headroom(
        self, c: np.ndarray, x_prior: np.ndarray, y: np.ndarray, prediction: np.ndarray
    ) -> np.ndarray:
        return c

    def shape(self, alloc: np.ndarray) -> np.ndarray:
        return alloc


@dataclass(frozen=True)
class Steps:
    """Steps 1-5 for one interval of a SISO bank, where `adaptive` (arrays aligned with the
    stepped domains). The bank builds it with `start` (steps 1 and 2's bound) and calls each
    hook at its place in Algorithm 1; a hook keeps the other domains' values as they are."""

    adaptive: np.ndarray  # which stepped domains run filter: adaptive
    par: Mapping[str, np.ndarray]  # the stepped domains' parameters, by FilterParams field
    cap: np.ndarray  # the cap in force; the bank's own allocation where unknown
    cap_known: np.ndarray  # a cap was in force (the usage is censored at it)
    in_force: np.ndarray  # the bank's allocation for the interval just measured
    saturated: np.ndarray  # step 1
    y_seen: np.ndarray  # step 2: the usage the filter is given
    v_window: np.ndarray
    v_max: np.ndarray  # v_ceiling of each domain
    estimate_v: np.ndarray
    error_window: np.ndarray
    z_center: np.ndarray  # the bank's m(k) for step 3, every slot
    z_mad: np.ndarray  # the bank's MAD(k) for step 3, every slot
    e_hist: History  # the bank's e(k), every slot
    debt: np.ndarray  # the bank's D(k), every slot
    rows: slice | np.ndarray  # the stepped domains' rows of the histories and debt

    @classmethod
    def start(
        cls,
        adaptive: np.ndarray,
        par: Mapping[str, np.ndarray],
        y: np.ndarray,
        x_prior: np.ndarray,
        cap: np.ndarray | None,
        throttled: np.ndarray | None,
        in_force: np.ndarray,
        *,
        v_window: np.ndarray,
        v_max: np.ndarray,
        estimate_v: np.ndarray,
        error_window: np.ndarray,
        z_center: np.ndarray,
        z_mad: np.ndarray,
        e_hist: History,
        debt: np.ndarray,
        rows: slice | np.ndarray,
    ) -> Steps:
        """Step 1; then step 2's bound: a saturated domain's usage is a lower bound on its
        demand, what was seen, or what was already believed if more."""
        cap_now = in_force if cap is None else np.asarray(cap, dtype=float)
        known = np.isfinite(cap_now) if cap is not None else np.zeros(len(y), dtype=bool)
        cap_now = np.where(known, cap_now, in_force)
        share = np.full(len(y), np.nan) if throttled is None else np.asarray(throttled, float)
        sat = adaptive & saturated(
            y, cap_now, par["saturation_margin"], share, par["throttle_threshold"], known
        )
        y_seen = np.where(sat, np.maximum(y, x_prior), y)
        slot_state = (
            v_window,
            v_max,
            estimate_v,
            error_window,
            z_center,
            z_mad,
            e_hist,
            debt,
            rows,
        )
        return cls(adaptive, par, cap_now, known, in_force, sat, y_seen, *slot_state)

    def noise_variance(self, v: np.ndarray, z: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """Step 3: z(k) moves the tracked median and MAD where it is a difference (`fresh`:
        the domain had a usage before); V where estimate_v, from the MAD, in [v, v_max]."""
        estimating = self.adaptive & self.estimate_v
        if not estimating.any():
            return v
        center, mad = self.z_center[self.rows], self.z_mad[self.rows]
        eta = SPREAD_RATE / self.v_window
        moved_center, moved_mad = track_deviation(center, mad, z, eta, mad_floor(v))
        moving = estimating & fresh
        mad = np.where(moving, moved_mad, mad)
        self.z_center[self.rows] = np.where(moving, moved_center, center)
        self.z_mad[self.rows] = mad
        return np.where(estimating, noise_from_deviation(mad, v, self.v_max), v)

    def censored(self, update: Update, prior: Prior, y: np.ndarray, v: np.ndarray) -> Update:
        """Step 2 in place of the filter's update (x(k|k), P(k|k), K(k)) where saturated: the
        Tobit update of the prior (x(k|k-1), P(k|k-1)) on the bound z >= y(k); K(k) is
        reported as 0 (no gain on a measurement was applied)."""
        sat = self.saturated
        if not sat.any():
            return update
        (x, p_post, gain), (x_prior, p_prior) = update, prior
        rows = np.flatnonzero(sat)
        mean, var = x.copy(), p_post.copy()
        mean[rows], var[rows] = censored_moments(x_prior[rows], p_prior[rows], v[rows], y[rows])
        return mean, var, np.where(sat, 0.0, gain)

    def headroom(
        self, c: np.ndarray, x_prior: np.ndarray, y: np.ndarray, prediction: np.ndarray
    ) -> np.ndarray:
        """Steps 4-5: e(k) of the prediction made for this interval joins the history, the
        exceedance moves the debt; c(k+1) for x(k+1|k)."""
        p = self.par
        self.e_hist.push(self.rows, y - x_prior)
        errors, count = self.e_hist.window(self.rows, self.error_window)
        over = exceeded(y, self.in_force, self.cap_known, self.saturated)
        debt = next_debt(self.debt[self.rows], over, p["target_exceedance"])
        debt = np.where(self.adaptive, debt, 0.0)
        self.debt[self.rows] = debt
        chosen = choose_c(
            errors,
            count,
            p["target_exceedance"],
            debt,
            p["calibration_gain"],
            prediction,
            c,
            p["c_min"],
            p["c_max"],
        )
        return np.where(self.adaptive, chosen, c)

    def shape(self, alloc: np.ndarray) -> np.ndarray:
        """Step 5 on eq. (stoch4)'s allocation."""
        p = self.par
        growth, max_drop = p["saturation_growth"], p["max_drop"]
        settled = self.e_hist.count(self.rows) >= MIN_ERRORS
        shaped = shape_allocation(
            alloc, self.cap, self.saturated, growth, max_drop, settled, p["a_min"], p["a_max"]
        )
        return np.where(self.adaptive, shaped, alloc)
