"""The backend registry (viresad/backends/__init__.py): every backend is one module that
registers its name, config section, factory and restart keys; config loading, the daemon
and `--check` find it there."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

import pytest
from support.paths import MOCK_XEN

from viresad import backends
from viresad.backends import BackendSpec
from viresad.backends.fake import (
    DemandConfig,
    FakeBackend,
    FakeConfig,
    FakeDomainConfig,
    domain_problems,
)
from viresad.cli import main
from viresad.clock import Clock, ManualClock
from viresad.config import (
    Check,
    Config,
    ConfigError,
    MetricsConfig,
    Path_,
    build,
    field_names,
)
from viresad.daemon import make_backend
from viresad.declare import declaration, setting

# the names of the built-in modules: a new backend adds its module there, not here
BUILTIN = tuple(module.rpartition(".")[2] for module in backends.BUILTIN)


def test_builtin_backends_are_registered_in_order() -> None:
    assert backends.names() == BUILTIN
    assert [spec.name for spec in backends.specs()] == list(BUILTIN)
    with pytest.raises(KeyError, match=f"registered: {', '.join(BUILTIN)}"):
        backends.get("hyperv")


@pytest.mark.parametrize("name", BUILTIN)
def test_each_section_is_a_declared_frozen_dataclass(name: str) -> None:
    spec = backends.get(name)
    section = spec.section()  # every key has a default
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(section, fields(section)[0].name, None)
    for f in fields(section):
        assert declaration(f)["help"], f"{name}.{f.name} has no help text"
    assert spec.restart_keys  # the section configures the backend, made once at start
    assert Config().section(name) == section  # absent from the file: the defaults


def test_top_level_settings_have_help() -> None:
    top = ("backend", "sample_period", "interval", "exclude", "dry_run", "min_cap_change")
    top += ("on_exit", "log_level")
    for f in fields(Config):
        if f.name in top:
            assert declaration(f)["help"], f.name
    assert all(declaration(f)["help"] for f in fields(MetricsConfig))


@pytest.mark.parametrize("name", BUILTIN)
def test_each_section_parses_under_its_name(name: str) -> None:
    assert build({name: {}}, "t").section(name) == backends.get(name).section()
    assert build({name: None}, "t").section(name) == backends.get(name).section()
    with pytest.raises(ConfigError) as exc:
        build({name: {"bogus": 1}}, "t")
    allowed = ", ".join(field_names(backends.get(name).section))
    assert exc.value.problems == [f"t:1:1: {name}.bogus: unknown key (allowed: {allowed})"]


def test_sections_by_name_defaults_filled_in() -> None:
    fake = FakeConfig(seed=7)
    config = Config(sections={"fake": fake})
    assert list(config.sections) == list(BUILTIN)
    assert config.section("fake") is fake
    assert config.section("xen") == backends.get("xen").section()
    assert config.with_sections(fake=FakeConfig()).section("fake") == FakeConfig()
    with pytest.raises(ValueError, match="no backend named 'nope'"):
        Config(sections={"nope": fake})
    with pytest.raises(TypeError, match="FakeConfig"):
        Config(sections={"fake": backends.get("xen").section()})


def test_make_backend_uses_the_registered_factory() -> None:
    backend, _ = make_backend(build({"fake": {"speedup": 10}}, "t"))
    try:
        assert isinstance(backend, FakeBackend) and backend.name == "fake"
        assert backend.collectors() == ()
    finally:
        backend.close()


# --- one rule in one place ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "key", "fragment"),
    [
        (FakeDomainConfig("Domain-0"), (), "reserved"),
        (FakeDomainConfig(""), (), "must not be empty"),
        (FakeDomainConfig("a", vcpus=0), ("vcpus",), "in [1, 4096]"),
        (FakeDomainConfig("a", cap_pct=150), ("cap_pct",), "100 x vcpus"),
        (FakeDomainConfig("a", noise_pct=-1.0), ("noise_pct",), "in [0, "),
        (FakeDomainConfig("a", demand=DemandConfig(model="wave")), ("demand", "model"), "one of"),
        (FakeDomainConfig("a", demand=DemandConfig(model="trace")), ("demand", "path"), "path"),
        (
            FakeDomainConfig("a", demand=DemandConfig(model="sine", period_s=0.0)),
            ("demand", "period_s"),
            "in (0, ",
        ),
    ],
)
def test_a_fake_domain_rule_holds_in_code_and_in_yaml(spec, key, fragment) -> None:
    ((where, message),) = domain_problems(spec)
    assert where == key and fragment in message
    with pytest.raises(ValueError, match=r"fake\.domains"):
        FakeBackend(FakeConfig(domains=(spec,)), ManualClock())
    body = {
        f.name: getattr(spec, f.name)
        for f in fields(spec)
        if f.name not in ("name", "demand") and getattr(spec, f.name) != f.default
    }
    demand = {f.name: getattr(spec.demand, f.name) for f in fields(spec.demand)}
    body["demand"] = {k: v for k, v in demand.items() if v != DemandConfig.__dict__.get(k)}
    body["demand"].setdefault("model", "constant")
    with pytest.raises(ConfigError) as exc:
        build({"fake": {"domains": {spec.name: body}}}, "t")
    path = ".".join(("fake", "domains", spec.name, *key))
    assert any(f": {path}: " in p and fragment in p for p in exc.value.problems), exc.value


def test_backend_constructors_apply_the_section_rules() -> None:
    from viresad.backends.cgroup import CgroupBackend, CgroupConfig
    from viresad.backends.xen import XenBackend

    with pytest.raises(ValueError, match=r"cgroup\.period_us"):
        CgroupBackend(CgroupConfig(period_us=999))
    with pytest.raises(ValueError, match=r"cgroup\.root: must be an absolute path"):
        CgroupBackend(CgroupConfig(root="sys/fs/cgroup"))
    with pytest.raises(ValueError, match="timeout_s"):
        XenBackend("/usr/sbin/xl", "/usr/sbin/xentop", timeout_s=-1.0)
    with pytest.raises(ValueError, match=r"fake\.seed"):
        FakeBackend(FakeConfig(seed=1.5), ManualClock())  # type: ignore[arg-type]


def test_xen_requires_whole_second_samples_other_backends_do_not() -> None:
    assert build({"backend": "fake", "sample_period": 0.5}, "t").sample_period == 0.5
    with pytest.raises(ConfigError, match="sample_period: must be whole seconds"):
        build({"backend": "xen", "sample_period": 0.5}, "t")


# --- --check -----------------------------------------------------------------------------


def check(tmp_path, capsys, text: str) -> tuple[int, str, str]:
    path = tmp_path / "host.yaml"
    path.write_text(text)
    rc = main(["--config", str(path), "--check"])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_check_warns_about_missing_xen_tools_but_accepts_the_file(tmp_path, capsys) -> None:
    rc, out, err = check(tmp_path, capsys, "backend: xen\nxen: {xl: /nonexistent/xl}\n")
    assert rc == 0 and "configuration is valid" in out
    assert "warning:" in err and "xen.xl: /nonexistent/xl is not an executable file" in err
    tools = f"backend: xen\nxen: {{xl: {MOCK_XEN / 'xl'}, xentop: {MOCK_XEN / 'xentop'}}}\n"
    rc, out, err = check(tmp_path, capsys, tools)
    assert (rc, err) == (0, "") and "configuration is valid" in out


def test_check_warns_without_a_cgroup_controller(tmp_path, capsys) -> None:
    rc, out, err = check(tmp_path, capsys, f"backend: cgroup\ncgroup: {{root: {tmp_path}}}\n")
    assert rc == 0 and "configuration is valid" in out
    assert "cgroup.root: no cgroup cpu controller" in err


def test_check_still_refuses_an_invalid_file(tmp_path, capsys) -> None:
    rc, out, err = check(tmp_path, capsys, "backend: xen\nxen: {timeout_s: 0}\n")
    assert rc == 2 and out == "" and "xen.timeout_s" in err


# --- a new backend is one module -----------------------------------------------------------


@dataclass(frozen=True)
class ToyConfig:
    hosts: int = setting(1, "How many simulated hosts.", minimum=1, restart=True)
    label: str = setting("toy", "Shown nowhere.")


def _toy_parse(chk: Check, raw: Any, path: Path_) -> ToyConfig:
    sec = chk.mapping(raw, path, field_names(ToyConfig))
    return ToyConfig(**chk.declared(ToyConfig, sec, path))


def _toy_create(config: Config) -> tuple[FakeBackend, Clock]:
    clock = ManualClock()
    hosts = config.section("toy").hosts
    domains = tuple(FakeDomainConfig(f"toy-{i}") for i in range(hosts))
    return FakeBackend(FakeConfig(domains=domains), clock), clock


@pytest.fixture
def toy(monkeypatch: pytest.MonkeyPatch) -> BackendSpec:
    monkeypatch.setattr(backends, "_registry", dict(backends._registry))
    spec = BackendSpec("toy", ToyConfig, parse=_toy_parse, create=_toy_create)
    backends.register(spec)
    return spec


def test_a_registered_backend_needs_nothing_else(toy: BackendSpec) -> None:
    assert backends.names() == (*BUILTIN, "toy")
    assert Config().section("toy") == ToyConfig()
    config = build({"backend": "toy", "toy": {"hosts": 3}}, "t")
    assert config.section("toy") == ToyConfig(hosts=3)
    backend, _ = make_backend(config)
    backend.start()
    assert [d.ref.name for d in backend.poll().domains][1:] == ["toy-0", "toy-1", "toy-2"]
    with pytest.raises(ConfigError, match=r"toy\.hosts: must be an integer >= 1"):
        build({"toy": {"hosts": 0}}, "t")
    with pytest.raises(ValueError, match="already registered"):
        backends.register(dataclasses.replace(toy, create=lambda c: _toy_create(c)))
