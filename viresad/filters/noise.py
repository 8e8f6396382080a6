"""Process noise W(k) from the recent first differences of usage, eq. (variance) and (covariance).

Model (eq. stoch1-stoch2, eq. system with A = C = I): x(k+1) = x(k) + w(k), y(k) = x(k) + v(k),
so the first differences z(k) = y(k) - y(k-1) measure w. Units are percent of one pCPU, so W is
in %^2 (docs/paper-notes.md). The paper is inconsistent between the two forms: the SISO
eq. (variance) divides the window's variance by T once more, the MIMO eq. (covariance) does not.
Each is kept as printed.

`process_noise: fixed` holds W(k) = W0 at every interval instead (the authors' code used a fixed
Q, and their recorded runs' constant gains follow from it: docs/paper-notes.md).
"""

from __future__ import annotations

import numpy as np


def siso_process_noise(z_newest_first: np.ndarray, window: np.ndarray) -> np.ndarray:
    """W(k) of eq. (variance), one row per domain.

    W = (1/T) * (mean(z^2) - mean(z)^2) over the last T first differences z = y(k) - y(k-1).
    `z_newest_first` is (n, Tmax); columns at or beyond a row's T are ignored.
    Rounding can make mean(z^2) - mean(z)^2 slightly negative; it is clipped at 0.
    """
    t = window.astype(float)
    z = z_newest_first[:, : int(window.max())] if len(window) else z_newest_first
    if z.shape[1] > window.min():
        z = np.where(np.arange(z.shape[1])[None, :] < window[:, None], z, 0.0)
    mean = z.sum(axis=1) / t
    mean_sq = np.einsum("ij,ij->i", z, z) / t
    # eq. (variance), with its extra 1/T
    return np.maximum(mean_sq - mean * mean, 0.0) / t


def siso_w(
    z_newest_first: np.ndarray,
    count: np.ndarray,
    window: np.ndarray,
    w0: np.ndarray,
    fixed: np.ndarray,
) -> np.ndarray:
    """W(k) per domain: eq. (variance) once `window` differences exist, W0 before; W0 at every
    interval where `fixed` (process_noise: fixed)."""
    return np.where((count >= window) & ~fixed, siso_process_noise(z_newest_first, window), w0)


def mimo_process_noise(z_window: np.ndarray) -> np.ndarray:
    """W(k) of eq. (covariance): population covariance of the last T difference vectors.

    `z_window` is (T, n). No extra 1/T here, unlike the SISO eq. (variance) (kept as printed).
    """
    centred = z_window - z_window.mean(axis=0, keepdims=True)
    # eq. (covariance)
    return centred.T @ centred / z_window.shape[0]
