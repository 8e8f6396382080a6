"""SIGHUP reload: keys declared restart=True (top-level ones and every registered backend
section's) keep their running values, with a warning; the others are taken."""

from __future__ import annotations

import logging
from dataclasses import fields, is_dataclass, replace
from typing import Any

import pytest

from viresad import backends
from viresad.backends.fake import FakeBackend
from viresad.clock import ManualClock
from viresad.config import Config, apply_reload, build
from viresad.declare import declaration
from viresad.loop import ControlLoop
from viresad.metrics import Metrics


def restart_paths() -> list[tuple[str, ...]]:
    """Every restart-only key, read from the declarations: a new one is covered as it is
    declared, a new backend's as it registers."""
    paths: list[tuple[str, ...]] = []

    def walk(obj: Any, prefix: tuple[str, ...]) -> None:
        for f in fields(obj):
            value = getattr(obj, f.name)
            if declaration(f)["restart"]:
                paths.append((*prefix, f.name))
            elif is_dataclass(value):
                walk(value, (*prefix, f.name))

    config = Config()
    walk(config, ())
    for name, section in config.sections.items():
        walk(section, (name,))
    return paths


def changed(value: Any) -> Any:
    """Some other value of the same kind (apply_reload compares, it does not validate)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int | float):
        return value + 1
    if isinstance(value, str):
        return value + "-changed"
    if isinstance(value, tuple):
        return (*value, value[0]) if value else (("changed", "changed"),)
    raise AssertionError(f"no other value for {value!r}")


def with_value(obj: Any, path: tuple[str, ...], value: Any) -> Any:
    if len(path) == 1:
        return replace(obj, **{path[0]: value})
    return replace(obj, **{path[0]: with_value(getattr(obj, path[0]), path[1:], value)})


def get(config: Config, path: tuple[str, ...]) -> Any:
    obj: Any = config.section(path[0]) if path[0] in config.sections else config
    for key in path[1:] if path[0] in config.sections else path:
        obj = getattr(obj, key)
    return obj


def changing(config: Config, path: tuple[str, ...]) -> Config:
    value = changed(get(config, path))
    if path[0] in config.sections:
        section = with_value(config.section(path[0]), path[1:], value)
        return config.with_sections(**{path[0]: section})
    return with_value(config, path, value)


def test_every_backend_section_has_restart_keys() -> None:
    paths = restart_paths()
    for name in backends.names():
        assert any(p[0] == name for p in paths), name
    assert ("cgroup", "domains") in paths  # the section a reload once took silently
    assert {("backend",), ("sample_period",), ("interval",), ("metrics", "listen")} <= set(paths)


@pytest.mark.parametrize("path", restart_paths(), ids=".".join)
def test_a_restart_only_key_keeps_its_running_value(path: tuple[str, ...]) -> None:
    running = build({"dry_run": True}, "running")
    new = replace(changing(running, path), dry_run=False)
    assert get(new, path) != get(running, path)
    config, kept = apply_reload(running, new)
    assert kept == (".".join(path),)
    assert get(config, path) == get(running, path)
    assert config.dry_run is False  # the rest of the new file is taken
    assert config.sections.keys() == running.sections.keys()


def test_a_reload_takes_every_other_key() -> None:
    running = build({}, "running")
    new = build(
        {
            "controller": {"filter": "kalman"},
            "exclude": ["backup"],
            "dry_run": True,
            "min_cap_change": 3,
            "on_exit": "restore",
            "log_level": "debug",
        },
        "new",
    )
    config, kept = apply_reload(running, new)
    assert (config, kept) == (new, ())


def test_a_reload_changing_the_cgroup_section_warns_and_keeps_it(caplog) -> None:
    running = build({"cgroup": {"domains": {"web": "machine.slice/web"}}}, "running")
    new = build(
        {"cgroup": {"domains": {"web": "machine.slice/other"}, "period_us": 200_000}}, "new"
    )
    fake = running.section("fake")
    clock = ManualClock()
    loop = ControlLoop(running, FakeBackend(fake, clock), clock, Metrics(process=False))
    with caplog.at_level(logging.WARNING, logger="viresad"):
        loop.apply_config(new)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("cgroup.period_us changed; restart viresad" in m for m in warned), warned
    assert any("cgroup.domains changed; restart viresad" in m for m in warned), warned
    assert loop.config.section("cgroup") == running.section("cgroup")
