"""viresad's own controller, `filter: adaptive`: pure numerics around one of the paper's filters.

The paper fixes the headroom (c = 0.8) and reads a capped domain's usage as its demand. Its
"Future Directions" ask for a headroom that follows the workload's abruptness; and a domain
at its cap shows usage = cap whatever its demand (the measurement is censored). Per
interval k, per domain (aligned arrays, percent of one pCPU):

1. saturation   s(k) = y(k) >= (1 - saturation_margin) cap(k), or, where the backend counts
                CFS throttling, throttled(k) >= throttle_threshold.
2. censoring    when s(k), y(k) is only a lower bound on demand: bank.py skips the filter's
                update, x(k|k) = max(x(k|k-1), y(k)) and P(k|k) = P(k|k-1) (nothing learnt).
3. noise V      with estimate_v, V(k) = max(v, (1.4826 MAD(z))^2 / 2) over the last v_window
                differences z = y(k) - y(k-1): the spread of y about a slowly moving level.
                MAD ignores the few large z of a step, which W of eq. (variance) still sees,
                so the gain stays near 1 across a step and drops where usage is noisy.
4. headroom     r(k) = x(k|k-1) / d(k), the largest c that would have covered interval k,
                with d(k) = y(k), or max(y(k), cap(k)) when saturated; intervals whose d(k)
                is at or below a_min need no headroom and give no r. c(k+1) is the
                target_exceedance quantile of the last error_window r's, in [c_min, c_max];
                the configured c until MIN_ERRORS r's exist.
5. allocation   eq. (stoch4) with c(k+1); then raise quickly (a saturated domain gets at least
                saturation_growth x cap(k)) and lower slowly (at least (1 - max_drop) x
                cap(k)); finally [a_min, a_max].
"""

from __future__ import annotations

import numpy as np

MIN_ERRORS = 5  # r's before the quantile replaces the configured c
MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution x this = its standard deviation
HINF_V_SHARE = 0.9  # an estimated V stays below 0.9 / theta: H-infinity needs theta V < 1


def saturated(
    usage: np.ndarray,
    cap: np.ndarray,
    margin: np.ndarray,
    throttled: np.ndarray,
    threshold: np.ndarray,
) -> np.ndarray:
    """Step 1. `throttled` is the interval's throttled share of CFS periods, NaN if unknown."""
    at_cap = usage >= (1.0 - margin) * cap
    with np.errstate(invalid="ignore"):
        throttling = np.nan_to_num(throttled, nan=0.0) >= threshold
    return at_cap | throttling


def row_quantile(values: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the q-quantile (linear interpolation) of the row's non-NaN values, and their
    count; rows without values give NaN. `q` has one entry per row."""
    ordered = np.sort(values, axis=1)  # NaN sorts last
    count = np.count_nonzero(~np.isnan(values), axis=1)
    pos = q * np.maximum(count - 1, 0)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, np.maximum(count - 1, 0))
    rows = np.arange(len(values))
    frac = pos - lo
    with np.errstate(invalid="ignore"):
        out = ordered[rows, lo] * (1.0 - frac) + ordered[rows, hi] * frac
    return np.where(count > 0, out, np.nan), count


def robust_noise_variance(
    z_newest_first: np.ndarray, available: np.ndarray, v_window: np.ndarray, v_floor: np.ndarray
) -> np.ndarray:
    """Step 3: V from the median absolute deviation of the last v_window differences.

    For y = level + e with e i.i.d., z = e(k) - e(k-1) has variance 2 var(e), hence the / 2.
    `available` is how many differences each row has; fewer than 3 gives `v_floor`.
    """
    n = np.minimum(available, v_window)
    cols = np.arange(z_newest_first.shape[1])[None, :]
    z = np.where(cols < n[:, None], z_newest_first, np.nan)
    half = np.full(len(z), 0.5)
    median, _ = row_quantile(z, half)
    mad, _ = row_quantile(np.abs(z - median[:, None]), half)
    v_hat = (MAD_TO_SIGMA * mad) ** 2 / 2.0
    return np.where(n >= 3, np.maximum(v_floor, np.nan_to_num(v_hat, nan=0.0)), v_floor)


def needed_c(
    prior: np.ndarray, usage: np.ndarray, cap: np.ndarray, is_saturated: np.ndarray,
    a_min: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """Step 4's r(k); NaN where the interval's demand bound is within a_min."""
    demand = np.where(is_saturated, np.maximum(usage, cap), usage)
    with np.errstate(all="ignore"):
        r = prior / demand
    return np.where(demand > a_min, r, np.nan)


def choose_c(
    r_newest_first: np.ndarray,
    error_window: np.ndarray,
    target: np.ndarray,
    c_default: np.ndarray,
    c_min: np.ndarray,
    c_max: np.ndarray,
) -> np.ndarray:
    """Step 4's c(k+1) from each row's last error_window r's (NaN = no r that interval)."""
    cols = np.arange(r_newest_first.shape[1])[None, :]
    r = np.where(cols < error_window[:, None], r_newest_first, np.nan)
    quantile, count = row_quantile(r, target)
    c = np.where(count >= MIN_ERRORS, quantile, c_default)
    return np.clip(c, c_min, c_max)


def shape_allocation(
    base: np.ndarray,
    cap: np.ndarray,
    is_saturated: np.ndarray,
    growth: np.ndarray,
    max_drop: np.ndarray,
    a_min: np.ndarray,
    a_max: np.ndarray,
) -> np.ndarray:
    """Step 5 after eq. (stoch4): raise quickly when saturated, lower slowly, then bound."""
    alloc = np.where(is_saturated, np.maximum(base, growth * cap), base)
    alloc = np.maximum(alloc, (1.0 - max_drop) * cap)
    return np.minimum(np.maximum(alloc, a_min), a_max)
