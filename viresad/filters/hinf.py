"""H-infinity filter, eq. (controller_equations)-(P), and its SISO form (printed, with theta P-).

The SISO update phase after eq. (covar_prior_hinf_SISO) is implemented as printed:
d = 1 - theta P- + P-/V, K = P-/(V d), P = P-/d. K exceeds 1 whenever theta P- > 1 (the
estimate overshoots the measurement); the bank's clamp_state keeps x in the model's range
[0, a_max]. The authors' code left theta unmultiplied by P- (a Kalman filter with V scaled by
1 - theta); that variant is not this one (docs/paper-notes.md).
Existence, eq. (condition): I - theta P- + V^-1 P- > 0 for every P- holds when theta < 1/V.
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
    """(K(k), P(k|k)) for a bank of SISO domains."""
    # d = 1 - theta P- + P- V^-1, the bracket of the SISO update phase
    d = 1.0 - theta * p_prior + p_prior / v
    # K = P- / (V d),  P = P- / d
    return p_prior / (v * d), p_prior / d


def mimo_gain(
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    innovation: np.ndarray,
    v: float,
    theta: float,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) for one MIMO group, V = v I."""
    eye = np.eye(len(innovation))
    # M = [I - theta P- + C' V^-1 C P-]^-1, eq. (controller_equations) with C = I
    m = np.linalg.inv(eye - theta * p_prior + p_prior / v)
    # K = P- M C' V^-1, eq. (controller_equations);  P = P- M, eq. (P)
    return p_prior @ m / v, p_prior @ m
