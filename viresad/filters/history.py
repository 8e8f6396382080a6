"""Per-domain histories of the last few values, one row per bank slot, as ring buffers.

adaptive.py's headroom (the quantiles of a window of errors) does not depend on the order
of the values, so a new value overwrites the oldest in place instead of
shifting the whole row: at 10,000 domains and 48 values the shift cost more than the sort.
Empty places hold NaN (a pushed value is never NaN: the bank starts a domain over instead).
Rows fill from column 0, so a row that has never wrapped has its NaNs at its end and as many
values as its next column says; a row whose window is shorter than the ring is masked when
read.
"""

from __future__ import annotations

import numpy as np


class History:
    """`width` values per slot; `window` reads each row's newest n of them."""

    def __init__(self, capacity: int, width: int) -> None:
        self.values = np.full((capacity, width), np.nan)
        self.next_col = np.zeros(capacity, dtype=np.int64)  # where each row writes next

    @property
    def width(self) -> int:
        return self.values.shape[1]

    def reset(self, slot: int | np.ndarray) -> None:
        self.values[slot] = np.nan
        self.next_col[slot] = 0

    def push(
        self, rows: slice | np.ndarray, x: np.ndarray, where: np.ndarray | None = None
    ) -> None:
        """x joins rows' histories (only where `where`), overwriting each row's oldest."""
        if self.width == 0:  # no domain keeps this history
            return
        idx = np.arange(*rows.indices(len(self.next_col))) if isinstance(rows, slice) else rows
        if where is not None and not where.all():
            idx, x = idx[where], x[where]
        col = self.next_col[idx]
        self.values.reshape(-1)[idx * self.width + col] = x  # the flat array: one scatter
        col += 1
        col[col == self.width] = 0
        self.next_col[idx] = col

    def count(self, rows: slice | np.ndarray) -> np.ndarray:
        """How many values each row holds (at most width): a row that has not wrapped, as
        many as its next column says."""
        if self.width == 0:
            return np.zeros(len(self.next_col[rows]), dtype=np.int64)
        return np.where(np.isnan(self.values[rows, -1]), self.next_col[rows], self.width)

    def window(self, rows: slice | np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each row's newest n values (at most width), NaN elsewhere, and how many there are:
        a view of the ring where every row keeps it all."""
        values = self.values[rows]
        width = self.width
        if width == 0:
            return values, np.zeros(len(values), dtype=np.int64)
        filled = self.count(rows)
        short = np.flatnonzero(n < width)
        if len(short):  # a host mixing windows: mask what is older than each row's window
            newest = (self.next_col[rows][short] - 1) % width
            age = (newest[:, None] - np.arange(width)[None, :]) % width
            values = values.copy()
            part = values[short]
            part[age >= n[short][:, None]] = np.nan
            values[short] = part
        return values, np.minimum(filled, n)

    def grown(self, capacity: int, width: int) -> History:
        """A copy with more slots or columns. Each row's values move to its first columns,
        oldest first, so that the next write follows the newest."""
        out = History(capacity, width)
        old, rows = self.width, len(self.next_col)
        if old:
            written = np.isfinite(self.values)
            wrapped = written[:, -1]
            # oldest first: a wrapped row starts at its next column, an unwrapped one at 0
            start = np.where(wrapped, self.next_col, 0)
            order = (start[:, None] + np.arange(old)[None, :]) % old
            out.values[:rows, :old] = np.take_along_axis(self.values, order, axis=1)
            out.next_col[:rows] = np.where(wrapped, old, self.next_col) % width
        return out
