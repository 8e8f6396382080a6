"""The layout is the architecture: import contracts (pyproject's [tool.importlinter]) and
the formatter, checked with the tools the test extra installs."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from support.paths import REPO

BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    if found is None:
        pytest.skip(f"{name} not installed (pip install '.[test]')")
    return found


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300)


def test_import_contracts_hold():
    run = _run([_tool("lint-imports"), "--no-cache"])
    assert run.returncode == 0, run.stdout + run.stderr


def test_ruff_lint_is_clean():
    run = _run([_tool("ruff"), "check", "."])
    assert run.returncode == 0, run.stdout + run.stderr


def test_code_follows_the_formatter():
    run = _run([_tool("ruff"), "format", "--check", "."])
    assert run.returncode == 0, run.stdout + run.stderr
