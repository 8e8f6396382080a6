"""The saturation guard (`guard: probe`; off by default, docs/operating.md says why): no
domain stays trapped below its demand.

The trap. A capped domain does not always read its full cap: a real host's pinned guest
reads r x cap with r = 0.7-0.9 (scheduling granularity, steal time, accounting). With
allocation = usage / c and r <= c, the next cap is at most the present one, so the cap
ratchets down with the usage and stays there. The filters cannot see it: usage is then
censored, not demand.

The guard is a stage between the filter and the allocation, per domain (aligned arrays,
percent of one pCPU), acting only where the cap in force is known (the daemon; a replayed
trace has no cap that censored it, so the guard leaves replay as it was):

1. pinned     p(k) = y(k) >= t x cap(k) and the interval's 1-s samples are flat
              (usage_std <= guard_flat x cap; unknown std, as with one sample per interval,
              counts as flat), or the backend's
              throttled share >= throttle_threshold. t = r - guard_margin once r is known
              (the domain's own, else the host's median), guard_min_ratio before.
              Where the backend counts throttling, only the counters decide.
2. probe      a pinned domain, not backing off, with room below a_max gets
              a(k+1) >= guard_growth x cap(k) (geometric; caps.py bounds it at 100 x vCPUs).
3. outcome    one interval later: usage followed the cap up (rose by at least
              guard_margin x the old cap) -> it was pinned: r learns y / cap of the pinned interval
              (a running mean), and a domain still pinned probes again; usage did not
              follow -> it was not pinned: no probe for BACKOFF_MIN intervals, doubling
              at each failed probe up to BACKOFF_MAX (a steady domain never drifts up).
4. bound      while pinned (or after a probe that was followed), demand >= y: the filter's
              posterior is raised to y (a censored update), so the hand-back starts from
              above the demand, not from the censored history.
5. separate   once r is known, a(k+1) >= x(k+1|k) / (r - 2 guard_margin): an unpinned
              domain then reads at most r - 2 margin of its cap, a margin below the pinned
              test, so it never looks pinned (the paper's x / c where r - 2 margin >= c:
              no change on a host whose pinned domains read their cap); then [a_min, a_max].

`guard: off` leaves the paper's filters exactly as specified. The same Guard serves the
SISO bank (one row per slot) and each MIMO group (one row per member).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

GUARD_MODES = ("probe", "off")
MIN_RISE = 1.02  # a probe whose cap rose less than 2 % (at a bound) tells nothing
BACKOFF_MIN = 4  # intervals without a probe after a failed one; doubles each time
BACKOFF_MAX = 64  # 5.3 minutes at 5 s
LEARN_WEIGHT = 0.5  # weight of a new pinned reading in r's running mean
HOST_EVERY = 12  # intervals between recomputations of the host's r (1 min at 5 s)

# The FilterParams fields the guard reads, one array each (bank.py's _PARAM_FIELDS takes them).
PARAM_FIELDS = (
    "guard_margin",
    "guard_min_ratio",
    "guard_growth",
    "guard_flat",
    "throttle_threshold",
    "a_min",
    "a_max",
)


class Guard:
    """Per-row guard state; rows are the bank's slots (or a MIMO group's members)."""

    def __init__(self, capacity: int) -> None:
        self.ratio = np.full(capacity, np.nan)  # learned pinned reading r, NaN = unknown
        self.probe_cap = np.full(capacity, np.nan)  # cap when the probe in flight started
        self.probe_usage = np.full(capacity, np.nan)  # usage then
        self.backoff_until = np.zeros(capacity, dtype=np.int64)  # first interval to probe
        self.backoff_len = np.full(capacity, BACKOFF_MIN, dtype=np.int64)
        self.fail_usage = np.full(capacity, np.inf)  # usage at the last failed probe
        self.interval = 0
        self._host_ratio = np.nan  # median of the learned r's: the prior of the others
        self._host_at = 0  # interval of its last recomputation
        self._host_stale = False

    def grow(self, capacity: int) -> None:
        n = len(self.ratio)
        for name, fill in (
            ("ratio", np.nan),
            ("probe_cap", np.nan),
            ("probe_usage", np.nan),
            ("backoff_until", 0),
            ("backoff_len", BACKOFF_MIN),
            ("fail_usage", np.inf),
        ):
            old = getattr(self, name)
            new = np.full(capacity, fill, dtype=old.dtype)
            new[:n] = old
            setattr(self, name, new)

    def reset(self, rows: int | slice | np.ndarray) -> None:
        """Forget a domain's probe and backoff (a reboot); its r stays a host fact."""
        self.probe_cap[rows] = np.nan
        self.probe_usage[rows] = np.nan
        self.backoff_until[rows] = 0
        self.backoff_len[rows] = BACKOFF_MIN
        self.fail_usage[rows] = np.inf

    def forget(self, rows: int | slice | np.ndarray) -> None:
        """A removed domain: nothing of it stays."""
        self.reset(rows)
        self.ratio[rows] = np.nan
        self._host_stale = True

    def host_ratio(self) -> float:
        """The median of the learned r's, recomputed at most every HOST_EVERY intervals once
        known (a host fact that moves slowly; the median of 10,000 r's costs ~2 ms)."""
        due = not np.isfinite(self._host_ratio) or self.interval - self._host_at >= HOST_EVERY
        if self._host_stale and due:
            learned = self.ratio[np.isfinite(self.ratio)]
            self._host_ratio = float(np.median(learned)) if len(learned) else np.nan
            self._host_stale = False
            self._host_at = self.interval
        return self._host_ratio

    def start(
        self,
        rows: slice | np.ndarray,
        on: np.ndarray,
        par: Mapping[str, np.ndarray],
        y: np.ndarray,
        cap: np.ndarray | None,
        usage_std: np.ndarray | None,
        throttled: np.ndarray | None,
    ) -> GuardStep | None:
        """Steps 1 and 3 for one interval; None when the guard has nothing to do (off
        everywhere, or no cap known: replay), so the bank's fast path stays as it was."""
        self.interval += 1
        if cap is None or not on.any():
            return None
        cap = np.asarray(cap, dtype=float)
        known = on & np.isfinite(cap) & (cap > 0)
        if not known.any():
            return None
        safe_cap = np.where(known, cap, 1.0)

        # 3. the outcome of the probe in flight (started one interval ago)
        probe_cap, probe_usage = self.probe_cap[rows], self.probe_usage[rows]
        in_flight = known & np.isfinite(probe_cap)
        with np.errstate(invalid="ignore", divide="ignore"):
            rise = safe_cap / probe_cap
            followed = in_flight & (rise >= MIN_RISE)
            followed &= y >= probe_usage + par["guard_margin"] * probe_cap
            pinned_reading = probe_usage / probe_cap
        failed = in_flight & ~followed
        if followed.any():
            old = self.ratio[rows]
            lo = par["guard_min_ratio"]
            seen = np.clip(pinned_reading, lo, 1.0)
            mixed = np.where(np.isfinite(old), (1 - LEARN_WEIGHT) * old + LEARN_WEIGHT * seen, seen)
            self.ratio[rows] = np.where(followed, mixed, old)
            self._host_stale = True
            self.backoff_len[rows] = np.where(followed, BACKOFF_MIN, self.backoff_len[rows])
        if failed.any():
            length = self.backoff_len[rows]
            self.backoff_until[rows] = np.where(
                failed, self.interval + length, self.backoff_until[rows]
            )
            self.backoff_len[rows] = np.where(failed, np.minimum(2 * length, BACKOFF_MAX), length)
            self.fail_usage[rows] = np.where(failed, probe_usage, self.fail_usage[rows])
        self.probe_cap[rows] = np.where(in_flight, np.nan, probe_cap)
        self.probe_usage[rows] = np.where(in_flight, np.nan, probe_usage)

        # 1. pinned: at the (learned) reading ratio of the cap, with flat samples, or throttled
        ratio = self.ratio[rows]
        host = self.host_ratio()
        if np.isfinite(host):
            ratio = np.where(np.isfinite(ratio), ratio, host)
        threshold = np.where(
            np.isfinite(ratio), ratio - par["guard_margin"], par["guard_min_ratio"]
        )
        with np.errstate(invalid="ignore"):
            flat = True if usage_std is None else ~(usage_std > par["guard_flat"] * safe_cap)
            throttling = (
                False
                if throttled is None
                else np.nan_to_num(throttled, nan=0.0) >= par["throttle_threshold"]
            )
        # where the backend counts throttling (cgroup), the counters say it: no guessing
        counted = False if throttled is None else np.isfinite(throttled)
        at_ratio = (y >= threshold * safe_cap) & flat & ~counted
        pinned = known & (at_ratio | throttling)
        # what the saturated gauge shows: pinned beyond doubt (usage at the cap itself, a
        # learned r, throttling, or a probe that usage followed), not merely suspected
        at_cap = y >= (1.0 - par["guard_margin"]) * safe_cap
        sure = known & ((at_ratio & (np.isfinite(ratio) | at_cap)) | throttling | followed)
        # a failed probe holds the next one off, unless usage rose past its level since
        # (or reads the cap itself): then the domain is in a new situation
        risen = (y > self.fail_usage[rows] + par["guard_margin"] * safe_cap) | at_cap
        # step 2b: a flat domain whose probe failed, r unknown, is held out of the zone where
        # pinned and unpinned read alike, so a later pin shows (its usage enters the zone)
        held = known & flat & ~counted & np.isfinite(self.fail_usage[rows])
        held &= ~np.isfinite(ratio)
        floor = np.where(held, y / np.maximum(threshold - par["guard_margin"], 0.05), 0.0)
        return GuardStep(
            self,
            rows,
            known,
            pinned,
            followed,
            throttling,
            safe_cap,
            ratio,
            y,
            sure,
            risen,
            floor,
        )


