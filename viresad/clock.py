"""Time sources for the control loop: the real monotonic clock, or a simulated one."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Monotonic seconds."""

    def sleep_until(self, deadline_s: float, stop: threading.Event) -> None:
        """Return at `deadline_s` or as soon as `stop` is set."""


class RealClock:
    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline_s: float, stop: threading.Event) -> None:
        delay = deadline_s - time.monotonic()
        if delay > 0:
            stop.wait(delay)


class ScaledClock:
    """Virtual time running `speedup` times faster than the real clock (the demo)."""

    def __init__(self, speedup: float, start_s: float = 0.0) -> None:
        if speedup <= 0:
            raise ValueError("speedup must be > 0")
        self._speedup = speedup
        self._start_s = start_s
        self._real0 = time.monotonic()

    def now(self) -> float:
        return self._start_s + (time.monotonic() - self._real0) * self._speedup

    def sleep_until(self, deadline_s: float, stop: threading.Event) -> None:
        delay = (deadline_s - self.now()) / self._speedup
        if delay > 0:
            stop.wait(delay)


class ManualClock:
    """A clock that only moves when told: tests and virtual-time experiments."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = start_s

    def now(self) -> float:
        return self._now

    def advance(self, seconds: float) -> None:
        self._now += seconds

    def sleep_until(self, deadline_s: float, stop: threading.Event) -> None:
        # Sleeping on a manual clock jumps it: a loop driven by it runs as fast as it can.
        if deadline_s > self._now:
            self._now = deadline_s


def sample_deadlines(
    clock: Clock,
    period_s: float,
    per_interval: int,
    stop: threading.Event,
    on_late: Callable[[float, int], None] | None = None,
) -> Iterator[bool]:
    """The daemon's schedule: yields at each sample deadline, True when that sample ends an
    interval (every `per_interval` samples), until `stop` is set. Deadlines do not drift; a
    deadline missed by more than a period is skipped (and reported to `on_late(late_s,
    missed)`), not run back to back."""
    deadline = clock.now()
    ticks = 0
    while not stop.is_set():
        deadline += period_s
        clock.sleep_until(deadline, stop)
        if stop.is_set():
            return
        ticks += 1
        yield ticks % per_interval == 0
        late = clock.now() - deadline
        if late > period_s:
            missed = int(late // period_s)
            if on_late is not None:
                on_late(late, missed)
            deadline += missed * period_s
            ticks += missed
