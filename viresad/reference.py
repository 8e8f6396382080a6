"""One domain, plain Python, line by line as Algorithm 1: the executable specification.

Not used by the daemon. Tests check the vectorised bank against it, and the benchmark
measures the bank's speed-up over a loop of these.
"""

from __future__ import annotations

import math

from viresad.params import FilterParams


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

    def step(self, y: float) -> tuple[float, float]:
        """Consume y(k); return (x(k+1|k), a(k+1))."""
        p = self.p
        # 1. noise, eq. (variance)
        if self.y_prev is not None:
            self.z.append(y - self.y_prev)
            self.z = self.z[-p.window :]
        if len(self.z) >= p.window:
            t = p.window
            mean = sum(self.z) / t
            mean_sq = sum(z * z for z in self.z) / t
            w = max(mean_sq - mean * mean, 0.0) / t
        else:
            w = p.w0
        # 2. update
        pp, v = self.P_prior, p.v
        if p.filter == "kalman":
            k = pp / (pp + v)
            big_p = (1 - k) * pp
        elif p.filter == "hinf":
            d = 1 - p.theta * pp + pp / v
            k = pp / (v * d)
            big_p = pp / d
        elif p.filter == "mcckf":
            big_l = math.exp(-((y - self.x_prior) ** 2 / v) / (2 * p.sigma**2))
            k = big_l * pp / (v + big_l * pp)
            big_p = (1 - k) ** 2 * pp + k * k * v
        else:  # last
            k = 1.0
            big_p = self.P
        x = self.x_prior + k * (y - self.x_prior)
        if p.clamp_state:
            x = min(max(x, 0.0), p.a_max)
        # 3. predict
        self.x, self.P, self.gain = x, big_p, k
        self.x_prior, self.P_prior = x, big_p + w
        # 4. allocate, eq. (stoch4)
        a = min(max(self.x_prior / p.c, p.a_min), p.a_max)
        if p.floor_at_usage:
            a = min(max(a, y), p.a_max)
        self.allocation = a
        self.y_prev = y
        return self.x_prior, a
