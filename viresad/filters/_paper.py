"""The paper's estimators as pure functions: process noise, update phase, for SISO and MIMO.

Model (eq. stoch1-stoch2, eq. system with A = C = I): x(k+1) = x(k) + w(k), y(k) = x(k) + v(k).
Units are percent of one pCPU, so P, W, V are in %^2 (../shared/docs/paper-notes.md).
Nothing here keeps state: `bank.py` holds it and calls these once per control interval.
"""

from __future__ import annotations

import numpy as np

KALMAN, HINF, MCCKF, LAST = 0, 1, 2, 3
KIND_CODES = {"kalman": KALMAN, "hinf": HINF, "mcckf": MCCKF, "last": LAST}


def siso_process_noise(z_newest_first: np.ndarray, window: np.ndarray) -> np.ndarray:
    """W(k) of eq. (variance), one row per domain.

    W = (1/T) * (mean(z^2) - mean(z)^2) over the last T first differences z = y(k) - y(k-1).
    Note the extra 1/T: eq. (variance) divides the variance of the window by T, while the MIMO
    eq. (covariance) does not; the paper is inconsistent and each is kept as printed.
    `z_newest_first` is (n, Tmax); columns at or beyond a row's T are ignored.
    Rounding can make mean(z^2) - mean(z)^2 slightly negative; it is clipped at 0.
    """
    t = window.astype(float)
    z = z_newest_first
    if z.shape[1] > window.min():
        z = np.where(np.arange(z.shape[1])[None, :] < window[:, None], z, 0.0)
    mean = z.sum(axis=1) / t
    mean_sq = np.einsum("ij,ij->i", z, z) / t
    return np.maximum(mean_sq - mean * mean, 0.0) / t


def siso_update(
    kind: np.ndarray,
    x_prior: np.ndarray,
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    y: np.ndarray,
    v: np.ndarray,
    theta: np.ndarray,
    sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Update phase for a bank of SISO filters; returns (x(k|k), P(k|k), K(k)), unclamped.

    kalman: K = P-/(P- + V), P = (1 - K) P-.
    hinf (SISO update phase after eq. covar_prior_hinf_SISO, printed form with theta * P-):
        d = 1 - theta P- + P-/V,  K = P-/(V d),  P = P-/d.
        K exceeds 1 whenever theta P- > 1; the caller's clamp_state keeps x in the model range.
    mcckf, eq. (mcc_innov_covar_posterior_siso)-(covar_posterior_siso):
        L = G_sigma(||y - x-||_{V^-1}) / G_sigma(0) = exp(-((y - x-)^2 / V) / (2 sigma^2)),
        K = L P- / (V + L P-)  (eq. gain_siso rewritten without 1/P-),
        P = (1 - K)^2 P- + K^2 V.
    last: K = 1 (estimate = measurement) and P keeps its previous posterior value, so that
        P- = P + W stays bounded and still reports the current process noise.
    `p_post_old` is P(k-1|k-1), used only by `last`.
    """
    innovation = y - x_prior
    first = kind[0] if len(kind) else KALMAN
    uniform = bool(np.all(kind == first))
    if uniform:  # one filter on the whole host (the usual case): no masking
        gain, p_post = _siso_gain(int(first), p_prior, p_post_old, innovation, v, theta, sigma)
        return x_prior + gain * innovation, p_post, gain
    gain = np.empty_like(x_prior)
    p_post = np.empty_like(p_prior)
    for code in np.unique(kind):
        m = kind == code
        gain[m], p_post[m] = _siso_gain(
            int(code), p_prior[m], p_post_old[m], innovation[m], v[m], theta[m], sigma[m]
        )
    return x_prior + gain * innovation, p_post, gain


def _siso_gain(
    code: int,
    pp: np.ndarray,
    p_post_old: np.ndarray,
    e: np.ndarray,
    vv: np.ndarray,
    theta: np.ndarray,
    sigma: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(K, P(k|k)) of one filter kind; see siso_update."""
    if code == KALMAN:
        k = pp / (pp + vv)
        return k, (1.0 - k) * pp
    if code == HINF:
        d = 1.0 - theta * pp + pp / vv
        return pp / (vv * d), pp / d
    if code == MCCKF:
        big_l = np.exp(-(e * e / vv) / (2.0 * sigma**2))
        k = big_l * pp / (vv + big_l * pp)
        return k, (1.0 - k) ** 2 * pp + k * k * vv
    if code == LAST:
        return np.ones_like(pp), p_post_old.copy()
    raise ValueError(f"unknown filter code {code}")


def mimo_process_noise(z_window: np.ndarray) -> np.ndarray:
    """W(k) of eq. (covariance): population covariance of the last T difference vectors.

    `z_window` is (T, n). No extra 1/T here, unlike the SISO eq. (variance) (kept as printed).
    """
    centred = z_window - z_window.mean(axis=0, keepdims=True)
    return centred.T @ centred / z_window.shape[0]


def mimo_update(
    kind: int,
    x_prior: np.ndarray,
    p_prior: np.ndarray,
    p_post_old: np.ndarray,
    y: np.ndarray,
    v: float,
    theta: float,
    sigma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Update phase of one MIMO group with A = C = I and V = v I; returns (x, P, K).

    kalman: K = P-(P- + V)^-1, P = (I - K) P-.
    hinf, eq. (controller_equations)-(P): M = (I - theta P- + V^-1 P-)^-1, K = P- M V^-1,
        P = P- M.
    mcckf, eq. (mcc_innov_covar_posterior)-(covar_posterior): e = y - x-,
        L = exp(-e' V^-1 e / (2 sigma^2)), K = (P-^-1 + L V^-1)^-1 L V^-1, computed as the
        equal L P- (V + L P-)^-1 so P- need not be inverted; P = (I-K) P- (I-K)' + K V K'.
    last: K = I, P unchanged.
    Covariances are symmetrised after each update against rounding drift.
    """
    n = x_prior.shape[0]
    eye = np.eye(n)
    e = y - x_prior
    if kind == KALMAN:
        # K = P- S^-1 with S = P- + V symmetric: solve S K' = P-'.
        k = np.linalg.solve(p_prior + v * eye, p_prior).T
        p = (eye - k) @ p_prior
    elif kind == HINF:
        m = np.linalg.inv(eye - theta * p_prior + p_prior / v)
        k = p_prior @ m / v
        p = p_prior @ m
    elif kind == MCCKF:
        big_l = float(np.exp(-(e @ e / v) / (2.0 * sigma**2)))
        lp = big_l * p_prior
        k = np.linalg.solve((v * eye + lp).T, lp.T).T
        i_k = eye - k
        p = i_k @ p_prior @ i_k.T + v * (k @ k.T)
    elif kind == LAST:
        k = eye
        p = p_post_old
    else:
        raise ValueError(f"unknown filter code {kind}")
    p = 0.5 * (p + p.T)
    return x_prior + k @ e, p, k
