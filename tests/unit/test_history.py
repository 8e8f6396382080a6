"""The ring buffers behind adaptive's windows (filters/history.py), against plain lists."""

from collections import deque

import numpy as np

from viresad.filters.history import History


def check(h: History, kept: list[deque], n: np.ndarray, rows=slice(None)) -> None:
    values, count = h.window(rows, n[rows])
    for i, row in zip(np.arange(len(kept))[rows], range(len(values)), strict=True):
        want = sorted(list(kept[i])[-int(n[i]) :])
        got = sorted(values[row][~np.isnan(values[row])])
        assert got == want and count[row] == len(want), (i, got, want)


def test_window_is_each_rows_newest_n_through_wraps_resets_and_growth():
    rng = np.random.default_rng(11)
    slots, width = 7, 6
    h = History(slots, width)
    n = np.array([6, 6, 3, 1, 6, 4, 2])  # mixed windows: most rows shorter than the ring
    kept = [deque(maxlen=width) for _ in range(slots)]
    for k in range(40):
        x = rng.normal(size=slots).round(3)
        where = rng.random(slots) < 0.8  # some rows skip an interval
        h.push(slice(None), x, where=where)
        for i in np.flatnonzero(where):
            kept[i].append(x[i])
        if k == 13:
            h.reset(4)
            kept[4].clear()
        if k == 21:  # a longer window joins: more columns, every row's values kept
            h = h.grown(slots + 2, 9)
            kept = [deque(d, maxlen=9) for d in kept] + [deque(maxlen=9) for _ in range(2)]
            n = np.array([*n, 9, 5])
            n[0] = 9
            slots, width = slots + 2, 9
        check(h, kept, n)
    check(h, kept, n, rows=np.array([8, 2, 0]))  # any subset of rows, in any order
    h.push(np.array([8, 2]), np.array([1.5, -2.5]))
    kept[8].append(1.5)
    kept[2].append(-2.5)
    check(h, kept, n)


def test_a_full_row_is_read_without_a_copy():
    h = History(3, 4)
    for x in range(5):
        h.push(slice(None), np.full(3, float(x)))
    values, count = h.window(slice(None), np.full(3, 4))
    assert np.shares_memory(values, h.values)
    assert list(count) == [4, 4, 4]
