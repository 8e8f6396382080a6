"""The allocation rule, eq. (stoch4), and cap validation. Pure numerics, no side effects."""

from __future__ import annotations

import numpy as np


def allocate(
    prediction: np.ndarray,
    last_usage: np.ndarray,
    c: np.ndarray,
    a_min: np.ndarray,
    a_max: np.ndarray,
    floor_at_usage: np.ndarray,
) -> np.ndarray:
    """a(k+1) = min(max(x(k+1|k) / c, a_min), a_max), eq. (stoch4) with 1 + h = 1/c.

    With `floor_at_usage` (the authors' code), the allocation is also never below the usage
    just measured, still capped at a_max. All arguments broadcast; units percent of one pCPU.
    """
    alloc = np.minimum(np.maximum(prediction / c, a_min), a_max)
    floored = np.minimum(np.maximum(alloc, last_usage), a_max)
    return np.where(floor_at_usage, floored, alloc)


def cap_problem(cap: object, a_min: float, a_max: float, max_vcpus: int) -> str | None:
    """Why `cap` must not be written to the hypervisor, or None when it is safe.

    A Xen cap is an integer percent of one pCPU; 0 means "uncapped" and xl parses -c with
    strtol, so anything but a positive int inside [a_min, a_max] and 100 * max_vcpus is refused.
    """
    if isinstance(cap, bool) or not isinstance(cap, int):
        return f"cap {cap!r} is not an integer"
    if cap <= 0:
        return f"cap {cap} would remove the cap (0) or be ignored (negative)"
    if cap > 100 * max_vcpus:
        return f"cap {cap} exceeds 100 x {max_vcpus} vCPUs"
    if not (np.ceil(a_min) <= cap <= np.floor(a_max)):
        return f"cap {cap} outside [a_min, a_max] = [{a_min:g}, {a_max:g}]"
    return None


def to_cap(allocation_pct: float, a_min: float, a_max: float) -> int:
    """Round an allocation to the integer cap Xen takes, staying inside [a_min, a_max]."""
    lo, hi = int(np.ceil(a_min)), int(np.floor(a_max))
    return int(min(max(round(allocation_pct), lo), hi))
