import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"


def shared_path() -> Path:
    """The project's shared reference material; override with VIRESAD_SHARED."""
    return Path(os.environ.get("VIRESAD_SHARED", REPO.parent / "shared"))


@pytest.fixture
def shared_dir() -> Path:
    path = shared_path()
    if not (path / "data").is_dir():
        pytest.skip(f"shared reference data not found at {path} (set VIRESAD_SHARED)")
    return path
