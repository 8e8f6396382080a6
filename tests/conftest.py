from pathlib import Path

import pytest
from support.paths import shared_path


@pytest.fixture
def shared_dir() -> Path:
    path = shared_path()
    if not (path / "data").is_dir():
        pytest.skip(f"shared reference data not found at {path} (set VIRESAD_SHARED)")
    return path
