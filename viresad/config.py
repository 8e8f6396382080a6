"""The host configuration (`viresad --config host.yaml`): YAML in, frozen dataclasses out.

Loading is all-or-nothing: every problem is collected and reported with file, line, column
and key path, and nothing starts unless the whole file is valid. PyYAML's traps are caught:
duplicate keys are rejected (PyYAML keeps the last silently), and numbers that YAML 1.1
reads as strings (`1e3`) are reported as such.

Each setting is declared once, on its field (`viresad.declare.setting`): `Check.declared`
applies the declared type, choices and range, `apply_reload` the restart flags. The
backend sections (`xen:`, `fake:`, `cgroup:`) belong to their backend modules: this module
only iterates over the registry (viresad.backends), which parses each and checks the
rules that hold for the selected backend.
"""

from __future__ import annotations

import difflib
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from viresad import backends
from viresad.declare import check, declaration, one_line, setting, shown
from viresad.files import NotRegularFile, open_regular
from viresad.params import MAX_ALLOCATION_PCT, FilterParams, GroupSpec, group_params

ON_EXIT = ("leave", "restore", "uncap")
LOG_LEVELS = ("debug", "info", "warning", "error")


class ConfigError(Exception):
    """One or more problems, each already formatted as `file:line:col: key.path: what`."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class MetricsConfig:
    listen: str = setting(
        "127.0.0.1:9717",
        'HOST:PORT of the Prometheus endpoint (/metrics); "" disables it.',
        restart=True,
    )

    @property
    def address(self) -> tuple[str, int] | None:
        if not self.listen:
            return None
        host, _, port = self.listen.rpartition(":")
        return host.strip("[]"), int(port)


@dataclass(frozen=True)
class Config:
    """The whole file. Each registered backend's section (`xen:`, `fake:`, `cgroup:`) is in
    `sections`, by backend name, its defaults when the file has none."""

    source: str = "<defaults>"
    # The choices are the registered backends' names (viresad.backends.names()).
    backend: str = setting(
        "fake", "Where the domains are: the name of a registered backend.", restart=True
    )
    sections: Mapping[str, object] = setting(
        help="One section per registered backend, its top-level key the backend's name.",
        factory=lambda: MappingProxyType({}),
    )
    sample_period: float = setting(
        1.0, "Seconds between CPU samples.", unit="s", minimum=0.001, maximum=3600, restart=True
    )
    interval: float = setting(
        5.0,
        "Seconds per control interval (a whole multiple of sample_period).",
        unit="s",
        minimum=0.001,
        maximum=86400,
        restart=True,
    )
    controller: FilterParams = field(default_factory=FilterParams)
    domains: Mapping[str, FilterParams] = field(default_factory=lambda: MappingProxyType({}))
    groups: tuple[GroupSpec, ...] = ()
    exclude: frozenset[str] = setting(
        help="Domains never capped nor sampled (e.g. a backup VM).", factory=frozenset
    )
    dry_run: bool = setting(False, "Compute and report caps, never write one.")
    min_cap_change: int = setting(
        1,
        "Skip a cap write that moves the cap by less than this; 1 writes every change.",
        unit="% of one pCPU",
        minimum=1,
        maximum=MAX_ALLOCATION_PCT,
    )
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    on_exit: str = setting(
        "leave",
        "Caps at stop: leave them, restore the ones found at start, or uncap.",
        choices=ON_EXIT,
    )
    log_level: str = setting("info", "Least severe log messages written.", choices=LOG_LEVELS)
    state_file: str = setting(
        "/var/lib/viresad/state.json",
        "Absolute path of the file keeping each domain's cap from before viresad across "
        'crashes (for on_exit and `viresad restore`); "" keeps it in memory only.',
        restart=True,
    )
    respect_manual_caps: bool = setting(
        False,
        "A cap someone else changed after viresad's write wins: that domain is left alone "
        "until viresad restarts (else viresad writes its own cap again).",
    )

    def __post_init__(self) -> None:
        # Every registered backend has its section, in registry order: defaults fill in
        # the ones not given, so Config(sections={"fake": ...}) is a whole config.
        given = dict(self.sections)
        sections = {}
        for spec in backends.specs():
            section = given.pop(spec.name, None)
            if section is None:
                section = spec.section()
            elif not isinstance(section, spec.section):
                raise TypeError(f"section {spec.name!r} must be a {spec.section.__name__}")
            sections[spec.name] = section
        if given:
            raise ValueError(f"no backend named {', '.join(map(repr, given))}")
        object.__setattr__(self, "sections", MappingProxyType(sections))

    def section(self, name: str) -> Any:
        """The section of backend `name` (its dataclass, e.g. XenConfig for "xen")."""
        return self.sections[name]

    def with_sections(self, **sections: object) -> Config:
        """This config with some backends' sections replaced, by backend name."""
        return replace(self, sections={**self.sections, **sections})

    def params_for(self, name: str) -> FilterParams:
        """SISO parameters of a domain: its own entry under domains:, else the defaults."""
        return self.domains.get(name, self.controller)

    def effective_params(self, name: str) -> FilterParams:
        """The parameters that govern a domain's allocation, its group's if it has one."""
        for g in self.groups:
            if name in g.domains:
                return g.params
        return self.params_for(name)

    @property
    def samples_per_interval(self) -> int:
        return round(self.interval / self.sample_period)


