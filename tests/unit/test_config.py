"""Configuration: every bad input exits 2 naming file, line and key path; nothing starts."""

import os
import subprocess
import sys

import pytest
from support.bad_inputs import INVALID
from support.paths import REPO

from viresad.cli import main
from viresad.config import ConfigError, load


@pytest.mark.parametrize(("text", "fragments"), INVALID)
def test_invalid_config_is_rejected_with_location(tmp_path, capsys, text, fragments):
    path = tmp_path / "host.yaml"
    path.write_text(text)
    assert main(["--config", str(path), "--check"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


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
    binary.write_bytes(b"\xff\xfe\x00\x01")
    assert main(["--config", str(binary), "--check"]) == 2
    assert "cannot read" in capsys.readouterr().err
    directory = tmp_path / "dir.yaml"
    directory.mkdir()
    assert main(["--config", str(directory), "--check"]) == 2
    assert "cannot read" in capsys.readouterr().err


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
        ("cgroup:\n  period_us: 10\n", "period_us: must be an integer in [1000, "),
        ("cgroup:\n  root: sys/fs\n", "absolute path"),
    ],
)
def test_invalid_cgroup_sections(tmp_path, capsys, text, fragment):
    path = tmp_path / "host.yaml"
    path.write_text(text)
    assert main(["--config", str(path), "--check"]) == 2
    assert fragment in capsys.readouterr().err
