"""Kalman filter, the baseline the paper extends (Kalyvianaki et al.), with A = C = I.

Its equations are not printed in the paper: they are MCC-KF's with L = 1, and H-infinity's with
theta = 0 (tests/unit/test_properties.py checks both limits). `equations: printed` and `code`
are the same filter: the authors' SISO code (kalman_siso, in their units a = x / c) is these
equations, so the module has no `*_gain_code` and the bank uses siso_gain / mimo_gain for both.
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
    # K = P- / (P- + V)
    k = p_prior / (p_prior + v)
    # P = (1 - K) P-
    return k, (1.0 - k) * p_prior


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
    # K = P- (P- + V)^-1; with S = P- + V symmetric, solve S K' = P-'
    k = np.linalg.solve(p_prior + v * eye, p_prior).T
    # P = (I - K) P-
    return k, (eye - k) @ p_prior