# --- YAML with positions -------------------------------------------------------------------

Path_ = tuple[str, ...]


# What the loader reads at most: a host's file is a few KiB. Past these a file is refused
# at once, before it can cost seconds or memory (a 50 MB file, a billion-laughs document).
MAX_CONFIG_BYTES = 1 << 20
MAX_DEPTH = 32  # nesting of mappings and lists (the deepest key today is 5 levels down)
MAX_NODES = 50_000  # values after alias expansion (5,000 domains: entries are 20,000)


class _Limit(yaml.MarkedYAMLError):
    """A document beyond MAX_DEPTH or MAX_NODES (reported like a YAML error, with a mark)."""


class _DepthLimit:
    """Refuses documents nested deeper than MAX_DEPTH, or of more than MAX_NODES values, in
    PyYAML's (Python) composer: as it goes, so a flat 1 MiB list costs its first 50,000
    values, not a whole node tree (2.7 s and 214 MB for `exclude: [a,a,...]`)."""

    _depth = 0
    _values = 0  # composed nodes that are not mapping keys (an alias counts once here)

    def compose_node(self, parent: Any, index: Any) -> Any:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark  # type: ignore[attr-defined]
                raise _Limit(problem=f"nested deeper than {MAX_DEPTH} levels", problem_mark=mark)
            if not (index is None and isinstance(parent, yaml.MappingNode)):
                self._values += 1
                if self._values > MAX_NODES:
                    mark = self.peek_event().start_mark  # type: ignore[attr-defined]
                    raise _Limit(problem=f"more than {MAX_NODES} values", problem_mark=mark)
            return super().compose_node(parent, index)  # type: ignore[misc]
        finally:
            self._depth -= 1


class _PyLoader(_DepthLimit, yaml.SafeLoader):
    pass


_Loader: type = _PyLoader
if yaml.__with_libyaml__:  # libyaml's parser is 5x faster; its composer recurses in C, so
    from yaml._yaml import CParser  # PyYAML's Python composer is kept, with the limit

    class _CLoader(
        _DepthLimit,
        yaml.composer.Composer,
        CParser,
        yaml.constructor.SafeConstructor,
        yaml.resolver.Resolver,
    ):
        def __init__(self, stream: str) -> None:
            CParser.__init__(self, stream)
            yaml.composer.Composer.__init__(self)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)

    _Loader = _CLoader


# Tags whose SafeConstructor function returns the value itself (not a generator): called
# directly, without construct_object's bookkeeping for aliased collections (a fifth of
# composing 12,400 domains:)
_PLAIN_SCALARS = {
    f"tag:yaml.org,2002:{name}": yaml.constructor.SafeConstructor.yaml_constructors[
        f"tag:yaml.org,2002:{name}"
    ]
    for name in ("str", "int", "float", "bool", "null")
}


