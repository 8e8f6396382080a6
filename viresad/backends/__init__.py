"""The backend registry: one module per backend, each registering itself when imported.

A backend module (`backends/<name>.py`) holds its Backend class, its config section (a frozen
dataclass whose fields are declared with `viresad.declare.setting`: help, unit, range or
choices, `restart=True` for keys a reload cannot change), the parser of its YAML section and
a factory, and ends with `register(BackendSpec(...))`. Config loading (the top-level key of
each section, its defaults), the daemon (`create`), the reload check (the sections' restart
keys) and `--check` (`check`) iterate over this registry; nothing else names a backend.

The built-in modules (BUILTIN) are imported on the first look-up, not by this package's
import: they import viresad.config, which imports this package.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

from viresad.declare import declaration

if TYPE_CHECKING:
    from viresad.backends.base import Backend
    from viresad.clock import Clock
    from viresad.config import Check, Config, Path_

__all__ = ["BUILTIN", "BackendSpec", "get", "host_problems", "names", "register", "specs"]

BUILTIN = (
    "viresad.backends.xen",
    "viresad.backends.fake",
    "viresad.backends.cgroup",
    "viresad.backends.libvirt",
)


@dataclass(frozen=True)
class BackendSpec:
    """What the daemon needs to know of a backend, registered by its module."""

    name: str  # `backend: NAME`, and the top-level key of its section
    section: type  # frozen dataclass, every field has a default; `NAME:` in the YAML
    # The YAML value under `NAME:` (a mapping, or None for an empty section) -> a section;
    # every problem goes to chk with its key path, never raised. Not called when the file
    # has no `NAME:` (the section's defaults are used).
    parse: Callable[[Check, Any, Path_], Any]
    create: Callable[[Config], tuple[Backend, Clock]]  # the running backend and its clock
    # Rules on top-level keys that hold only with this backend (xen: whole-second samples),
    # reported through chk with their key paths. Called with the config as built, invalid
    # values replaced by their defaults.
    validate: Callable[[Check, Config], None] | None = None
    # `--check`: what is wrong with this host for the config (tools, mounts). Warnings, not
    # errors: a file may be checked on another machine than the one it is for.
    check: Callable[[Config], list[str]] | None = None

    @property
    def restart_keys(self) -> tuple[str, ...]:
        """The section's keys that a reload cannot change (declared restart=True)."""
        return tuple(f.name for f in fields(self.section) if declaration(f)["restart"])


_registry: dict[str, BackendSpec] = {}
_builtins_loaded = False


def register(spec: BackendSpec) -> None:
    """Add a backend; a name is registered once."""
    known = _registry.get(spec.name)
    if known is not None and known != spec:
        raise ValueError(f"backend {spec.name!r} is already registered")
    _registry[spec.name] = spec


def _load_builtins() -> None:
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True
        for module in BUILTIN:
            importlib.import_module(module)


def specs() -> tuple[BackendSpec, ...]:
    """Every registered backend: the built-in ones in BUILTIN order, then the others."""
    _load_builtins()
    order = {module.rpartition(".")[2]: i for i, module in enumerate(BUILTIN)}
    ranked = sorted(enumerate(_registry), key=lambda kv: (order.get(kv[1], len(order)), kv[0]))
    return tuple(_registry[name] for _, name in ranked)


def names() -> tuple[str, ...]:
    return tuple(spec.name for spec in specs())


def get(name: str) -> BackendSpec:
    """The spec of a registered backend; KeyError naming the known ones otherwise."""
    _load_builtins()
    try:
        return _registry[name]
    except KeyError:
        raise KeyError(f"no backend {name!r} (registered: {', '.join(names())})") from None


def host_problems(config: Config) -> list[str]:
    """`--check`: the selected backend's complaints about this host (empty if it has no check)."""
    check = get(config.backend).check
    return check(config) if check is not None else []
