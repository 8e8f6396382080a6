"""Configuration: every bad input exits 2 naming file, line and key path; nothing starts."""

import os
import re
import subprocess
import sys

import pytest
import yaml
from support.bad_inputs import INVALID
from support.paths import REPO
from support.scripted import ScriptedBackend

from viresad import config as config_module
from viresad.cli import main
from viresad.clock import ManualClock
from viresad.config import MAX_CONFIG_BYTES, MAX_DEPTH, MAX_NODES, Config, ConfigError, load
from viresad.loop import ControlLoop
from viresad.metrics import Metrics


@pytest.mark.parametrize(("text", "fragments"), INVALID)
def test_invalid_config_is_rejected_with_location(tmp_path, capsys, text, fragments):
    path = tmp_path / "host.yaml"
    path.write_text(text)
    assert main(["--config", str(path), "--check"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err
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


def test_missing_unreadable_and_binary_files(tmp_path, capsys):
    assert main(["--config", str(tmp_path / "nope.yaml"), "--check"]) == 2
    assert "no such file" in capsys.readouterr().err
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"backend: fake\n\xff\xfe\x00\x01")
    assert main(["--config", str(binary), "--check"]) == 2
    assert f"{binary}:2:1: not valid YAML: not UTF-8 (byte 0xff)" in capsys.readouterr().err
    directory = tmp_path / "dir.yaml"
    directory.mkdir()
    assert main(["--config", str(directory), "--check"]) == 2
    assert "is a directory, not a regular file" in capsys.readouterr().err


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


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "host.yaml"
    os.mkfifo(fifo)
    # no writer ever opens it: a blocking open() or read() would hang the test here
    assert _problems(fifo) == [f"{fifo}: is a FIFO, not a regular file"]


@pytest.mark.parametrize(("device", "kind"), [("/dev/zero", "a character device")])
def test_a_device_is_refused(device, kind):
    assert _problems(device) == [f"{device}: is {kind}, not a regular file"]


def test_a_file_over_the_size_limit_is_refused_unread(tmp_path):
    big = tmp_path / "host.yaml"
    with big.open("wb") as fh:  # 50 MB, sparse: refused from its size
        fh.truncate(50 * 1024 * 1024)
    [problem] = _problems(big)
    assert problem == f"{big}: 52428800 bytes, larger than {MAX_CONFIG_BYTES}: not a config file"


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


BILLION_LAUGHS = "a: &a ['lol','lol','lol','lol','lol','lol','lol','lol','lol']\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{','.join(['*' + chr(97 + i)] * 9)}]\n" for i in range(8)
)


def test_an_alias_bomb_is_refused(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text(BILLION_LAUGHS)  # 9^9 = 387 million strings once expanded
    [problem] = _problems(path)
    assert re.fullmatch(
        rf"{re.escape(str(path))}:\d+:\d+: not valid YAML: more than {MAX_NODES} values "
        r"\(after alias expansion\)",
        problem,
    ), problem


@pytest.mark.parametrize(
    "text",
    [
        "exclude: [" + "a," * (4 * MAX_NODES) + "a]\n",  # flow, 0.4 MB
        "exclude:\n" + "- a\n" * (4 * MAX_NODES),  # block
        "exclude: [" + "{}," * (4 * MAX_NODES) + "{}]\n",
    ],
)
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


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("a: " + "[" * 100 + "]" * 100 + "\n", f"nested deeper than {MAX_DEPTH} levels"),
        ("a: " + "[" * 5000 + "]" * 5000 + "\n", "nest"),  # libyaml stops at 1000 levels itself
        ("a:\n" + "".join(" " * i + f"k{i}:\n" for i in range(1, 60)), "nested deeper than"),
        ("a: &x [*x]\n", "after alias expansion"),  # a cycle
        ("? [a, b]\n: 1\n", "a key must be a plain value"),
        ("controller: {p0: 2020-13-45}\n", "cannot read the value '2020-13-45'"),
        ("controller: {p0: !!int xyz}\n", "cannot read the value 'xyz'"),
        ("controller: {p0: !!int ''}\n", "cannot read the value ''"),
        ("controller: {clamp_state: !!bool maybe}\n", "cannot read the value 'maybe'"),
        ("controller: {p0: !!python/object:os.system x}\n", "could not determine a constructor"),
        ("controller: {p0: " + "1" * 5000 + "}\n", "cannot read the value"),
        ("backend: fake\n\x00\n", "not valid YAML"),
    ],
)
def test_yaml_that_once_crashed_or_hung_the_validator(tmp_path, text, fragment):
    path = tmp_path / "host.yaml"
    path.write_text(text)
    problems = _problems(path)
    assert any(fragment in p for p in problems), problems
    assert all(p.startswith(f"{path}:") and "\n" not in p for p in problems)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("controller: {p0: " + "1" * 400 + "}\n", "controller.p0: must be a finite number"),
        ("controller: {p0: 1" + "0" * 400 + ".0}\n", "controller.p0: must be a finite number"),
        ("sample_period: 1e400\n", "YAML 1.1 reads this as a string"),
        ("metrics: {listen: 'localhost:²'}\n", "metrics.listen: must be HOST:PORT"),
        ("metrics: {listen: 'localhost:٩٧١٧'}\n", "metrics.listen: must be HOST:PORT"),
        ("metrics: {listen: 9717}\n", "metrics.listen: must be a string"),
        ('"a\\nb": 1\n', "a\\nb: unknown key"),
    ],
)
def test_numbers_and_strings_that_once_crashed_the_validator(tmp_path, text, fragment):
    path = tmp_path / "host.yaml"
    path.write_text(text, encoding="utf-8")
    problems = _problems(path)
    assert any(fragment in p for p in problems), problems
    assert all("\n" not in p and len(p) < 400 for p in problems)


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
