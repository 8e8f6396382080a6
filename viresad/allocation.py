"""The allocation rule, eq. (stoch4). Pure numerics, no side effects (caps.py rounds and
validates the allocations into the caps that are written)."""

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
