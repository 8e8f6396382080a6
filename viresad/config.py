"""The host configuration (`viresad --config host.yaml`): YAML in, frozen dataclasses out.

Loading is all-or-nothing: every problem is collected and reported with file, line, column
and key path, and nothing starts unless the whole file is valid. PyYAML's traps are caught:
duplicate keys are rejected (PyYAML keeps the last silently), and numbers that YAML 1.1
reads as strings (`1e3`) are reported as such.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import yaml

from viresad.params import FilterParams, GroupSpec, group_params

BACKENDS = ("xen", "fake", "cgroup")
ON_EXIT = ("leave", "restore", "uncap")
LOG_LEVELS = ("debug", "info", "warning", "error")
DEMAND_MODELS = ("constant", "step", "sine", "trace", "wl1", "wl2")


class ConfigError(Exception):
    """One or more problems, each already formatted as `file:line:col: key.path: what`."""

    def __init__(self, problems: list[str]) -> None:
        super().__init__("\n".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class XenConfig:
    xl: str = "/usr/sbin/xl"
    xentop: str = "/usr/sbin/xentop"
    timeout_s: float = 5.0  # per xl call


@dataclass(frozen=True)
class CgroupConfig:
    """Each configured cgroup is a "domain" (KVM guests under machine.slice, containers)."""

    root: str = "/sys/fs/cgroup"  # where cgroups are mounted; v1 or v2 is detected there
    period_us: int = 100_000  # CFS period used when writing a quota
    domains: tuple[tuple[str, str], ...] = ()  # (domain name, cgroup path under the root)


@dataclass(frozen=True)
class DemandConfig:
    """A simulated domain's CPU demand, percent of one pCPU (see backends/fake.py)."""

    model: str = "constant"
    pct: float = 30.0  # constant level; step: level before the step; sine: mean
    step_pct: float = 60.0  # step: level after the step
    at_s: float = 60.0  # step: when
    amplitude_pct: float = 20.0  # sine
    period_s: float = 120.0  # sine
    path: str = ""  # trace: a replay-format CSV
    trace_domain: str = ""  # trace: which domain of the file ("" = the first)
    clients: int = 700  # wl1/wl2: the paper's base client count
    step_clients: int = 500  # wl1/wl2: added at samples 10 and 30 for ~15 samples
    pct_per_client: float = 0.05  # wl1/wl2: CPU demand of one client, %


@dataclass(frozen=True)
class FakeDomainConfig:
    name: str
    vcpus: int = 1
    demand: DemandConfig = field(default_factory=DemandConfig)
    noise_pct: float = 2.0  # std-dev of per-second demand noise
    cap_pct: int = 0  # cap found at start (0 = uncapped)
    service_time_s: float = 0.04  # queue RT model: one request on an idle domain


@dataclass(frozen=True)
class FakeConfig:
    speedup: float = 1.0  # virtual seconds per real second
    seed: int = 1
    rt_model: str = "queue"  # queue (processor sharing) | plant (the authors' simulation)
    domains: tuple[FakeDomainConfig, ...] = (
        FakeDomainConfig("web", demand=DemandConfig(model="wl1")),
    )


@dataclass(frozen=True)
class MetricsConfig:
    listen: str = "127.0.0.1:9717"  # "" disables the endpoint

    @property
    def address(self) -> tuple[str, int] | None:
        if not self.listen:
            return None
        host, _, port = self.listen.rpartition(":")
        return host.strip("[]"), int(port)


@dataclass(frozen=True)
class Config:
    source: str = "<defaults>"
    backend: str = "fake"
    xen: XenConfig = field(default_factory=XenConfig)
    fake: FakeConfig = field(default_factory=FakeConfig)
    cgroup: CgroupConfig = field(default_factory=CgroupConfig)
    sample_period: float = 1.0  # seconds between samples
    interval: float = 5.0  # seconds per control interval
    controller: FilterParams = field(default_factory=FilterParams)
    domains: Mapping[str, FilterParams] = field(default_factory=lambda: MappingProxyType({}))
    groups: tuple[GroupSpec, ...] = ()
    exclude: frozenset[str] = frozenset()
    dry_run: bool = False
    # Skip writes that move a cap by less than this (percent points); 1 = every change.
    min_cap_change: int = 1
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    on_exit: str = "leave"
    log_level: str = "info"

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