def _compose(text: str, source: str) -> tuple[Any, dict[Path_, tuple[int, int]], list[str]]:
    """Parse YAML into plain data plus the (line, column) of every key path. Aliases are
    expanded against a budget (MAX_NODES values, MAX_DEPTH levels: a cycle ends there too)."""
    marks: dict[Path_, tuple[int, int]] = {}
    problems: list[str] = []
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
    finally:
        loader.dispose()
    if node is None:
        return None, marks, problems
    visited = 0

    def scalar(n: yaml.Node) -> Any:
        try:
            plain = _PLAIN_SCALARS.get(n.tag)
            return plain(loader, n) if plain else loader.construct_object(n)
        except yaml.YAMLError:
            raise
        except Exception as exc:  # PyYAML's constructors raise what they meet: any is ours
            # e.g. a timestamp 2020-13-45, `!!int` of a word or of '', 5000 digits
            raise yaml.constructor.ConstructorError(
                problem=f"cannot read the value {n.value!r:.60}: {exc}", problem_mark=n.start_mark
            ) from None

    def key(n: yaml.ScalarNode) -> str:
        value = scalar(n)
        try:
            return str(value)
        except ValueError:  # an integer of more than 4300 digits (`? 0xfff...`)
            raise yaml.constructor.ConstructorError(
                problem=f"a key must be a name, got {shown(value)}", problem_mark=n.start_mark
            ) from None

    def convert(n: yaml.Node, path: Path_, depth: int) -> Any:
        nonlocal visited
        visited += 1
        if visited > MAX_NODES:
            raise _Limit(
                problem=f"more than {MAX_NODES} values (after alias expansion)",
                problem_mark=n.start_mark,
            )
        if depth > MAX_DEPTH:
            raise _Limit(
                problem=f"nested deeper than {MAX_DEPTH} levels (after alias expansion)",
                problem_mark=n.start_mark,
            )
        marks.setdefault(path, (n.start_mark.line + 1, n.start_mark.column + 1))
        if isinstance(n, yaml.MappingNode):
            out: dict[str, Any] = {}
            for key_node, value_node in n.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    raise yaml.constructor.ConstructorError(
                        problem="a key must be a plain value, not a mapping or a list",
                        problem_mark=key_node.start_mark,
                    )
                key_s = key(key_node)
                kp = (*path, key_s)
                here = (key_node.start_mark.line + 1, key_node.start_mark.column + 1)
                if key_s in out:
                    first = marks[kp]
                    problems.append(
                        f"{source}:{here[0]}:{here[1]}: {_key_text(kp)}: duplicate key "
                        f"(first at line {first[0]})"
                    )
                    continue
                marks[kp] = here
                out[key_s] = convert(value_node, kp, depth + 1)
            return out
        if isinstance(n, yaml.SequenceNode):
            return [convert(item, (*path, str(i)), depth + 1) for i, item in enumerate(n.value)]
        return scalar(n)

    return convert(node, (), 1), marks, problems


def _key_text(path: Path_) -> str:
    """A key path as printed in a problem: dotted, one line (odd characters escaped)."""
    if not path:
        return "(top level)"
    key = ".".join(k if len(k) <= 80 else k[:77] + "..." for k in path)  # a 5,000-char key
    return key if key.isprintable() else ascii(key)[1:-1]


# --- validation ----------------------------------------------------------------------------


