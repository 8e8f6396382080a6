"""docs/configuration.md and the controller block of config/host.yaml, from the declarations.

    python -m viresad.configdoc > docs/configuration.md
    python -m viresad.configdoc --host-controller   # the key lines of host.yaml's controller:

Every key comes from a dataclass field declared with `viresad.declare.setting`: the
top-level `Config`, each registered backend's section (viresad.backends), `FilterParams`
for controller:, domains: and groups:. tests/unit/test_params.py fails when the committed
file or host.yaml's controller block differs from what this module writes.
"""

from __future__ import annotations

import inspect
import sys
import typing
from collections.abc import Mapping
from dataclasses import MISSING, Field, fields, is_dataclass
from typing import Any

from viresad import backends
from viresad.config import Config
from viresad.declare import allowed, declaration, default
from viresad.params import ADAPTIVE_IN_GROUP, GROUP_DEFAULT_THETA, FilterParams

REGENERATE = "python -m viresad.configdoc > docs/configuration.md"
# Config fields documented in their own sections below the top-level table.
_OWN_SECTIONS = ("controller", "domains", "groups")
# Config fields that are not keys of the file.
_NOT_KEYS = ("source",)
_COMMENT_COLUMN = 30  # where host.yaml's comments start


def yaml_value(value: Any) -> str:
    """A default as it is written in the YAML file."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str):
        return value if value else '""'
    if is_dataclass(value):
        return "(section)"
    if isinstance(value, Mapping):
        return "{}" if not value else "{...}"
    if isinstance(value, tuple) and value and is_dataclass(value[0]):
        return "{" + ", ".join(f"{getattr(v, 'name', '?')}: ..." for v in value) + "}"
    if isinstance(value, tuple | list | set | frozenset):
        return "[]" if not value else "[...]"
    return str(value)


def comment(f: Field) -> str:
    """The comment of a parameter's line in host.yaml: its help, then its unit."""
    d = declaration(f)
    return f"{d['help']} [{d['unit']}]" if d["unit"] else d["help"]


def controller_block() -> list[str]:
    """The key lines of host.yaml's controller: block, every parameter at its default."""
    lines = []
    for f in fields(FilterParams):
        key = f"  {f.name}: {yaml_value(default(f))}"
        lines.append(f"{key.ljust(_COMMENT_COLUMN)}# {comment(f)}")
    return lines


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _summary(cls: type) -> str:
    doc = inspect.getdoc(cls) or ""
    if doc.startswith(f"{cls.__name__}("):  # the signature dataclass() writes, no docstring
        return ""
    return " ".join(doc.split("\n\n")[0].split())


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except (NameError, TypeError):  # an annotation only a type checker resolves
        return {}


def _shape(f: Field, hint: Any) -> str:
    """What a value may be: the declaration's, or the YAML shape of a collection."""
    if text := allowed(f):
        return text
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if _nested(hint) is not None or origin in (dict, Mapping):
        return "mapping"
    if origin is tuple and args and typing.get_origin(args[0]) is tuple:
        return "mapping"  # (key, value) pairs
    if origin in (tuple, list, frozenset, set):
        return "list"
    return ""


def _nested(hint: Any) -> tuple[str, type] | None:
    """("section", C) for a field of dataclass C; ("entries", C) for tuple[C, ...]."""
    if isinstance(hint, type) and is_dataclass(hint):
        return "section", hint
    args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple and args and is_dataclass(args[0]):
        return "entries", args[0]
    return None


_HEADER = [
    "| key | default | allowed | unit | reload | meaning |",
    "|---|---|---|---|---|---|",
]


def _row(f: Field, hint: Any, prefix: str) -> tuple[str, tuple[str, type] | None]:
    """A field's table row; and (path, dataclass) when it holds a nested section."""
    d = declaration(f)
    meaning, inner = d["help"], _nested(hint)
    nested = None
    if inner is not None:
        kind, sub = inner
        path = f"{prefix}{f.name}" + (".NAME" if kind == "entries" else "")
        nested = (path, sub)
        meaning = (meaning + " " if meaning else "") + f"See `{path}` below."
    reload = "restart" if d["restart"] else "yes"
    shown = yaml_value(default(f))
    if shown == "[]" and _shape(f, hint) == "mapping":
        shown = "{}"
    row = (
        f"| `{f.name}` | `{_cell(shown)}` | {_cell(_shape(f, hint))} "
        f"| {_cell(d['unit'])} | {reload} | {_cell(meaning)} |"
    )
    return row, nested


def _keys(cls: type) -> list[Field]:
    # A field without a default (a list entry's name) is the key the entry is written under.
    return [f for f in fields(cls) if f.default is not MISSING or f.default_factory is not MISSING]


