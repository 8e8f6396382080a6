"""The paper's filters exactly: a config with the saturation guard off everywhere.

Tests of the paper's arithmetic (cap = usage / c) on a scripted backend, whose usage is
perfectly flat, use it: flat usage at c x cap is what a domain pinned at its cap reads on a
host where pinned domains read c x their cap, so the guard (on by default) probes it.
"""

from dataclasses import replace
from types import MappingProxyType

from viresad.config import Config


def guard_off(config: Config) -> Config:
    off = lambda p: replace(p, guard="off")  # noqa: E731
    return replace(
        config,
        controller=off(config.controller),
        domains=MappingProxyType({n: off(p) for n, p in config.domains.items()}),
        groups=tuple(replace(g, params=off(g.params)) for g in config.groups),
    )
