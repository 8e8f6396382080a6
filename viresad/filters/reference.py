"""One domain, plain Python, line by line as Algorithm 1: the executable specification.

`filter: adaptive` follows the five steps in adaptive.py's docstring around its predictor.
`equations: code` and `process_noise: fixed` as in hinf.py, mcckf.py and noise.py.

Not used by the daemon. Tests check the vectorised bank against it, and the benchmark
measures the bank's speed-up over a loop of these.
"""

from __future__ import annotations

import math
from dataclasses import replace

from viresad.filters.adaptive import (
    CREDIT,
    DEBT,
    HINF_V_SHARE,
    MAD_TO_SIGMA,
    MIN_ERRORS,
    MIN_SPREAD_PCT,
    SPREAD_RATE,
    censored_moments,
    mad_floor,
)
from viresad.params import ADAPTIVE, FilterParams


def _quantile(values: list[float], q: float) -> float:
    """Linear-interpolation quantile of a non-empty list (numpy's default method)."""
    ordered = sorted(values)
    pos = q * (len(ordered) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] * (1 - (pos - lo)) + ordered[hi] * (pos - lo)


def _sign(x: float) -> float:
    return (x > 0) - (x < 0)


class ScalarFilter:
    def __init__(self, params: FilterParams) -> None:
        self.p = params
        self.x = params.initial_estimate  # x(k|k)
        self.P = params.p0  # P(k|k)
        self.x_prior = self.x  # x(k+1|k)
        self.P_prior = params.p0 + params.w0  # P(k+1|k)
        self.y_prev: float | None = None
        self.z: list[float] = []
        self.gain = 0.0
        self.allocation = min(max(self.x_prior / params.c, params.a_min), params.a_max)
        self.e: list[float] = []  # adaptive: e(k) = y(k) - x(k|k-1), newest first
        self.debt = 0.0  # adaptive: D(k)
        self.z_center = 0.0  # adaptive: m(k), the tracked median of z
        self.mad_floor = float(mad_floor(params.v))
        self.mad = self.mad_floor  # adaptive: MAD(k), the tracked MAD of z
        self.c = params.c
        self.saturated = False

    def step(
        self, y: float, cap: float | None = None, throttled: float | None = None
    ) -> tuple[float, float]:
        """Consume y(k) (the cap in force and the throttled share, for adaptive); return
        (x(k+1|k), a(k+1))."""
        p = self.p
        adaptive = p.filter == ADAPTIVE
        known = cap is not None and math.isfinite(cap)
        in_force = self.allocation
        cap = cap if known else in_force
        sat = adaptive and (
            (known and y >= (1 - p.saturation_margin) * cap)
            or (throttled is not None and throttled >= p.throttle_threshold)
        )
        y_demand = y
        if sat:  # a lower bound: what was seen, or what was already believed
            y = max(y, self.x_prior)
        # 1. noise, eq. (variance)
        if self.y_prev is not None:
            z = y - self.y_prev
            self.z.append(z)
            self.z = self.z[-p.window :]
            if adaptive and p.estimate_v:  # step 3: the tracked median and MAD move
                eta = SPREAD_RATE / p.v_window
                deviation = abs(z - self.z_center)
                self.z_center += eta * self.mad * _sign(z - self.z_center)
                self.mad = max(
                    self.mad * math.exp(eta * _sign(deviation - self.mad)), self.mad_floor
                )
        if len(self.z) >= p.window and p.process_noise == "window":
            t = p.window
            zw = self.z[-t:]
            mean = sum(zw) / t
            mean_sq = sum(z * z for z in zw) / t
            w = max(mean_sq - mean * mean, 0.0) / t
        else:
            w = p.w0
        pp, v = self.P_prior, p.v
        if adaptive and p.estimate_v:
            v = max(p.v, (MAD_TO_SIGMA * self.mad) ** 2 / 2)
            if p.predictor == "hinf" and p.theta > 0:
                v = max(p.v, min(v, HINF_V_SHARE / p.theta))
        # 2. update
        kind = p.predicting
        code = p.equations == "code"
        if sat:  # censored: adaptive.py step 2's Tobit update on demand >= y_demand
            k = 0.0
            x_tobit, big_p = (float(m) for m in censored_moments(self.x_prior, pp, v, y_demand))
        elif kind == "kalman":
            k = pp / (pp + v)
            big_p = (1 - k) * pp
        elif kind == "hinf":
            # printed: 1 - theta P- + P-/V; the authors' code: 1 - theta + P-/V
            d = 1 - p.theta * (1.0 if code else pp) + pp / v
            k = pp / (v * d)
            big_p = pp / d
        elif kind == "mcckf":
            # printed: the kernel at the residual; the authors' code: sigma = |e|, L = e^-1/2
            e2 = (y - self.x_prior) ** 2 / v
            big_l = math.exp(-0.5) if code else math.exp(-e2 / (2 * p.sigma**2))
            k = big_l * pp / (v + big_l * pp)
            big_p = (1 - k) ** 2 * pp + k * k * v
        else:  # last
            k = 1.0
            big_p = self.P
        x = x_tobit if sat else self.x_prior + k * (y - self.x_prior)
        if p.clamp_state:
            x = min(max(x, 0.0), p.a_max)
        # headroom (adaptive steps 4-5), from the error of the prediction made for this interval
        c = p.c
        if adaptive:
            over = sat if known else y_demand > in_force
            self.debt = min(max(self.debt + over - p.target_exceedance, -CREDIT), DEBT)
            self.e = [y_demand - self.x_prior, *self.e][: p.error_window]
            if len(self.e) >= MIN_ERRORS:
                q = _quantile(self.e, 1 - p.target_exceedance)
                spread = max(_quantile(self.e, 0.75) - _quantile(self.e, 0.25), MIN_SPREAD_PCT)
                wanted = x + q + p.calibration_gain * spread * self.debt
                c = x / wanted if wanted > 0 and x > 0 else p.c_max
            c = min(max(c, p.c_min), p.c_max)
        # 3. predict
        self.x, self.P, self.gain = x, big_p, k
        self.x_prior, self.P_prior = x, big_p + w
        # 4. allocate, eq. (stoch4)
        a = min(max(self.x_prior / c, p.a_min), p.a_max)
        if p.floor_at_usage:
            a = min(max(a, y_demand), p.a_max)
        if adaptive:  # adaptive step 5: raise quickly, lower slowly
            if sat:
                a = max(a, p.saturation_growth * cap)
            if len(self.e) >= MIN_ERRORS:  # the slow fall from a cap it chose
                a = max(a, (1 - p.max_drop) * cap)
            a = min(max(a, p.a_min), p.a_max)
        self.allocation, self.c, self.saturated = a, c, sat
        self.y_prev = y
        return self.x_prior, a