class _Loader(yaml.SafeLoader):
    pass


def _compose(text: str, source: str) -> tuple[Any, dict[Path_, tuple[int, int]], list[str]]:
    """Parse YAML into plain data plus the (line, column) of every key path."""
    marks: dict[Path_, tuple[int, int]] = {}
    problems: list[str] = []
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
    finally:
        loader.dispose()
    if node is None:
        return None, marks, problems

    def convert(n: yaml.Node, path: Path_) -> Any:
        marks.setdefault(path, (n.start_mark.line + 1, n.start_mark.column + 1))
        if isinstance(n, yaml.MappingNode):
            out: dict[str, Any] = {}
            for key_node, value_node in n.value:
                key = loader.construct_object(key_node)
                key_s = str(key)
                kp = (*path, key_s)
                here = (key_node.start_mark.line + 1, key_node.start_mark.column + 1)
                if key_s in out:
                    first = marks[kp]
                    problems.append(
                        f"{source}:{here[0]}:{here[1]}: {'.'.join(kp)}: duplicate key "
                        f"(first at line {first[0]})"
                    )
                    continue
                marks[kp] = here
                out[key_s] = convert(value_node, kp)
            return out
        if isinstance(n, yaml.SequenceNode):
            return [convert(item, (*path, str(i))) for i, item in enumerate(n.value)]
        return loader.construct_object(n)

    return convert(node, ()), marks, problems


# --- validation ----------------------------------------------------------------------------


class _Check:
    def __init__(self, source: str, marks: dict[Path_, tuple[int, int]]) -> None:
        self.source = source
        self.marks = marks
        self.problems: list[str] = []

    def err(self, path: Path_, message: str) -> None:
        p = path
        while p and p not in self.marks:
            p = p[:-1]
        line, col = self.marks.get(p, (1, 1)) if p else (1, 1)
        key = ".".join(path) if path else "(top level)"
        self.problems.append(f"{self.source}:{line}:{col}: {key}: {message}")

    def mapping(self, value: Any, path: Path_, allowed: tuple[str, ...]) -> dict[str, Any]:
        if value is None:
            return {}
        if not isinstance(value, dict):
            self.err(path, f"must be a mapping, got {_kind(value)}")
            return {}
        for key in value:
            if key not in allowed:
                self.err((*path, key), f"unknown key (allowed: {', '.join(allowed)})")
        return {k: v for k, v in value.items() if k in allowed}

    def typed(self, value: Any, path: Path_, kind: str) -> Any:
        """Return the value if it has the kind ('int', 'float', 'bool', 'str'), else None."""
        ok = {
            "bool": isinstance(value, bool),
            "int": isinstance(value, int) and not isinstance(value, bool),
            "float": isinstance(value, int | float) and not isinstance(value, bool),
            "str": isinstance(value, str),
        }[kind]
        if ok and kind == "float" and not math.isfinite(value):
            self.err(path, f"must be a finite number, got {value!r}")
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
        self.err(path, f"must be {names[kind]}, got {_kind(value)} {value!r}{hint}")
        return None

    def choice(self, value: Any, path: Path_, options: tuple[str, ...]) -> Any:
        if self.typed(value, path, "str") is None:
            return None
        if value not in options:
            self.err(path, f"must be one of {', '.join(options)}, got {value!r}")
            return None
        return value

    def names(self, value: Any, path: Path_) -> list[str]:
        if not isinstance(value, list):
            self.err(path, f"must be a list of domain names, got {_kind(value)}")
            return []
        out = []
        for i, item in enumerate(value):
            if isinstance(item, str) and item:
                if item in out:
                    self.err((*path, str(i)), f"{item!r} is listed twice")
                out.append(item)
            else:
                self.err((*path, str(i)), f"must be a non-empty domain name, got {item!r}")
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
            checked = self.typed(value, (*path, f.name), kind)
            if checked is not None:
                out[f.name] = checked
        return out


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    return {dict: "a mapping", list: "a list"}.get(type(value), type(value).__name__)


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


