"""The paper's estimators, one module per filter, and the state that runs them for a host.

Registry: `PAPER_FILTERS` names the filters a domain or group may run (`filter:` in the
configuration, or adaptive's `predictor:`); `get(name)` imports the module of that name on first
use. The configuration layer imports this package for the names only, so nothing here imports
numpy or a filter module at import time.

Each filter module (kalman.py, hinf.py, mcckf.py, last.py) has the update phase of
Algorithm 1 for both forms of the model, with A = C = I (the bank does the rest: noise.py's W,
x(k|k) = x(k|k-1) + K e, the prediction, the allocation):

    siso_gain(p_prior, p_post_old, innovation, v, theta, sigma) -> (K, P)
        vectorised over domains: every argument is an array with one entry per domain
    mimo_gain(p_prior, p_post_old, innovation, v, theta, sigma) -> (K, P)
        one group of n domains: (n, n) covariances, (n,) innovation, scalar v, theta, sigma

with p_prior = P(k|k-1), p_post_old = P(k-1|k-1), innovation = y(k) - x(k|k-1), V = v (v I),
theta the H-infinity bound, sigma the MCC-KF kernel size; K = K(k), P = P(k|k). A filter that
does not use a parameter ignores it. Adding a filter: a module with these two functions, its
name in PAPER_FILTERS, its tests.
"""

from __future__ import annotations

import importlib
from functools import cache
from types import ModuleType

PAPER_FILTERS = ("kalman", "hinf", "mcckf", "last")


@cache
def get(name: str) -> ModuleType:
    """The module of filter `name` (one of PAPER_FILTERS)."""
    if name not in PAPER_FILTERS:
        raise KeyError(f"unknown filter {name!r}: one of {', '.join(PAPER_FILTERS)}")
    return importlib.import_module(f"{__name__}.{name}")
