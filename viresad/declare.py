"""Declare a setting once, on its dataclass field: default, help, unit, allowed values.

Validation (config.py), the command-line flags (cli.py) and docs/configuration.md all read
this metadata, so none of them restates a default, a range or a help text. `restart` marks
a key that a SIGHUP reload cannot change (the running value is kept, with a warning).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import MISSING, Field, field
from typing import Any


def setting(
    default: Any = MISSING,
    help: str = "",
    *,
    factory: Callable[[], Any] | None = None,
    unit: str = "",
    choices: tuple[str, ...] = (),
    minimum: float | None = None,
    maximum: float | None = None,
    min_open: bool = False,
    max_open: bool = False,
    restart: bool = False,
) -> Any:
    """A dataclass field carrying its own declaration (see the module docstring)."""
    meta = {
        "help": help,
        "unit": unit,
        "choices": choices,
        "minimum": minimum,
        "maximum": maximum,
        "min_open": min_open,
        "max_open": max_open,
        "restart": restart,
    }
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def declaration(f: Field) -> dict[str, Any]:
    """The metadata of a field declared with `setting` (empty values for a plain field)."""
    return {
        "help": "",
        "unit": "",
        "choices": (),
        "minimum": None,
        "maximum": None,
        "min_open": False,
        "max_open": False,
        "restart": False,
        **f.metadata,
    }