FILTER_KEYS = tuple(f.name for f in fields(FilterParams))


def _filter_params(
    chk: _Check, raw: dict[str, Any], path: Path_, base: FilterParams, grouped: bool = False
) -> FilterParams:
    """`base` with the values of `raw` (a group's: `group_params`), every problem reported."""
    values = chk.dataclass_fields(FilterParams, raw, path)
    params = group_params(base, values) if grouped else replace(base, **values)
    for name, message in params.problems(grouped=grouped):
        chk.err((*path, name) if name in raw else path, f"{name} {message}")
    return params


def _positive(chk: _Check, value: Any, path: Path_, kind: str = "float") -> Any:
    v = chk.typed(value, path, kind)
    if v is not None and v <= 0:
        chk.err(path, f"must be > 0, got {v!r}")
        return None
    return v


def _fake(chk: _Check, raw: Any, path: Path_) -> FakeConfig:
    sec = chk.mapping(raw, path, ("speedup", "seed", "rt_model", "domains"))
    out: dict[str, Any] = {}
    if "speedup" in sec and (v := _positive(chk, sec["speedup"], (*path, "speedup"))):
        out["speedup"] = v
    if "seed" in sec and (v := chk.typed(sec["seed"], (*path, "seed"), "int")) is not None:
        out["seed"] = v
    if "rt_model" in sec:
        out["rt_model"] = chk.choice(sec["rt_model"], (*path, "rt_model"), ("queue", "plant"))
    if "domains" in sec:
        dpath = (*path, "domains")
        doms = chk.mapping(sec["domains"], dpath, tuple(sec["domains"] or ()))
        if isinstance(sec["domains"], dict) and not doms:
            chk.err(dpath, "must list at least one simulated domain")
        specs = []
        keys = ("vcpus", "demand", "noise_pct", "cap_pct", "service_time_s")
        for name, body in doms.items():
            p = (*dpath, name)
            d = chk.mapping(body, p, keys)
            vals = chk.dataclass_fields(FakeDomainConfig, d, p, skip=("name", "demand"))
            if vals.get("vcpus", 1) < 1:
                chk.err((*p, "vcpus"), "must be >= 1")
            if vals.get("noise_pct", 0) < 0:
                chk.err((*p, "noise_pct"), "must be >= 0")
            if vals.get("service_time_s", 1.0) <= 0:
                chk.err((*p, "service_time_s"), "must be > 0")
            if not 0 <= vals.get("cap_pct", 0) <= 100 * vals.get("vcpus", 1):
                chk.err((*p, "cap_pct"), "must be in [0, 100 x vcpus]")
            demand = _demand(chk, d.get("demand"), (*p, "demand"))
            specs.append(FakeDomainConfig(name=name, demand=demand, **vals))
        out["domains"] = tuple(specs)
    return FakeConfig(**out)


def _cgroup(chk: _Check, raw: Any, path: Path_) -> CgroupConfig:
    sec = chk.mapping(raw, path, ("root", "period_us", "domains"))
    vals = chk.dataclass_fields(CgroupConfig, sec, path, skip=("domains",))
    if "root" in vals and not Path(vals["root"]).is_absolute():
        chk.err((*path, "root"), f"must be an absolute path, got {vals['root']!r}")
    if not 1000 <= vals.get("period_us", 100_000) <= 1_000_000:
        chk.err((*path, "period_us"), "must be in [1000, 1000000] (the kernel's CFS range)")
    domains: list[tuple[str, str]] = []
    if "domains" in sec:
        dpath = (*path, "domains")
        raw_d = sec["domains"]
        doms = chk.mapping(raw_d, dpath, tuple(raw_d) if isinstance(raw_d, dict) else ())
        for name, rel in doms.items():
            p = (*dpath, name)
            if chk.typed(rel, p, "str") is None:
                continue
            parts = Path(rel).parts
            if not parts or Path(rel).is_absolute() or ".." in parts:
                chk.err(p, f"must be a cgroup path below the root, got {rel!r}")
                continue
            if any(Path(rel) == Path(other) for _, other in domains):
                chk.err(p, f"cgroup {rel!r} is already another domain's")
                continue
            domains.append((name, rel))
    return CgroupConfig(domains=tuple(domains), **vals)


