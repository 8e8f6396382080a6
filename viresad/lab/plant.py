"""The closed-loop simulated host of `viresad experiment`: RUBiS-like clients, two tiers.

Think model (viresad.workloads): WL1 draws min(Exp(7 s), 70 s); WL2 walks the RUBiS
transition table (viresad/lab/testbed/browse_only_transitions.txt) and waits the table's
"Transition waiting time" of the page it goes to before requesting it (deterministic per
page), 0 when the page is reached by a Back transition or is the Home page of a new session
after End of Session (RUBiS's client with its TPC-W think time off).
"""

from __future__ import annotations

import functools
import random

import numpy as np

from viresad.lab.testbed.client import BACK, TransitionTable

WALK_SEED = 20170518  # the transition-walk pool is the same for every run (see _wait_pool)
WALK_LENGTH = 200_000  # requests in the pool: a run of 1,200 clients x 250 s uses ~75,000


def transition_waits_s(table: TransitionTable, n: int, seed: int) -> np.ndarray:
    """The think time before each of n successive requests of one client walking the table."""
    rng = random.Random(seed)
    out = np.empty(n)
    state: str | None = None
    stack: list[str] = []
    for i in range(n):
        if state is None:
            state, wait_s = "Home", 0.0  # the first request of a walk, or after End
            stack.clear()
        else:
            nxt = table.draw(rng, state)
            if nxt is None:
                state, wait_s = "Home", 0.0
                stack.clear()
            elif nxt == BACK:
                state, wait_s = (stack.pop() if stack else "Home"), 0.0
            else:
                stack.append(state)
                del stack[:-50]  # RUBiS's client keeps a bounded history too
                state, wait_s = nxt, table.wait_ms[nxt] / 1000.0
        out[i] = wait_s
    return out


@functools.cache
def _wait_pool() -> np.ndarray:
    # One long walk, drawn once per process; clients read it from seeded random offsets.
    return transition_waits_s(TransitionTable.packaged(), WALK_LENGTH, WALK_SEED)


def transition_mean_think_s() -> float:
    """Mean think time per request of the transition table's walk (WL2's `think_s`)."""
    return float(_wait_pool().mean())