def steady_state_gain(params: FilterParams, w: float, steps: int = 2000) -> float:
    """K at the fixed point of `params`' filter with W(k) = w at every interval (the
    process_noise: fixed recursion), fed its own estimate (innovation 0, so MCC-KF's printed
    kernel is L = 1)."""
    f = ScalarFilter(replace(params, w0=w, process_noise="fixed"))
    for _ in range(steps):
        f.step(f.x_prior)
    return f.gain


# W of the table: the authors' fixed W = c^2 Q = 2.56, and the 10th, 50th and 90th percentiles
# of eq. (variance)'s W (T = 5) over ../shared/data/viresa-rubis/uncapped-*.csv
GAIN_TABLE_W = (("2.56 (authors' fixed)", 2.56), ("1.2 (p10)", 1.2), ("4.5 (p50)", 4.5))
GAIN_TABLE_W += (("19 (p90)", 19.0),)


def gain_table() -> str:
    """docs/paper-notes.md's table of steady-state gains per filter x equations x W, with the
    paper's V = 1, theta = 0.7, sigma = 100 (`python -m viresad.filters.reference`)."""
    head = "| filter | equations | " + " | ".join(f"W = {label}" for label, _ in GAIN_TABLE_W)
    lines = [head + " |", "|---|---|" + "---:|" * len(GAIN_TABLE_W)]
    for name in ("kalman", "hinf", "mcckf"):
        for equations in ("printed", "code"):
            p = FilterParams(filter=name, equations=equations, v=1.0, theta=0.7, sigma=100.0)
            gains = " | ".join(f"{steady_state_gain(p, w):.4f}" for _, w in GAIN_TABLE_W)
            lines.append(f"| {name} | {equations} | {gains} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(gain_table())
