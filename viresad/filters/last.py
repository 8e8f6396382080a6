"""The naive baseline `allocation = last usage / c`, as a filter: K = 1, estimate = measurement.

Not one of the paper's filters, but with V = 1 and usage noise of several %^2 all three have
gains near 1, so it belongs in every comparison (docs/paper-notes.md). P keeps its previous
posterior value, so that P- = P + W stays bounded and still reports the current process noise.
"""

from __future__ import annotations

import numpy as np


def siso_gain(
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    innovation: np.ndarray,
    v: np.ndarray,
    theta: np.ndarray,
    sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) for a bank of SISO domains: K = 1, P(k|k) = P(k-1|k-1)."""
    return np.ones_like(p_prior), p_post_old.copy()


def mimo_gain(
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    innovation: np.ndarray,
    v: float,
    theta: float,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) for one MIMO group: K = I, P(k|k) = P(k-1|k-1)."""
    return np.eye(len(innovation)), p_post_old
