"""The daemon's schedule (viresad.clock.sample_deadlines), shared by the loop and record."""

from __future__ import annotations

import threading

from viresad.clock import ManualClock, sample_deadlines


def test_deadlines_do_not_drift_and_every_fifth_sample_ends_an_interval():
    clock, stop = ManualClock(), threading.Event()
    seen = []
    for ends in sample_deadlines(clock, 1.0, 5, stop):
        seen.append((clock.now(), ends))
        clock.advance(0.3)  # work within the period: the next deadline stays on the grid
        if len(seen) == 10:
            break
    assert [t for t, _ in seen] == [float(i) for i in range(1, 11)]
    assert [i + 1 for i, (_, ends) in enumerate(seen) if ends] == [5, 10]


def test_missed_deadlines_are_skipped_reported_and_still_counted():
    clock, stop = ManualClock(), threading.Event()
    late = []
    seen = []
    for ends in sample_deadlines(clock, 1.0, 5, stop, lambda s, n: late.append((s, n))):
        seen.append((clock.now(), ends))
        if len(seen) == 2:
            clock.advance(2.5)  # sample 2 overran deadlines 3 and 4
        if len(seen) == 4:
            break
    assert late == [(2.5, 2)]
    # deadlines 3 and 4 were skipped, not run back to back; 5 still ends the interval
    assert seen == [(1.0, False), (2.0, False), (5.0, True), (6.0, False)]


def test_stop_ends_the_schedule_before_the_next_sample():
    clock, stop = ManualClock(), threading.Event()
    count = 0
    for _ in sample_deadlines(clock, 1.0, 5, stop):
        count += 1
        stop.set()
    assert count == 1