_DEMAND_KEYS = {
    "constant": ("pct",),
    "step": ("pct", "step_pct", "at_s"),
    "sine": ("pct", "amplitude_pct", "period_s"),
    "trace": ("path", "trace_domain"),
    "wl1": ("clients", "step_clients", "pct_per_client"),
    "wl2": ("clients", "step_clients", "pct_per_client"),
}


def _demand(chk: _Check, raw: Any, path: Path_) -> DemandConfig:
    if raw is None:
        return DemandConfig()
    if not isinstance(raw, dict):
        chk.err(path, f"must be a mapping with a 'model' key, got {_kind(raw)}")
        return DemandConfig()
    model = chk.choice(raw.get("model", "constant"), (*path, "model"), DEMAND_MODELS)
    if model is None:
        return DemandConfig()
    sec = chk.mapping(raw, path, ("model", *_DEMAND_KEYS[model]))
    vals = chk.dataclass_fields(DemandConfig, sec, path, skip=("model",))
    for key, v in vals.items():
        if isinstance(v, float) and v < 0:
            chk.err((*path, key), f"must be >= 0, got {v:g}")
    if model == "sine" and vals.get("period_s", 1.0) <= 0:
        chk.err((*path, "period_s"), "must be > 0")
    if model == "trace":
        if not vals.get("path"):
            chk.err((*path, "path"), "a trace demand needs the path of a CSV trace")
        elif not Path(vals["path"]).is_absolute():
            chk.err((*path, "path"), f"must be an absolute path, got {vals['path']!r}")
    return DemandConfig(model=model, **vals)


TOP_KEYS = tuple(f.name for f in fields(Config) if f.name != "source")


