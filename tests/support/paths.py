"""Where the tests find the repository, their data and the shared reference material."""

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TESTS = REPO / "tests"
DATA = TESTS / "data"
MOCK_XEN = TESTS / "support" / "mock_xen"


def shared_path() -> Path:
    """The project's shared reference material; override with VIRESAD_SHARED."""
    return Path(os.environ.get("VIRESAD_SHARED", REPO.parent / "shared"))