@dataclass(frozen=True)
class GuardStep:
    """Steps 2, 4 and 5 of one interval, called by the bank at their place."""

    guard: Guard
    rows: slice | np.ndarray
    known: np.ndarray  # guard on and the cap in force known
    pinned: np.ndarray  # step 1 (what the saturated gauge shows)
    followed: np.ndarray  # step 3: the probe in flight was followed
    throttling: np.ndarray | bool
    cap: np.ndarray  # the cap in force (1 where unknown)
    ratio: np.ndarray  # the domain's r, else the host's (NaN where neither is known)
    usage: np.ndarray
    sure: np.ndarray  # pinned beyond doubt (the saturated gauge)
    risen: np.ndarray  # usage rose past the level of the last failed probe
    floor: np.ndarray  # step 2b's least allocation (0 where not held)

    def bound(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Step 4: demand >= y while pinned."""
        return np.where(self.pinned | self.followed, np.maximum(x, y), x)

    def allocate(
        self, alloc: np.ndarray, prediction: np.ndarray, par: Mapping[str, np.ndarray]
    ) -> np.ndarray:
        """Steps 5 and 2 on the filter's allocation, from the filter's prediction x(k+1|k)
        (NaN stays NaN: the cap path refuses it)."""
        g = self.guard
        a_min, a_max = par["a_min"], par["a_max"]
        # step 5: a demand of x reads x / a of its cap a; keep that below r - 2 margin, a
        # margin under the pinned test, so an unpinned domain never looks pinned
        apart = np.maximum(self.ratio - 2.0 * par["guard_margin"], 0.05)
        with np.errstate(invalid="ignore"):
            separated = np.where(np.isfinite(self.ratio), prediction / apart, 0.0)
            scaled = np.maximum(alloc, np.maximum(separated, self.floor))
        scaled = np.where(self.known, scaled, alloc)
        room = self.cap < a_max * (1.0 - 1e-9)
        may = (g.interval >= g.backoff_until[self.rows]) | self.risen
        probe = self.pinned & room & (may | self.followed | self.throttling)
        if probe.any():
            scaled = np.where(probe, np.maximum(scaled, par["guard_growth"] * self.cap), scaled)
            g.probe_cap[self.rows] = np.where(probe, self.cap, g.probe_cap[self.rows])
            g.probe_usage[self.rows] = np.where(probe, self.usage, g.probe_usage[self.rows])
        out = np.minimum(np.maximum(scaled, a_min), a_max)
        return np.where(self.known, out, alloc)

    @property
    def probing(self) -> np.ndarray:
        return np.isfinite(self.guard.probe_cap[self.rows])
