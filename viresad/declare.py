"""Declare a setting once, on its dataclass field: default, help, unit, allowed values.

Validation (config.py, params.py), the command-line flags (cli.py) and
docs/configuration.md (configdoc.py) all read this metadata, so none of them restates a
default, a range or a help text. `restart` marks a key that a SIGHUP reload cannot change
(the running value is kept, with a warning).

The type of a setting is its field annotation: bool, int, float or str, optionally
`| None`. `check` reports a value outside the declared type, choices or range with the
same wording everywhere ("must be in (0, 1], got 1.5").
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import MISSING, Field, field
from types import MappingProxyType
from typing import Any

SCALARS: dict[str, type] = {"bool": bool, "int": int, "float": float, "str": str}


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


# A Field's declaration never changes: both look-ups are cached, since validating a file
# of thousands of domains asks them for every parameter of every domain.
@functools.cache
def declaration(f: Field) -> Mapping[str, Any]:
    """The metadata of a field declared with `setting` (empty values for a plain field)."""
    return MappingProxyType(
        {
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
    )


@functools.cache
def scalar(f: Field) -> tuple[type | None, bool]:
    """(bool, int, float or str, or None for any other annotation; whether None is allowed)."""
    text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    parts = [p.strip() for p in text.split("|")]
    rest = [p for p in parts if p != "None"]
    return (SCALARS.get(rest[0]) if len(rest) == 1 else None), len(rest) < len(parts)


def default(f: Field) -> Any:
    """The field's default value (MISSING if it has none)."""
    if f.default_factory is not MISSING:
        return f.default_factory()
    return f.default


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def bounds(f: Field) -> str:
    """The declared numeric range: "(0, 1]", "> 0", ">= 2", or "" when unbounded."""
    d = declaration(f)
    lo, hi = d["minimum"], d["maximum"]
    if lo is not None and hi is not None:
        left, right = "(" if d["min_open"] else "[", ")" if d["max_open"] else "]"
        return f"{left}{_number(lo)}, {_number(hi)}{right}"
    if lo is not None:
        return f"{'>' if d['min_open'] else '>='} {_number(lo)}"
    if hi is not None:
        return f"{'<' if d['max_open'] else '<='} {_number(hi)}"
    return ""


def allowed(f: Field) -> str:
    """What a value may be, for a reader: choices, type and range (the docs' "range")."""
    d = declaration(f)
    kind, optional = scalar(f)
    if d["choices"]:
        text = ", ".join(d["choices"])
    elif kind is bool:
        text = "true or false"
    elif kind is int:
        text = f"integer {bounds(f)}".strip()
    elif kind is float:
        text = bounds(f) or "number"
    else:
        text = kind.__name__ if kind else ""
    return f"{text} or null" if optional else text


def _two_sided(f: Field) -> bool:
    d = declaration(f)
    return d["minimum"] is not None and d["maximum"] is not None


def _in_range(f: Field, value: float) -> bool:
    d = declaration(f)
    lo, hi = d["minimum"], d["maximum"]
    ok = lo is None or (value > lo if d["min_open"] else value >= lo)
    return ok and (hi is None or (value < hi if d["max_open"] else value <= hi))


def shown(value: Any, limit: int = 60) -> str:
    """repr() of a value for a problem, at most `limit` characters: a huge integer (Python
    refuses to print one of more than 4300 digits) as its number of digits."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 3 * limit:
        magnitude = abs(value)
        digits = int((magnitude.bit_length() - 1) * math.log10(2)) + 1  # at most one too few
        digits += magnitude >= 10**digits
        return f"an integer of {digits} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def one_line(what: object, limit: int = 300) -> str:
    """An error's text (or an exception's) for a one-line problem: whitespace runs, newlines
    included, as one space; at most `limit` characters."""
    return " ".join(str(what).split())[:limit]


def check(f: Field, value: Any) -> str | None:
    """What is wrong with `value` for the declared field `f`, or None when it is allowed."""
    d = declaration(f)
    kind, optional = scalar(f)
    if value is None and optional:
        return None
    if d["choices"]:
        if value not in d["choices"]:
            return f"must be one of {', '.join(d['choices'])}, got {shown(value)}"
        return None
    if kind is bool and not isinstance(value, bool):
        return f"must be true or false, got {shown(value)}"
    if kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool) and _in_range(f, value)
        if not ok:
            b = bounds(f)
            where = f" in {b}" if _two_sided(f) else f" {b}" if b else ""
            return f"must be an integer{where}, got {shown(value)}"
    if kind is float:
        number = isinstance(value, int | float) and not isinstance(value, bool)
        if not (number and math.isfinite(value) and _in_range(f, value)):
            b = bounds(f)
            if _two_sided(f):
                return f"must be in {b}, got {shown(value)}"
            return f"must be a finite number{' ' + b if b else ''}, got {shown(value)}"
    if kind is str and not isinstance(value, str):
        return f"must be a string, got {shown(value)}"
    return None