class Check:
    """Collects the problems of one file, each with its position (`err`); the helpers below
    report what they refuse and return what they accept."""

    def __init__(self, source: str, marks: dict[Path_, tuple[int, int]]) -> None:
        self.source = source
        self.marks = marks
        self.problems: list[str] = []

    def err(self, path: Path_, message: str) -> None:
        p = path
        while p and p not in self.marks:
            p = p[:-1]
        line, col = self.marks.get(p, (1, 1)) if p else (1, 1)
        self.problems.append(f"{self.source}:{line}:{col}: {_key_text(path)}: {message}")

    def mapping(self, value: Any, path: Path_, allowed: tuple[str, ...]) -> dict[str, Any]:
        if value is None:
            return {}
        if not isinstance(value, dict):
            self.err(path, f"must be a mapping, got {_kind(value)}")
            return {}
        known = frozenset(allowed)  # `in allowed` is quadratic for domains: of 10,000 names
        for key in value:
            if key not in known:
                self.err((*path, key), _unknown_key(key, allowed))
        return {k: v for k, v in value.items() if k in known}

    def typed(self, value: Any, path: Path_, kind: str) -> Any:
        """Return the value if it has the kind ('int', 'float', 'bool', 'str'), else None."""
        raw = value
        ok = {
            "bool": isinstance(value, bool),
            "int": isinstance(value, int) and not isinstance(value, bool),
            "float": isinstance(value, int | float) and not isinstance(value, bool),
            "str": isinstance(value, str),
        }[kind]
        if ok and kind == "float":
            try:
                value = float(value)  # an int of 400 digits does not fit a float
            except OverflowError:
                value = math.inf
            if not math.isfinite(value):
                self.err(path, f"must be a finite number, got {_short(raw)}")
                return None
        if ok:
            return float(value) if kind == "float" else value
        hint = ""
        if kind in ("float", "int") and isinstance(value, str) and _looks_numeric(value):
            hint = " (YAML 1.1 reads this as a string; write e.g. 1.0e+3 or 1000)"
        names = {
            "bool": "true or false",
            "int": "an integer",
            "float": "a number",
            "str": "a string",
        }
        self.err(path, f"must be {names[kind]}, got {_kind(value)} {_short(value)}{hint}")
        return None

    def choice(self, value: Any, path: Path_, options: tuple[str, ...]) -> Any:
        if self.typed(value, path, "str") is None:
            return None
        if value not in options:
            self.err(path, f"must be one of {', '.join(options)}, got {_short(value)}")
            return None
        return value

    def names(self, value: Any, path: Path_) -> list[str]:
        if not isinstance(value, list):
            self.err(path, f"must be a list of domain names, got {_kind(value)}")
            return []
        out: list[str] = []
        seen: set[str] = set()  # not `in out`: quadratic for a long list
        for i, item in enumerate(value):
            if isinstance(item, str) and item:
                if item in seen:
                    self.err((*path, str(i)), f"{_short(item)} is listed twice")
                seen.add(item)
                out.append(item)
            else:
                self.err((*path, str(i)), f"must be a non-empty domain name, got {_short(item)}")
        return out

    def dataclass_fields(self, cls: type, raw: dict[str, Any], path: Path_, skip=()) -> dict:
        """Type-check raw values against a dataclass's field annotations."""
        out = {}
        for f in fields(cls):
            if f.name not in raw or f.name in skip:
                continue
            value = raw[f.name]
            kind = {"float": "float", "int": "int", "bool": "bool", "str": "str"}.get(
                str(f.type).replace("| None", "").strip()
            )
            if str(f.type).endswith("| None") and value is None:
                out[f.name] = None
                continue
            if kind is None:
                continue
            # YAML 1.1 reads an unquoted off/on as a bool: take the word (guard: off)
            word = {False: "off", True: "on"}.get(value) if isinstance(value, bool) else None
            if kind == "str" and word in declaration(f)["choices"]:
                value = word
            checked = self.typed(value, (*path, f.name), kind)
            if checked is not None:
                out[f.name] = checked
        return out

    def declared(self, cls: type, raw: dict[str, Any], path: Path_, skip=()) -> dict:
        """The values of `raw` that fit their fields' declarations (type, choices, range);
        each other one is reported and left out, so its field keeps the default."""
        by_name = {f.name: f for f in fields(cls)}
        out = {}
        for name, value in self.dataclass_fields(cls, raw, path, skip).items():
            problem = check(by_name[name], value)
            if problem is None:
                out[name] = value
            else:
                self.err((*path, name), problem)
        return out

    def report(self, path: Path_, problems: list[tuple[Path_, str]]) -> None:
        """Problems found on an object built from the mapping at `path` (key paths below it)."""
        for key, message in problems:
            self.err((*path, *key), message)


