"""Replay at fleet scale: columnar I/O (Arrow, Parquet), streaming batches of domains, Dask.

Optional: needs the `fleet` extra (pyarrow; dask[distributed] for `--engine dask`). The
daemon never imports this package, and `viresad replay` on a CSV works without it (the
plain reader of viresad/trace.py); `require_arrow()` turns a missing extra into one line.
"""

from __future__ import annotations

from viresad.trace import TraceError

FLEET_HINT = "install the fleet extra: pip install 'viresad[fleet]'"


def have_arrow() -> bool:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True


def require_arrow(why: str) -> None:
    if not have_arrow():
        raise TraceError(f"{why} needs pyarrow: {FLEET_HINT}")
