"""Controller parameters (the paper's defaults) and the checks that keep each filter defined."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

PAPER_FILTERS = ("kalman", "hinf", "mcckf", "last")
ADAPTIVE = "adaptive"
FILTERS = (*PAPER_FILTERS, ADAPTIVE)


@dataclass(frozen=True)
class FilterParams:
    """Parameters of one SISO domain or one MIMO group. Units: percent of one pCPU.

    Defaults are the paper's (Section "Performance Evaluation"): P0 = 10, W0 = 4, V = 1,
    T = 5, theta = 0.7, sigma = 100, c = 0.8 (headroom 1/c - 1 = 25 %), a_min = 20,
    a_max = 100.
    """

    filter: str = "mcckf"
    p0: float = 10.0  # initial error covariance P(0|0), %^2
    w0: float = 4.0  # process noise W used until `window` differences exist, %^2
    v: float = 1.0  # measurement noise V, %^2
    window: int = 5  # T, intervals in the process-noise sliding window
    theta: float = 0.7  # H-infinity performance bound (J < 1/theta)
    sigma: float = 100.0  # MCC-KF Gaussian kernel size, %
    c: float = 0.8  # allocation = prediction / c
    a_min: float = 20.0  # lowest allocation, %
    a_max: float = 100.0  # highest allocation, %
    x0: float | None = None  # initial estimate; None means a_max (first allocation = a_max)
    clamp_state: bool = True  # keep the posterior estimate in [0, a_max] (the model's x range)
    floor_at_usage: bool = False  # never allocate below the usage just measured (authors' code)
    # --- filter: adaptive only (viresad's controller, adaptive.py; ignored by the others) ---
    predictor: str = "kalman"  # the paper's filter that predicts; adaptive sets c around it
    estimate_v: bool = True  # V from the recent spread of usage (robust), never below `v`
    v_window: int = 24  # intervals of differences behind the V estimate
    target_exceedance: float = 0.05  # wanted fraction of intervals whose usage hits the cap
    error_window: int = 24  # intervals of prediction errors behind the choice of c
    c_min: float = 0.5  # most headroom: allocation <= prediction / c_min
    c_max: float = 0.85  # least headroom: allocation >= prediction / c_max
    saturation_margin: float = 0.1  # usage >= (1 - margin) * cap counts as saturated
    throttle_threshold: float = 0.5  # cgroup: throttled share of CFS periods => saturated
    saturation_growth: float = 1.5  # a saturated domain's next cap >= growth * cap in force
    max_drop: float = 0.5  # a cap falls by at most this fraction per interval

    @property
    def predicting(self) -> str:
        """The paper's filter that runs the prediction (itself, or adaptive's predictor)."""
        return self.predictor if self.filter == ADAPTIVE else self.filter

    @property
    def initial_estimate(self) -> float:
        return self.a_max if self.x0 is None else self.x0

    def with_overrides(self, overrides: dict[str, Any]) -> FilterParams:
        return replace(self, **overrides)

    def problems(self) -> list[tuple[str, str]]:
        """(parameter, message) for every value that makes the filter undefined."""
        out: list[tuple[str, str]] = []

        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                out.append((name, f"must be a finite number > 0, got {value!r}"))

        if self.filter not in FILTERS:
            out.append(("filter", f"must be one of {', '.join(FILTERS)}, got {self.filter!r}"))
        if self.predictor not in PAPER_FILTERS:
            out.append((
                "predictor",
                f"must be one of {', '.join(PAPER_FILTERS)}, got {self.predictor!r}",
            ))  # fmt: skip
        for name in ("p0", "v", "sigma", "a_min", "a_max"):
            positive(name)
        if not (math.isfinite(self.w0) and self.w0 >= 0):
            out.append(("w0", f"must be a finite number >= 0, got {self.w0!r}"))
        if not (math.isfinite(self.theta) and self.theta >= 0):
            out.append(("theta", f"must be a finite number >= 0, got {self.theta!r}"))
        elif self.predicting == "hinf" and self.v > 0 and self.theta >= 1.0 / self.v:
            # Condition (condition): I - theta P + P/V > 0 for every P needs theta < 1/V.
            out.append(("theta", f"must be < 1/v = {1.0 / self.v:g} for hinf, got {self.theta!r}"))
        if not (math.isfinite(self.c) and 0 < self.c <= 1):
            out.append(("c", f"must be in (0, 1], got {self.c!r}"))
        if isinstance(self.window, bool) or not isinstance(self.window, int) or self.window < 2:
            out.append(("window", f"must be an integer >= 2, got {self.window!r}"))
        if math.isfinite(self.a_min) and math.isfinite(self.a_max) and 0 < self.a_max < self.a_min:
            out.append(("a_min", f"must be <= a_max ({self.a_max:g}), got {self.a_min:g}"))
        if self.x0 is not None and not (
            math.isfinite(self.x0) and 0 <= self.x0 <= max(self.a_max, 0)
        ):
            out.append(("x0", f"must be in [0, a_max = {self.a_max:g}], got {self.x0!r}"))
        out += self._adaptive_problems()
        for name in ("clamp_state", "floor_at_usage", "estimate_v"):
            if not isinstance(getattr(self, name), bool):
                out.append((name, f"must be true or false, got {getattr(self, name)!r}"))
        return out

    def _adaptive_problems(self) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []

        def in_range(name: str, lo: float, hi: float, lo_open: bool, hi_open: bool) -> None:
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ok = ok and math.isfinite(value)
            ok = ok and (value > lo if lo_open else value >= lo)
            ok = ok and (value < hi if hi_open else value <= hi)
            if not ok:
                left, right = "(" if lo_open else "[", ")" if hi_open else "]"
                out.append((name, f"must be in {left}{lo:g}, {hi:g}{right}, got {value!r}"))

        in_range("target_exceedance", 0.0, 0.5, True, False)
        in_range("c_min", 0.0, 1.0, True, False)
        in_range("c_max", 0.0, 1.0, True, False)
        in_range("saturation_margin", 0.0, 0.5, False, True)
        in_range("throttle_threshold", 0.0, 1.0, True, False)
        in_range("saturation_growth", 1.0, 10.0, False, False)
        in_range("max_drop", 0.0, 1.0, True, False)
        if not out and self.c_min > self.c_max:
            out.append(("c_min", f"must be <= c_max ({self.c_max:g}), got {self.c_min:g}"))
        for name, lowest in (("v_window", 3), ("error_window", 5)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < lowest:
                out.append((name, f"must be an integer >= {lowest}, got {value!r}"))
        return out


@dataclass(frozen=True)
class GroupSpec:
    """A MIMO group: domains estimated jointly with one set of parameters."""

    name: str
    domains: tuple[str, ...]
    params: FilterParams