def declared_problems(obj: Any) -> list[tuple[Path_, str]]:
    """(key path, message) for every field of a dataclass instance outside its declared type,
    choices or range: the same rules for an object built in code as for the YAML."""
    out: list[tuple[Path_, str]] = []
    for f in fields(obj):
        problem = check(f, getattr(obj, f.name))
        if problem is not None:
            out.append(((f.name,), problem))
    return out


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    return {dict: "a mapping", list: "a list"}.get(type(value), type(value).__name__)


def _looks_numeric(text: str) -> bool:
    if not text.isascii():  # float() takes other scripts' digits; YAML never does
        return False
    try:
        float(text)
    except ValueError:
        return False
    return True


def _short(value: Any, limit: int = 60) -> str:
    """repr() of a value for a problem, cut to `limit` characters (a number of 400 digits,
    or of 6,000: Python refuses to print that one)."""
    return shown(value, limit)


FILTER_KEYS = tuple(f.name for f in fields(FilterParams))


_Made = dict[tuple[Any, ...], tuple[FilterParams, tuple[tuple[str, str], ...]]]


def _atom(value: Any) -> tuple[str, Any]:
    """A checked value as a key: its type's name and itself (a float as its hex)."""
    return type(value).__name__, value.hex() if type(value) is float else value


def _filter_params(
    chk: Check,
    raw: dict[str, Any],
    path: Path_,
    base: FilterParams,
    grouped: bool = False,
    made: _Made | None = None,
) -> FilterParams:
    """`base` with the values of `raw` (a group's: `group_params`), every problem reported.

    `made`: the parameters already made from this `base`, by their values: 12,400 domains
    of a few kinds of body then cost a few FilterParams and problems(), not 12,400."""
    values = chk.dataclass_fields(FilterParams, raw, path)
    # flat, of atoms (no work for the garbage collector); floats by hex: -0.0 == 0.0 but
    # prints otherwise, and 1 == 1.0 == True
    key = (grouped, *(x for k, v in values.items() for x in (k, *_atom(v))))
    found = made.get(key) if made is not None else None
    if found is None:
        params = group_params(base, values) if grouped else replace(base, **values)
        found = (params, tuple(params.problems(grouped=grouped)))
        if made is not None:
            made[key] = found
    params, problems = found
    for name, message in problems:
        chk.err((*path, name) if name in raw else path, f"{name} {message}")
    return params


def field_names(cls: type) -> tuple[str, ...]:
    """The keys of a section: its dataclass's field names."""
    return tuple(f.name for f in fields(cls))


def top_keys() -> tuple[str, ...]:
    """The keys of the file: Config's own, then one section per registered backend."""
    own = tuple(name for name in field_names(Config) if name not in ("source", "sections"))
    return (*own, *backends.names())