def build(data: Any, source: str, marks: dict[Path_, tuple[int, int]] | None = None) -> Config:
    """Validate already-parsed data; raises ConfigError listing every problem."""
    chk = _Check(source, marks or {})
    if data is not None and not isinstance(data, dict):
        chk.err((), f"the file must be a YAML mapping of settings, got {_kind(data)}")
        raise ConfigError(chk.problems)
    top = chk.mapping(data, (), TOP_KEYS)
    out: dict[str, Any] = {"source": source}

    if "backend" in top:
        out["backend"] = chk.choice(top["backend"], ("backend",), BACKENDS)
    if "xen" in top:
        sec = chk.mapping(top["xen"], ("xen",), ("xl", "xentop", "timeout_s"))
        vals = chk.dataclass_fields(XenConfig, sec, ("xen",))
        for tool in ("xl", "xentop"):
            if tool in vals and not Path(vals[tool]).is_absolute():
                chk.err(("xen", tool), f"must be an absolute path, got {vals[tool]!r}")
        if vals.get("timeout_s", 1.0) <= 0:
            chk.err(("xen", "timeout_s"), "must be > 0")
        out["xen"] = XenConfig(**vals)
    if "fake" in top:
        out["fake"] = _fake(chk, top["fake"], ("fake",))
    if "cgroup" in top:
        out["cgroup"] = _cgroup(chk, top["cgroup"], ("cgroup",))
    for key in ("sample_period", "interval"):
        if key in top:
            out[key] = _positive(chk, top[key], (key,))
    sp = out.get("sample_period", Config.sample_period)
    iv = out.get("interval", Config.interval)
    if sp is not None and iv is not None:
        ratio = iv / sp
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            chk.err(("interval",), f"must be a whole multiple of sample_period ({sp:g} s)")
    backend = out.get("backend") or "fake"
    if backend == "xen" and sp is not None and sp != int(sp):
        chk.err(("sample_period",), "must be whole seconds with the xen backend (xentop -d)")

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
    if "domains" in top:
        raw = top["domains"]
        secs = chk.mapping(raw, ("domains",), tuple(raw) if isinstance(raw, dict) else ())
        for name, body in secs.items():
            p = ("domains", name)
            sec = chk.mapping(body, p, FILTER_KEYS)
            domains[name] = _filter_params(chk, sec, p, controller)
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
                    chk.err((*p, "domains"), f"{d!r} is already in group {member_of[d]!r}")
                member_of[d] = gname
                if d in domains:
                    chk.err(
                        (*p, "domains"),
                        f"{d!r} has its own entry under domains:; "
                        "set a grouped domain's parameters on its group",
                    )
                if d in exclude:
                    chk.err((*p, "domains"), f"{d!r} is excluded")
            own = {k: v for k, v in sec.items() if k != "domains"}
            params = _filter_params(chk, own, p, controller, grouped=True)
            groups.append(GroupSpec(gname, tuple(members), params))
    out["groups"] = tuple(groups)

    if "dry_run" in top:
        out["dry_run"] = chk.typed(top["dry_run"], ("dry_run",), "bool")
    if "min_cap_change" in top:
        out["min_cap_change"] = _positive(chk, top["min_cap_change"], ("min_cap_change",), "int")
    if "metrics" in top:
        sec = chk.mapping(top["metrics"], ("metrics",), ("listen",))
        if "listen" in sec and chk.typed(sec["listen"], ("metrics", "listen"), "str") is not None:
            listen = sec["listen"]
            if listen and not _valid_listen(listen):
                chk.err(("metrics", "listen"), f'must be HOST:PORT or "", got {listen!r}')
            out["metrics"] = MetricsConfig(listen)
    if "on_exit" in top:
        out["on_exit"] = chk.choice(top["on_exit"], ("on_exit",), ON_EXIT)
    if "log_level" in top:
        out["log_level"] = chk.choice(top["log_level"], ("log_level",), LOG_LEVELS)

    if chk.problems:
        raise ConfigError(chk.problems)
    return Config(**{k: v for k, v in out.items() if v is not None})


# Changing these needs a restart; a reload keeps the running values.
RESTART_KEYS = ("backend", "xen", "fake", "sample_period", "interval", "metrics")


def apply_reload(running: Config, new: Config) -> tuple[Config, tuple[str, ...]]:
    """The config a SIGHUP reload runs with: `new`, except the restart-only keys, which keep
    their running values. Also returns the dotted names of the restart-only keys that
    changed (the caller warns about each)."""
    kept = {k: getattr(running, k) for k in RESTART_KEYS if getattr(new, k) != getattr(running, k)}
    return replace(new, **kept), tuple(kept)


def _valid_listen(listen: str) -> bool:
    host, sep, port = listen.rpartition(":")
    return bool(sep and host) and port.isdigit() and 0 <= int(port) <= 65535


def load(path: str | Path) -> Config:
    """Read and validate a config file; raises ConfigError (nothing is half-applied)."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError([f"{source}: no such file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{source}: cannot read: {exc}"]) from None
    try:
        data, marks, problems = _compose(text, source)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark else source
        raise ConfigError([f"{where}: not valid YAML: {exc.problem or exc}"]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([f"{source}: not valid YAML: {exc}"]) from None
    if data is None:
        raise ConfigError([f"{source}: empty configuration (expected a YAML mapping)"])
    try:
        config = build(data, source, marks)
    except ConfigError as exc:
        raise ConfigError(problems + exc.problems) from None
    if problems:
        raise ConfigError(problems)
    return config