def _sections(cls: type, path: str, title: str = "") -> list[str]:
    """The key table of a section (dataclass `cls` at `path`), then its nested sections."""
    out = [f"### `{path}`{title}", ""]
    if summary := _summary(cls):
        out += [summary, ""]
    hints, rows, nested = _hints(cls), list(_HEADER), []
    for f in _keys(cls):
        row, inner = _row(f, hints.get(f.name), f"{path}.")
        rows.append(row)
        nested += [inner] if inner else []
    out += [*rows, ""]
    for sub_path, sub in nested:
        out += _sections(sub, sub_path)
    return out


def _top_level() -> list[str]:
    hints, rows, nested = _hints(Config), list(_HEADER), []
    for f in _keys(Config):
        if f.name in _NOT_KEYS:
            continue
        if f.name == "sections":
            rows += [
                f"| `{spec.name}` | (section) | mapping | | | The `{spec.name}` backend's "
                f"settings. See `{spec.name}` below. |"
                for spec in backends.specs()
            ]
        elif f.name in _OWN_SECTIONS:
            rows.append(f"| `{f.name}` | (section) | mapping | | yes | See `{f.name}` below. |")
        else:
            row, inner = _row(f, hints.get(f.name), "")
            if f.name == "backend":  # its choices are the registry's
                row = row.replace(f"| {allowed(f)} |", f"| {', '.join(backends.names())} |", 1)
            rows.append(row)
            nested += [inner] if inner else []
    out = ["## Top level", "", *rows, ""]
    for path, sub in nested:
        out += _sections(sub, path)
    return out


def _backends() -> list[str]:
    out = ["## Backend sections", ""]
    out += [
        "Each registered backend (`viresad/backends/`) has a section under its name; the "
        "section of the backend not selected by `backend:` is validated and otherwise "
        "ignored.",
        "",
    ]
    for spec in backends.specs():
        out += _sections(spec.section, spec.name, f" (`backend: {spec.name}`)")
    return out


def _controller() -> list[str]:
    rows = [
        "| key | default | allowed | unit | meaning |",
        "|---|---|---|---|---|",
    ]
    for f in fields(FilterParams):
        d = declaration(f)
        rows.append(
            f"| `{f.name}` | `{yaml_value(default(f))}` | {_cell(allowed(f))} "
            f"| {_cell(d['unit'])} | {_cell(d['help'])} |"
        )
    keys = "`, `".join(f.name for f in fields(FilterParams))
    return [
        "## `controller`",
        "",
        "The filter parameters of every domain (percent of one physical CPU; the defaults",
        "are the paper's). `viresad replay` and `viresad experiment` take each as a flag",
        "(`--a-min` for `a_min`, `--no-clamp-state` for `clamp_state: false`; experiment's",
        "`--filters` replaces `--filter`). Besides each key's range, `problems()`",
        "in `viresad/params.py` enforces the rules between keys named in the table.",
        "A reload takes the new values; the filters then restart from their initial state.",
        "",
        *rows,
        "",
        "## `domains`",
        "",
        "`NAME: {KEY: VALUE, ...}`: parameters of one domain (by its backend name) that differ",
        f"from `controller:`; KEY is any of `{keys}`.",
        "A domain listed here may not also be in `exclude:` or in a group.",
        "",
        "## `groups`",
        "",
        "`NAME: {domains: [D1, D2, ...], KEY: VALUE, ...}`: domains estimated jointly (MIMO),",
        "at least 2, each in one group at most. The group's KEYs (the `controller:` keys) are",
        "taken over `controller:`, except that `theta` is "
        f"{GROUP_DEFAULT_THETA:g} (the paper's MIMO bound) unless the group sets it.",
        f"`filter: adaptive` is refused in a group: {ADAPTIVE_IN_GROUP}.",
        "",
    ]


def markdown() -> str:
    lines = [
        "# Configuration reference",
        "",
        f"<!-- Generated from the declarations: `{REGENERATE}`. Do not edit. -->",
        "",
        "`viresad --config FILE` reads one YAML mapping; `viresad --config FILE --check`",
        "validates it and exits. Every problem is reported as `FILE:LINE:COLUMN: key.path:",
        "message`, and nothing starts unless the whole file is valid. A missing key takes its",
        "default. Percentages are of one physical CPU (100 = one pCPU). On SIGHUP the daemon",
        "reloads the file; a key marked `restart` keeps its running value (with a warning)",
        "until the daemon restarts.",
        "",
        *_top_level(),
        *_backends(),
        *_controller(),
    ]
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str]) -> int:
    if argv == ["--host-controller"]:
        print("\n".join(controller_block()))
    elif not argv:
        sys.stdout.write(markdown())
    else:
        print(__doc__, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