def build(data: Any, source: str, marks: dict[Path_, tuple[int, int]] | None = None) -> Config:
    """Validate already-parsed data; raises ConfigError listing every problem."""
    chk = Check(source, marks or {})
    if data is not None and not isinstance(data, dict):
        chk.err((), f"the file must be a YAML mapping of settings, got {_kind(data)}")
        raise ConfigError(chk.problems)
    top = chk.mapping(data, (), top_keys())
    out: dict[str, Any] = {"source": source}

    if "backend" in top:
        out["backend"] = chk.choice(top["backend"], ("backend",), backends.names())
    out.update(chk.declared(Config, top, (), skip=("backend",)))
    out["sections"] = {
        spec.name: spec.parse(chk, top[spec.name], (spec.name,))
        for spec in backends.specs()
        if spec.name in top
    }
    timing = ("sample_period", "interval")
    if all(key in out or key not in top for key in timing):  # both valid: compare them
        sp = out.get("sample_period", Config.sample_period)
        ratio = out.get("interval", Config.interval) / sp
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            chk.err(("interval",), f"must be a whole multiple of sample_period ({sp:g} s)")

    controller = FilterParams()
    if "controller" in top:
        sec = chk.mapping(top["controller"], ("controller",), FILTER_KEYS)
        controller = _filter_params(chk, sec, ("controller",), controller)
    out["controller"] = controller

    exclude: list[str] = []
    if "exclude" in top and top["exclude"] is not None:
        exclude = chk.names(top["exclude"], ("exclude",))
    out["exclude"] = frozenset(exclude)

    domains: dict[str, FilterParams] = {}
    made: _Made = {}  # from `controller`, shared by domains: and groups:
    if "domains" in top:
        raw = top["domains"]
        secs = chk.mapping(raw, ("domains",), tuple(raw) if isinstance(raw, dict) else ())
        for name, body in secs.items():
            p = ("domains", name)
            sec = chk.mapping(body, p, FILTER_KEYS)
            domains[name] = _filter_params(chk, sec, p, controller, made=made)
            if name in exclude:
                chk.err(p, "is also listed in exclude: it would never be controlled")
    out["domains"] = MappingProxyType(domains)

    groups: list[GroupSpec] = []
    if "groups" in top:
        raw = top["groups"]
        secs = chk.mapping(raw, ("groups",), tuple(raw) if isinstance(raw, dict) else ())
        member_of: dict[str, str] = {}
        for gname, body in secs.items():
            p = ("groups", gname)
            sec = chk.mapping(body, p, ("domains", *FILTER_KEYS))
            if "domains" not in sec:
                chk.err(p, "a group needs a 'domains' list")
                continue
            members = chk.names(sec["domains"], (*p, "domains"))
            if len(members) < 2:
                chk.err((*p, "domains"), "a MIMO group needs at least 2 domains")
            for d in members:
                if d in member_of:
                    chk.err(
                        (*p, "domains"), f"{_short(d)} is already in group {_short(member_of[d])}"
                    )
                member_of[d] = gname
                if d in domains:
                    chk.err(
                        (*p, "domains"),
                        f"{_short(d)} has its own entry under domains:; "
                        "set a grouped domain's parameters on its group",
                    )
                if d in exclude:
                    chk.err((*p, "domains"), f"{_short(d)} is excluded")
            own = {k: v for k, v in sec.items() if k != "domains"}
            params = _filter_params(chk, own, p, controller, grouped=True, made=made)
            groups.append(GroupSpec(gname, tuple(members), params))
    out["groups"] = tuple(groups)

    if "metrics" in top:
        sec = chk.mapping(top["metrics"], ("metrics",), field_names(MetricsConfig))
        vals = chk.declared(MetricsConfig, sec, ("metrics",))
        listen = vals.get("listen")
        if listen and not _valid_listen(listen):
            chk.err(("metrics", "listen"), f'must be HOST:PORT or "", got {_short(listen)}')
        out["metrics"] = MetricsConfig(**vals)

    if out.get("state_file") and not os.path.isabs(out["state_file"]):
        chk.err(("state_file",), f'must be an absolute path or "", got {_short(out["state_file"])}')
        del out["state_file"]
    config = Config(**{k: v for k, v in out.items() if v is not None})
    validate = backends.get(config.backend).validate
    if validate is not None:
        validate(chk, config)
    if chk.problems:
        raise ConfigError(chk.problems)
    return config


def _keep_restart_keys(running: Any, new: Any, prefix: str) -> tuple[Any, list[str]]:
    """`new` with every field declared restart=True back at its running value, nested
    dataclasses (metrics:) included; and the dotted names of those that differed."""
    kept: dict[str, Any] = {}
    changed: list[str] = []
    for f in fields(new):
        was, now = getattr(running, f.name), getattr(new, f.name)
        if was == now:
            continue
        if declaration(f)["restart"]:
            kept[f.name] = was
            changed.append(prefix + f.name)
        elif is_dataclass(now) and type(was) is type(now):
            value, inner = _keep_restart_keys(was, now, f"{prefix}{f.name}.")
            if inner:
                kept[f.name] = value
                changed += inner
    return (replace(new, **kept) if kept else new), changed


