"""Configuration: every bad input exits 2 naming file, line and key path; nothing starts."""

import os
import re
import subprocess
import sys
from dataclasses import fields

import pytest
import yaml
from support.bad_inputs import BILLION_LAUGHS, INVALID, LONG_LISTS, NOT_CONFIGS
from support.paths import REPO
from support.scripted import ScriptedBackend

from viresad import config as config_module
from viresad.cli import main
from viresad.clock import ManualClock
from viresad.config import MAX_CONFIG_BYTES, MAX_NODES, Config, ConfigError, load
from viresad.loop import ControlLoop
from viresad.metrics import Metrics
from viresad.params import FilterParams


@pytest.mark.parametrize(("text", "fragments"), INVALID)
def test_invalid_config_is_rejected_with_location(tmp_path, capsys, text, fragments):
    path = tmp_path / "host.yaml"
    path.write_text(text)
    assert main(["--config", str(path), "--check"]) == 2
    err = capsys.readouterr().err
    assert all(line.startswith(f"viresad: error: {path}") for line in err.splitlines()), err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    longest = max(len(line) - len(str(path)) for line in err.splitlines())
    assert longest < 400, err[:1000]  # a value of 5,000 characters is not printed whole


def test_every_problem_is_listed(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text("bogus: 1\ncontroller:\n  c: 3\n  v: -1\non_exit: no\n")
    with pytest.raises(ConfigError) as exc:
        load(path)
    assert len(exc.value.problems) == 4, exc.value.problems


@pytest.mark.parametrize(("label", "make", "message"), NOT_CONFIGS, ids=[c[0] for c in NOT_CONFIGS])
def test_what_is_no_config_file_is_refused_in_one_line(tmp_path, capsys, label, make, message):
    path = tmp_path / "host.yaml"
    make(path)
    # a FIFO no writer ever opens: a blocking open() or read() would hang the test here
    assert main(["--config", str(path), "--check"]) == 2
    assert capsys.readouterr().err == f"viresad: error: {path}{message}\n"


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_file(tmp_path, capsys):
    path = tmp_path / "host.yaml"
    path.write_text("backend: fake\n")
    path.chmod(0)
    assert main(["--config", str(path), "--check"]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_shipped_configs_are_valid():
    for name in ("host.yaml", "demo.yaml"):
        proc = subprocess.run(
            [sys.executable, "-m", "viresad", "--config", str(REPO / "config" / name), "--check"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 0, proc.stderr


def test_values_and_overrides(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text(
        "controller: {filter: kalman, c: 0.7}\n"
        "domains:\n  big: {a_max: 400}\n"
        "groups:\n  app: {domains: [web, db], filter: hinf}\n"
        "metrics: {listen: '[::1]:9100'}\n"
    )
    cfg = load(path)
    assert cfg.params_for("big").a_max == 400 and cfg.params_for("big").c == 0.7
    assert cfg.params_for("other").a_max == 100
    group = cfg.effective_params("web")
    assert group.filter == "hinf" and group.theta == 0.1  # the paper's MIMO theta
    assert cfg.metrics.address == ("::1", 9100)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("cgroup:\n  domains: {web: .}\n", "below the root"),
        ("cgroup:\n  domains: {web: /abs}\n", "below the root"),
        ("cgroup:\n  domains: {web: a/../..}\n", "below the root"),
        ("cgroup:\n  domains: {web: a/b, db: a/b/}\n", "already another domain's"),
        ("cgroup:\n  period_us: 10\n", "period_us: must be an integer in [100000, "),
        ("cgroup:\n  root: sys/fs\n", "absolute path"),
    ],
)
def test_invalid_cgroup_sections(tmp_path, capsys, text, fragment):
    path = tmp_path / "host.yaml"
    path.write_text(text)
    assert main(["--config", str(path), "--check"]) == 2
    assert fragment in capsys.readouterr().err


# --- what the loader reads is bounded (issue 12) -------------------------------------------


def _problems(path) -> list[str]:
    with pytest.raises(ConfigError) as exc:
        load(path)
    return exc.value.problems


def test_a_file_that_grows_past_the_limit_after_stat_is_cut_and_refused(tmp_path, monkeypatch):
    path = tmp_path / "host.yaml"
    path.write_bytes(b"#" * (MAX_CONFIG_BYTES + 10))
    real_stat = os.stat

    def small_stat(p, *a, **kw):  # the size seen before open: under the limit
        st = real_stat(p, *a, **kw)
        return os.stat_result((st.st_mode, *st[1:6], 10, *st[7:]))

    monkeypatch.setattr(config_module.os, "stat", small_stat)
    monkeypatch.setattr(config_module.os, "fstat", lambda fd: small_stat(path))
    assert _problems(path) == [f"{path}: larger than {MAX_CONFIG_BYTES} bytes: not a config file"]


def test_an_alias_bomb_is_refused(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text(BILLION_LAUGHS)  # 9^9 = 387 million strings once expanded
    [problem] = _problems(path)
    assert re.fullmatch(
        rf"{re.escape(str(path))}:\d+:\d+: not valid YAML: more than {MAX_NODES} values "
        r"\(after alias expansion\)",
        problem,
    ), problem


@pytest.mark.parametrize("text", LONG_LISTS)
def test_a_flat_file_past_the_value_limit_is_refused_as_it_is_composed(tmp_path, monkeypatch, text):
    """The composer stops at MAX_NODES values: the rest of the file is never made into nodes
    (a 1 MiB list cost 2.7 s and 214 MB when the limit applied to the whole tree)."""
    path = tmp_path / "host.yaml"
    path.write_text(text)
    made = 0
    for cls in (yaml.nodes.ScalarNode, yaml.nodes.CollectionNode):

        def counting_init(self, *args, real_init=cls.__init__, **kwargs):
            nonlocal made
            made += 1
            real_init(self, *args, **kwargs)

        monkeypatch.setattr(cls, "__init__", counting_init)
    [problem] = _problems(path)
    assert f"not valid YAML: more than {MAX_NODES} values" in problem, problem
    assert made <= MAX_NODES + 10, made


def test_a_bom_and_crlf_are_read(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_bytes(b"\xef\xbb\xbfbackend: fake\r\ninterval: 10\r\n")
    assert load(path).interval == 10


def test_a_reload_never_ends_the_daemon_whatever_the_loader_raises(tmp_path, monkeypatch, caplog):
    from viresad import daemon

    metrics = Metrics(process=False)
    loop = ControlLoop(Config(), ScriptedBackend(ManualClock()), ManualClock(), metrics)
    for exc in (RecursionError("deep"), MemoryError(), ValueError("x"), KeyError("k")):

        def crash(_path, exc=exc):
            raise exc

        monkeypatch.setattr(daemon, "load", crash)
        daemon._reload(loop, str(tmp_path / "host.yaml"), metrics)
    invalid = metrics.registry.get_sample_value(
        "viresad_config_reloads_total", {"result": "invalid"}
    )
    assert invalid == 4 and loop.config == Config()
    assert "reload rejected, keeping the running config" in caplog.text


def test_domains_with_the_same_body_each_get_their_own_problems(tmp_path):
    """The parameters of equal bodies are made once (build's `made`): each domain still has
    its own messages, and values equal in Python but printed otherwise are kept apart."""
    path = tmp_path / "host.yaml"
    path.write_text(
        "domains:\n  a: {a_min: 0.0}\n  b: {a_min: -0.0}\n  c: {a_min: 0.0}\n"
        "  d: {c: 1, a_max: 200}\n  e: {c: 1.0, a_max: 200}\n"
    )
    assert _problems(path) == [
        f"{path}:2:7: domains.a.a_min: a_min must be in (0, 409600], got 0.0",
        f"{path}:3:7: domains.b.a_min: a_min must be in (0, 409600], got -0.0",
        f"{path}:4:7: domains.c.a_min: a_min must be in (0, 409600], got 0.0",
    ]
    path.write_text("domains:\n  d: {c: 1, a_max: 200}\n  e: {c: 1.0, a_max: 200}\n")
    config = load(path)
    assert config.params_for("d") == config.params_for("e")
    assert config.params_for("d").a_max == 200.0


def test_an_unknown_controller_key_names_the_close_ones_not_all_thirty(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text("controller:\n  filtr: kalman\n  zzzz: 1\n")
    with pytest.raises(ConfigError) as exc:
        load(path)
    typo, stranger = exc.value.problems
    assert typo.endswith(
        "controller.filtr: unknown key (did you mean filter? "
        f"{len(fields(FilterParams))} keys allowed here: docs/configuration.md)"
    )
    assert "did you mean" not in stranger and "docs/configuration.md" in stranger
