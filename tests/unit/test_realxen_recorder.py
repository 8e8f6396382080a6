"""realxen/recorder.py, the real-Xen suite's witness in Dom0, against a scripted xentop: a
consumer slower than xentop (a loaded Dom0's `xl` listing) gets the newest frame, never a
backlog of old ones stamped late; the caps are listed at most once per period and every row
carries the newest listing."""

from __future__ import annotations

import io
import itertools
import json
import sys
import time

from support.paths import REPO

sys.path.insert(0, str(REPO))  # realxen/ is a top-level folder, not part of the package
from realxen import recorder

# xentop -b's layout: a header per frame, then one row per domain (CPU(%) is the 4th field);
# here CPU(%) counts the frames, so a row says which frame it came from
FAKE_XENTOP = """
import sys, time
for n in range(1, 100000):
    print("      NAME  STATE   CPU(sec) CPU(%)     MEM(k)")
    print(f"  Domain-0 -----r        12 {n}.0     786432")
    print(f"    steady --b---         3 {n}.0      98304")
    sys.stdout.flush()
    time.sleep(PERIOD)
"""


def xentop(period_s: float) -> list[str]:
    return [sys.executable, "-c", FAKE_XENTOP.replace("PERIOD", repr(period_s))]


def test_frames_skip_the_first_and_are_stamped_when_printed():
    before = time.time()
    gen = recorder.frames(xentop(0.01))
    stamps, counts = [], []
    for _ in range(3):
        t, frame = next(gen)
        stamps.append(t)
        counts.append(frame["steady"])
        assert frame["Domain-0"] == frame["steady"]
    gen.close()
    assert counts == [2.0, 3.0, 4.0]  # the first frame (xentop's all-zero one) is dropped
    assert before <= stamps[0] <= stamps[1] <= stamps[2] <= time.time()


def test_a_slow_consumer_gets_the_newest_frame_not_a_backlog():
    newest = recorder.Newest(xentop(0.02))
    seen, t = [], 0.0
    try:
        for _ in range(4):
            t, frame = newest.next_after(t)
            seen.append(frame["steady"])
            time.sleep(0.5)  # an `xl` listing on a loaded Dom0 (~25 frames printed meanwhile)
    finally:
        newest.close()
    assert seen == sorted(seen) and len(set(seen)) == len(seen), seen
    # read in line, the frames would be consecutive (queued in the pipe)
    assert max(b - a for a, b in itertools.pairwise(seen)) > 1, seen


def recorded(caps_every_s: float, listings: list) -> list[dict]:
    """Six rows from the scripted xentop, with `caps_of` answering `listings` in turn."""
    answers = iter(listings)
    out = io.StringIO()
    newest = recorder.Newest(xentop(0.02))
    try:
        recorder.record(out, newest, lambda: next(answers), caps_every_s, rows=6)
    finally:
        newest.close()
    return [json.loads(line) for line in out.getvalue().splitlines()]


def test_each_row_carries_the_newest_caps_listed_at_most_every_period():
    # a period longer than the test: listed once, every row carries that listing
    rows = recorded(3600.0, [{"steady": 40}])
    assert [r["caps"] for r in rows] == [{"steady": 40}] * 6
    assert len({r["caps_t"] for r in rows}) == 1
    # period 0: listed for every row; a failed listing (None) keeps the one before
    rows = recorded(0.0, [{"steady": 40}, None, {"steady": 30}, {"steady": 31}, None, None])
    assert [r["caps"]["steady"] for r in rows] == [40, 40, 30, 31, 31, 31]
    assert all(r["caps_t"] <= r2["caps_t"] for r, r2 in itertools.pairwise(rows))


def test_a_failed_first_listing_leaves_the_rows_without_caps():
    rows = recorded(0.0, [None, None, {"steady": 40}, None, None, None])
    assert ["caps" in r for r in rows] == [False, False, True, True, True, True]
