"""H-infinity filter, eq. (controller_equations)-(P), and its SISO form, printed and as coded.

`equations: printed` (siso_gain): the SISO update phase after eq. (covar_prior_hinf_SISO) as
printed: d = 1 - theta P- + P-/V, K = P-/(V d), P = P-/d. K exceeds 1 whenever theta P- > 1
(the estimate overshoots the measurement); the bank's clamp_state keeps x in [0, a_max].
`equations: code` (siso_gain_code): the authors' SISO code (ViResA estimators.py, hinf_siso)
leaves theta unmultiplied by P-: d = 1 - theta + P-/V, a Kalman filter with V scaled by
1 - theta whose gain stays below 1 (docs/paper-notes.md, "Printed and code equations").
Their MIMO code multiplies theta by P- as printed, so mimo_gain_code is mimo_gain.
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


def siso_gain_code(
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    innovation: np.ndarray,
    v: np.ndarray,
    theta: np.ndarray,
    sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) of the authors' SISO code, for a bank of SISO domains."""
    # d = 1 - theta + P- V^-1: the code's bracket, theta not multiplied by P-
    d = 1.0 - theta + p_prior / v
    # K = P- / (V d),  P = P- / d, as in the printed form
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


# The authors' MIMO code (hinf_mimo) computes [I - theta P- + C' V^-1 C P-]^-1 as printed.
mimo_gain_code = mimo_gain
