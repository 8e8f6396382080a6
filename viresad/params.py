"""Controller parameters, each declared once, and the rules that keep each filter defined.

Every field of `FilterParams` is declared with `viresad.declare.setting`: default (the
paper's), help, unit and allowed range. The config loader, the `replay` flags,
docs/configuration.md and the comments of config/host.yaml are derived from (or tested
against) these declarations; the rules between parameters are `FilterParams.problems`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from viresad.declare import check, setting
from viresad.filters import PAPER_FILTERS

ADAPTIVE = "adaptive"
FILTERS = (*PAPER_FILTERS, ADAPTIVE)

# MIMO groups use the paper's MIMO H-infinity bound unless the group sets theta itself.
GROUP_DEFAULT_THETA = 0.1
ADAPTIVE_IN_GROUP = (
    "adaptive is per domain (SISO) only; give a MIMO group one of the paper's filters"
)
# equations: the paper's printed filter equations, or the authors' code (filters/hinf.py,
# mcckf.py); process_noise: W(k) from the sliding window, or W0 held fixed (filters/noise.py)
EQUATIONS = ("printed", "code")
PROCESS_NOISE = ("window", "fixed")
# filters whose authors' MIMO code form is not known (filters/mcckf.py): refused in a group
NO_MIMO_CODE_FORM = ("mcckf",)

_SHARE: dict[str, Any] = {"minimum": 0.0, "maximum": 1.0, "min_open": True}
# Upper bounds: far above any host, low enough that nothing later overflows a float or an
# allocation (a variance is squared at most once; a window is an array column per domain).
MAX_ALLOCATION_PCT = 100.0 * 4096  # 4096 vCPUs, Xen's most for one domain
MAX_VARIANCE = 1e9  # %^2: a standard deviation of 31623 %; its square stays far from inf
MAX_WINDOW = 1000  # intervals: 83 minutes at 5 s
_VARIANCE: dict[str, Any] = {"minimum": 0.0, "maximum": MAX_VARIANCE, "min_open": True}
_PCT: dict[str, Any] = {"minimum": 0.0, "maximum": MAX_ALLOCATION_PCT, "min_open": True}


@dataclass(frozen=True)
class FilterParams:
    """Parameters of one SISO domain or one MIMO group. Units: percent of one pCPU.

    Defaults are the paper's (Section "Performance Evaluation"): P0 = 10, W0 = 4, V = 1,
    T = 5, theta = 0.7, sigma = 100, c = 0.8 (headroom 1/c - 1 = 25 %), a_min = 20,
    a_max = 100.
    """

    filter: str = setting(
        "mcckf",
        "the paper's filter that predicts usage, or adaptive (viresad's own)",
        choices=FILTERS,
    )
    p0: float = setting(10.0, "initial error covariance P(0|0)", unit="%^2", **_VARIANCE)
    w0: float = setting(
        4.0,
        "process noise W used until `window` differences exist",
        unit="%^2",
        minimum=0.0,
        maximum=MAX_VARIANCE,
    )
    v: float = setting(1.0, "measurement noise V", unit="%^2", **_VARIANCE)
    window: int = setting(
        5,
        "T, the length of the process-noise sliding window",
        unit="intervals",
        minimum=2,
        maximum=MAX_WINDOW,
    )
    theta: float = setting(
        0.7, "H-infinity bound (J < 1/theta); < 1/v when hinf predicts", minimum=0.0, maximum=1e6
    )
    sigma: float = setting(
        100.0, "MCC-KF Gaussian kernel size", unit="%", minimum=0.0, maximum=1e6, min_open=True
    )
    c: float = setting(0.8, "allocation = prediction / c (0.8: 25 % headroom)", **_SHARE)
    a_min: float = setting(20.0, "lowest allocation, at most a_max", unit="%", **_PCT)
    a_max: float = setting(
        100.0,
        "highest allocation (never above 100 x the domain's vCPUs either)",
        unit="%",
        **_PCT,
    )
    x0: float | None = setting(
        None,
        "initial estimate, at most a_max; null: a_max (first cap = a_max)",
        unit="%",
        minimum=0.0,
        maximum=MAX_ALLOCATION_PCT,
    )
    clamp_state: bool = setting(True, "keep the posterior estimate in [0, a_max]")
    floor_at_usage: bool = setting(
        False, "never allocate below the usage just measured (authors' code)"
    )
    # --- filter: adaptive only (viresad's controller, adaptive.py; ignored by the others) ---
    predictor: str = setting(
        "kalman", "adaptive: the paper's filter that predicts", choices=PAPER_FILTERS
    )
    estimate_v: bool = setting(True, "adaptive: V from the recent spread of usage, never below `v`")
    v_window: int = setting(
        24,
        "adaptive: memory of the online V estimate (its step: 2 / v_window)",
        unit="intervals",
        minimum=3,
        maximum=MAX_WINDOW,
    )
    target_exceedance: float = setting(
        0.05,
        "adaptive: wanted share of intervals whose usage exceeds the allocation",
        minimum=0.0,
        maximum=0.5,
        min_open=True,
    )
    error_window: int = setting(
        48,
        "adaptive: prediction errors behind the headroom (their 1 - target quantile)",
        unit="intervals",
        minimum=5,
        maximum=MAX_WINDOW,
    )
    calibration_gain: float = setting(
        1.0,
        "adaptive: headroom added per exceedance beyond the target, in interquartile ranges "
        "of the errors (0: the window's quantile alone)",
        minimum=0.0,
        maximum=100.0,
    )
    c_min: float = setting(
        0.1, "adaptive: most headroom, allocation <= prediction / c_min; <= c_max", **_SHARE
    )
    c_max: float = setting(
        1.0, "adaptive: least headroom, allocation >= prediction / c_max", **_SHARE
    )
    saturation_margin: float = setting(
        0.1,
        "adaptive: usage >= (1 - margin) x cap counts as saturated",
        minimum=0.0,
        maximum=0.5,
        max_open=True,
    )
    throttle_threshold: float = setting(
        0.5, "adaptive, cgroup backend: throttled share of CFS periods => saturated", **_SHARE
    )
    saturation_growth: float = setting(
        1.5,
        "adaptive: a saturated domain's next cap >= growth x cap in force",
        minimum=1.0,
        maximum=10.0,
    )
    max_drop: float = setting(
        0.5,
        "adaptive: a cap falls by at most this share of itself per interval (once 5 errors "
        "exist: the first caps fall to the predictor's x / c at once)",
        **_SHARE,
    )
    equations: str = setting(
        "printed",
        "the filters' equations as printed in the paper, or as in the authors' code",
        choices=EQUATIONS,
    )
    process_noise: str = setting(
        "window",
        "W(k) from the last `window` usage differences, or fixed: W = w0 at every interval",
        choices=PROCESS_NOISE,
    )
    # --- the saturation guard (filters/guard.py), every filter ---
    guard: str = setting(
        "probe",
        "probe: raise the cap of a domain pinned at it until usage stops following; off: the "
        "paper's filters exactly",
        choices=("probe", "off"),
    )
    guard_min_ratio: float = setting(
        0.65,
        "guard: usage / cap at or above this share can count as pinned (tracking the cap, or "
        "flat samples until r is learned)",
        **_SHARE,
    )
    guard_margin: float = setting(
        0.05,
        "guard: usage >= (1 - margin) x cap is pinned; a probe is followed when usage rises by "
        "margin x the old cap",
        minimum=0.0,
        maximum=0.5,
        max_open=True,
    )
    guard_flat: float = setting(
        0.05,
        "guard: 1-s samples with a std-dev <= min(this, 0.002) x cap, two intervals running, "
        "count as pinned",
        minimum=0.0,
        maximum=1.0,
    )
    guard_growth: float = setting(
        1.5, "guard: a probe's next cap >= growth x the cap in force", minimum=1.05, maximum=10.0
    )
    guard_reflex_polls: int = setting(
        0,
        "guard: 1-s polls running at the cap after which the cap rises by guard_growth at "
        "once, within the interval (0, the default: only at the interval's end; reflex.py)",
        unit="polls",
        minimum=0,
        maximum=60,
    )

    @property
    def predicting(self) -> str:
        """The paper's filter that runs the prediction (itself, or adaptive's predictor)."""
        return self.predictor if self.filter == ADAPTIVE else self.filter

    @property
    def initial_estimate(self) -> float:
        return self.a_max if self.x0 is None else self.x0

    def problems(self, grouped: bool = False) -> list[tuple[str, str]]:
        """(parameter, message) for every value that makes the filter undefined: each
        field's declared type and range, then the rules between fields. `grouped`: the
        parameters of a MIMO group, which adaptive cannot run."""
        out = [(f.name, m) for f in fields(self) if (m := check(f, getattr(self, f.name)))]
        bad = {name for name, _ in out}

        def valid(*names: str) -> bool:
            return not bad.intersection(names)

        if self.predicting == "hinf" and valid("theta", "v", "equations"):
            # Condition (condition): I - theta P + P/V > 0 for every P needs theta < 1/V;
            # the code's bracket 1 - theta + P/V needs theta < 1.
            if self.equations == "code":
                limit, text = 1.0, "1 for hinf with equations: code"
            else:
                limit, text = 1.0 / self.v, f"1/v = {1.0 / self.v:g} for hinf"
            if self.theta >= limit:
                out.append(("theta", f"must be < {text}, got {self.theta!r}"))
        if valid("a_min", "a_max") and self.a_min > self.a_max:
            out.append(("a_min", f"must be <= a_max ({self.a_max:g}), got {self.a_min:g}"))
        if valid("x0", "a_max") and self.x0 is not None and self.x0 > self.a_max:
            out.append(("x0", f"must be in [0, a_max = {self.a_max:g}], got {self.x0!r}"))
        if valid("c_min", "c_max") and self.c_min > self.c_max:
            out.append(("c_min", f"must be <= c_max ({self.c_max:g}), got {self.c_min:g}"))
        if grouped and self.filter == ADAPTIVE:
            out.append(("filter", ADAPTIVE_IN_GROUP))
        if grouped and self.equations == "code" and self.filter in NO_MIMO_CODE_FORM:
            out.append(
                (
                    "equations",
                    f"code has no MIMO form for {self.filter} (the authors' MIMO code is "
                    "not known); use printed in a group",
                )
            )
        return out


def group_params(base: FilterParams, overrides: Mapping[str, Any]) -> FilterParams:
    """A MIMO group's parameters: `base` with the group's own values, and theta =
    GROUP_DEFAULT_THETA unless the group sets it. Check them with problems(grouped=True)."""
    theta = {} if "theta" in overrides else {"theta": GROUP_DEFAULT_THETA}
    return replace(base, **{**theta, **overrides})


@dataclass(frozen=True)
class GroupSpec:
    """A MIMO group: domains estimated jointly with one set of parameters."""

    name: str
    domains: tuple[str, ...]
    params: FilterParams
