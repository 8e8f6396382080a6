"""Maximum Correntropy Criterion Kalman filter, eq. (mcc_innov_covar_posterior)-(covar_posterior)
and its SISO form, eq. (mcc_innov_covar_posterior_siso)-(covar_posterior_siso).

L's denominator G_sigma(||x(k|k-1) - A x(k-1|k-1)||) is G_sigma(0) = 1 by construction, and
||e||^2_(V^-1) = e' V^-1 e. The gain is used rewritten so that P- need not be inverted:
eq. (gain_siso) L / ((1/P- + L/V) V) = L P- / (V + L P-), and eq. (gain)
(P-^-1 + L V^-1)^-1 L V^-1 = L P- (V + L P-)^-1. As sigma grows, L -> 1 and MCC-KF is the
Kalman filter; a small sigma (1 or 10 %) makes L and the gain near 0.

`equations: code` (siso_gain_code): the authors' SISO code (ViResA estimators.py, mcc_kf_siso)
sets the kernel size to the innovation's own norm, sigma = ||e||_(V^-1), so L = exp(-1/2)
whatever the residual: a fixed-gain filter, with the Joseph-form P update of the print. Their
MIMO code exists in two forms: one with the same sigma = ||e|| that cannot run (it names
undefined variables), one with sigma = 100 and L as printed. Which one the paper's MIMO runs
used is not known, so there is no MIMO code form (mimo_gain_code = None: a MIMO group with
`filter: mcckf` and `equations: code` is refused, params.NO_MIMO_CODE_FORM).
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
    e = innovation
    # L = G_sigma(||y - x-||_{V^-1}) / G_sigma(0) = exp(-((y - x-)^2 / V) / (2 sigma^2)),
    # eq. (mcc_innov_covar_posterior_siso)
    big_l = np.exp(-(e * e / v) / (2.0 * sigma**2))
    return _kernel_update(big_l, p_prior, v)


def _kernel_update(
    big_l: np.ndarray | float, p_prior: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) from the kernel value L, both forms."""
    # K = L P- / (V + L P-), eq. (gain_siso) rewritten without 1/P-
    k = big_l * p_prior / (v + big_l * p_prior)
    # P = (1 - K)^2 P- + K^2 V, eq. (covar_posterior_siso) (Joseph form)
    return k, (1.0 - k) ** 2 * p_prior + k * k * v


# L of the authors' code: G_sigma(||e||) with sigma = ||e||, i.e. exp(-1/2) for every e
CODE_KERNEL = float(np.exp(-0.5))


def siso_gain_code(
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    innovation: np.ndarray,
    v: np.ndarray,
    theta: np.ndarray,
    sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) of the authors' SISO code, for a bank of SISO domains."""
    # L = exp(-||e||^2 / (2 ||e||^2)) = exp(-1/2), eq. (mcc_innov_covar_posterior_siso) as coded
    return _kernel_update(CODE_KERNEL, p_prior, v)


def mimo_gain(
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    innovation: np.ndarray,
    v: float,
    theta: float,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(K(k), P(k|k)) for one MIMO group, V = v I."""
    e = innovation
    eye = np.eye(len(e))
    # L = exp(-e' V^-1 e / (2 sigma^2)), eq. (mcc_innov_covar_posterior)
    big_l = float(np.exp(-(e @ e / v) / (2.0 * sigma**2)))
    # K = L P- (V + L P-)^-1, eq. (gain) rewritten without P-^-1
    lp = big_l * p_prior
    k = np.linalg.solve((v * eye + lp).T, lp.T).T
    # P = (I - K) P- (I - K)' + K V K', eq. (covar_posterior)
    i_k = eye - k
    return k, i_k @ p_prior @ i_k.T + v * (k @ k.T)


# No MIMO code form is known (module docstring): the bank refuses equations: code for it.
mimo_gain_code = None