def apply_reload(running: Config, new: Config) -> tuple[Config, tuple[str, ...]]:
    """The config a SIGHUP reload runs with: `new`, except the restart-only keys (declared
    restart=True: top-level ones and every backend section's), which keep their running
    values. Also returns the dotted names of those that changed (the caller warns)."""
    config, changed = _keep_restart_keys(running, new, "")
    sections = {}
    for name in config.sections:
        sections[name], inner = _keep_restart_keys(
            running.section(name), new.section(name), f"{name}."
        )
        changed += inner
    return replace(config, sections=sections), tuple(changed)


def _valid_listen(listen: str) -> bool:
    host, sep, port = listen.rpartition(":")
    digits = port.isascii() and port.isdigit() and len(port) <= 5  # not "²" nor "٣"
    return bool(sep and host) and digits and 0 <= int(port) <= 65535 and host.isprintable()


LIST_ALLOWED_UP_TO = 12  # more keys than this: the likely ones and the reference instead


def _unknown_key(key: Any, allowed: tuple[str, ...]) -> str:
    """Every allowed key where there are few; else the close ones (a typo) and the reference,
    so the line stays short however many keys a section has."""
    if len(allowed) <= LIST_ALLOWED_UP_TO:
        return f"unknown key (allowed: {', '.join(allowed)})"
    close = difflib.get_close_matches(str(key)[:100], allowed, n=3)
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    return f"unknown key ({hint}{len(allowed)} keys allowed here: docs/configuration.md)"


def _read(path: str | Path, source: str) -> str:
    """The text of a config file: a regular file of at most MAX_CONFIG_BYTES, UTF-8.

    A FIFO or a device is refused before it is read (files.open_regular). Only
    MAX_CONFIG_BYTES + 1 bytes are read."""
    try:
        fd = open_regular(path)
    except FileNotFoundError:
        raise ConfigError([f"{source}: no such file"]) from None
    except NotRegularFile as exc:
        raise ConfigError([f"{source}: {exc}"]) from None
    except (OSError, ValueError) as exc:
        raise ConfigError([f"{source}: cannot read: {exc}"]) from None
    try:
        _check_size(os.fstat(fd), source)
        chunks, size = [], 0
        while size <= MAX_CONFIG_BYTES:
            chunk = os.read(fd, MAX_CONFIG_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise ConfigError([f"{source}: cannot read: {exc}"]) from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError([f"{source}: larger than {MAX_CONFIG_BYTES} bytes: not a config file"])
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(
            [f"{source}:{line}:{col}: not valid YAML: not UTF-8 (byte {data[exc.start]:#04x})"]
        ) from None


def _check_size(st: os.stat_result, source: str) -> None:
    if st.st_size > MAX_CONFIG_BYTES:
        raise ConfigError(
            [f"{source}: {st.st_size} bytes, larger than {MAX_CONFIG_BYTES}: not a config file"]
        )


def load(path: str | Path) -> Config:
    """Read and validate a config file; raises ConfigError (nothing is half-applied).

    Every problem is `file:line:col: key: what` or, for the whole file, `file: what`; any
    other exception of the validator is reported as a ConfigError too (never a traceback
    for --check, never the end of the daemon on a reload)."""
    source = str(path)
    text = _read(path, source)
    try:
        data, marks, problems = _compose(text, source)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        what = one_line(exc.problem or str(exc))
        raise ConfigError([f"{where}: not valid YAML: {what}"]) from None
    except yaml.YAMLError as exc:  # the reader's: a control character, with its position
        raise ConfigError([f"{source}: not valid YAML: {one_line(str(exc))}"]) from None
    except RecursionError:
        raise ConfigError([f"{source}: not valid YAML: nested too deeply"]) from None
    if data is None:
        raise ConfigError([f"{source}: empty configuration (expected a YAML mapping)"])
    try:
        config = build(data, source, marks)
    except ConfigError as exc:
        raise ConfigError(problems + exc.problems) from None
    except Exception as exc:  # a validator bug: still one clear line, never a traceback
        raise ConfigError([f"{source}: cannot validate: {one_line(repr(exc))}"]) from exc
    if problems:
        raise ConfigError(problems)
    return config
