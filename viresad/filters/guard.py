"""The saturation guard (`guard: probe`, the default; docs/operating.md): no domain stays
trapped below its demand.

The trap. A capped domain does not always read its full cap: a real host's pinned guest
reads r x cap with r = 0.7-0.9 (scheduling granularity, steal time, accounting). With
allocation = usage / c and r <= c, the next cap is at most the present one, so the cap
ratchets down with the usage and stays there. The filters cannot see it: usage is then
censored, not demand.

The guard is a stage between the filter and the allocation, per domain (aligned arrays,
percent of one pCPU), acting only where the cap in force is known (the daemon; a replayed
trace has no cap that censored it, so the guard leaves replay as it was):

1. pinned     only on evidence. A steady guest at usage = c x cap reads like a pin at r = c,
              and on a real host its 1-s samples are no flatter pinned than not: a level
              tells nothing. Evidence is one of
              - tracking: over the last HISTORY intervals the cap in force moved the same
                way by >= TRACK_MOVE in all (down, as in the trap where r < c; up, slowly,
                where r is just above c) while usage / cap stayed within TRACK_BAND, at
                >= guard_min_ratio, and usage moved with it (log-log slope >= TRACK_SLOPE):
                usage followed the cap, not a demand of its own (the
                1-s samples do not enter: on the real Xen they are as noisy pinned as not);
              - usage at the cap itself, y >= (1 - guard_margin) x cap;
              - the 1-s samples flatter than FLAT_ALONE x cap (and guard_flat x cap) in two
                intervals running (no demand is that flat; a pinned domain is, where the
                accounting is exact), at y >= t x cap: t = r - guard_margin once r is known
                (the domain's own, else the host's median), guard_min_ratio before;
              - the cap at a_min and y >= t x cap (t as above): there the filter cannot
                lower the cap, so a pin never shows as tracking; a suspicion, probed only
                outside the back-off (an idle domain, below t x a_min, never is);
              - the probe in flight was followed and usage still reads r x cap;
              - where the backend counts throttling (cgroup), only its throttled share
                >= throttle_threshold: the counters say it, nothing is guessed.
2. probe      a pinned domain, not backing off, with room below a_max gets
              a(k+1) >= guard_growth x cap(k) (geometric; caps.py bounds it at 100 x vCPUs).
3. outcome    one interval later: usage followed the cap up (rose by at least
              guard_margin x the old cap, and with a log-log slope >= FOLLOW_SLOPE on the
              cap's rise) -> it was pinned: r learns y / cap of the pinned interval
              (a running mean, used once CONFIRM probes taught it and no more of the
              domain's probes failed: a demand rise that happens to meet a probe reads
              like a pin), and a domain still pinned probes again; usage did not
              follow -> it was not pinned: no probe for BACKOFF_MIN intervals, doubling
              at each failed probe up to BACKOFF_MAX; only usage at the cap or throttling
              cut a back-off short (the weaker evidence waits: a steady domain never drifts
              up).
4. bound      while pinned (or after a probe that was followed), demand >= y: the filter's
              posterior is raised to y (a censored update), so the hand-back starts from
              above the demand, not from the censored history.
5. separate   once r is known, a(k+1) >= x(k+1|k) / (r - 2 guard_margin): an unpinned
              domain then reads at most r - 2 margin of its cap, a margin below the pinned
              test, and a host with r < c serves its demand (the paper's x / c where
              r - 2 margin >= c: no change on a host whose pinned domains read their cap);
              then [a_min, a_max].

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
# A domain's r is used (step 1's threshold, step 5, the host's median) once CONFIRM probes
# taught it and no more of its probes failed than were followed. At a_min a steady domain
# reads 0.6-0.7 of the floor and is probed now and then, failing; a probe that meets a
# demand rise (a client step) is followed and would teach r = 0.65-0.7, holding the caps at
# x / (r - 2 margin), +30 %, for good (the simulated host's db tier, 2 runs in 5). A pin is
# followed again at the next probe, or at the next floor probe; a coincidence seldom is,
# and among that domain's many failed probes it never outweighs them.
CONFIRM = 2
HOST_EVERY = 12  # intervals between recomputations of the host's r (1 min at 5 s)
# Step 1's tracking test: over HISTORY intervals (HISTORY - 1 moves of the cap) the cap moved
# the same way by >= TRACK_MOVE in all, usage / cap within a band of TRACK_BAND. In the trap
# at r = 0.7 (c = 0.8) the cap falls 12 % an interval (last), 3-5 % (mcckf, the busy real
# Xen host); at r = 0.85 it climbs 6 % (last). A pinned guest's usage / cap on the real Xen
# jitters by +-0.05 from one interval to the next, as an unpinned one's does.
HISTORY = 5
TRACK_MOVE = 0.15
TRACK_BAND = 0.12
TRACK_SLOPE = 0.5
# Step 1's flat test: 1-s samples with a std-dev below this share of the cap (0.1 point at a
# cap of 50, xentop's resolution) in two intervals running. Five samples of a demand with
# noise s have a std-dev below 0.1 s once in 3,000 intervals; twice running, once in 10^7.
FLAT_ALONE = 0.002
# Step 3's outcome: a probe is followed when log(usage rise) >= FOLLOW_SLOPE x log(cap rise).
# A pin gives 1 (or less once the probe finds the demand); at a floor probe 20 -> 30 of a
# steady 15 % guest, 1-s noise of 1 point (0.45 in the 5-s mean) fakes the needed 1.6 points
# once in ~170 probes, where a rise of guard_margin x cap alone (1 point) did once in 17.
FOLLOW_SLOPE = 0.25
# Step 1's floor test: a cap within 2 % of a_min is at the floor (caps are whole percent).
FLOOR_TOLERANCE = 1.02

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
        self.follows = np.zeros(capacity, dtype=np.int64)  # probes that taught r (CONFIRM)
        self.fails = np.zeros(capacity, dtype=np.int64)  # probes that usage did not follow
        self.probe_cap = np.full(capacity, np.nan)  # cap when the probe in flight started
        self.probe_usage = np.full(capacity, np.nan)  # usage then
        self.backoff_until = np.zeros(capacity, dtype=np.int64)  # first interval to probe
        self.backoff_len = np.full(capacity, BACKOFF_MIN, dtype=np.int64)
        # the last HISTORY intervals' cap in force and usage / cap, newest first (NaN: none);
        # one row per interval, so each operation runs on contiguous rows of all domains
        self.cap_hist = np.full((HISTORY, capacity), np.nan)
        self.ratio_hist = np.full((HISTORY, capacity), np.nan)
        self.was_flat = np.zeros(capacity, dtype=bool)  # the last interval's flat test
        self.interval = 0
        self._host_ratio = np.nan  # median of the learned r's: the prior of the others
        self._host_at = 0  # interval of its last recomputation
        self._host_stale = False

    def grow(self, capacity: int) -> None:
        n = len(self.ratio)
        for name, fill in (
            ("ratio", np.nan),
            ("follows", 0),
            ("fails", 0),
            ("probe_cap", np.nan),
            ("probe_usage", np.nan),
            ("backoff_until", 0),
            ("backoff_len", BACKOFF_MIN),
            ("cap_hist", np.nan),
            ("ratio_hist", np.nan),
            ("was_flat", False),
        ):
            old = getattr(self, name)
            new = np.full((*old.shape[:-1], capacity), fill, dtype=old.dtype)
            new[..., :n] = old
            setattr(self, name, new)

    def reset(self, rows: int | slice | np.ndarray) -> None:
        """Forget a domain's probe, backoff and history (a reboot); its r stays a host fact."""
        self.probe_cap[rows] = np.nan
        self.probe_usage[rows] = np.nan
        self.backoff_until[rows] = 0
        self.backoff_len[rows] = BACKOFF_MIN
        self.cap_hist[:, rows] = np.nan
        self.ratio_hist[:, rows] = np.nan
        self.was_flat[rows] = False

    def forget(self, rows: int | slice | np.ndarray) -> None:
        """A removed domain: nothing of it stays."""
        self.reset(rows)
        self.ratio[rows] = np.nan
        self.follows[rows] = 0
        self.fails[rows] = 0
        self._host_stale = True

    def confirmed(self, rows: int | slice | np.ndarray) -> np.ndarray:
        """The domains' r where CONFIRM probes taught it and no more failed, else NaN."""
        return np.where(self._trusted(rows), self.ratio[rows], np.nan)

    def _trusted(self, rows: int | slice | np.ndarray) -> np.ndarray:
        follows = self.follows[rows]
        return (follows >= CONFIRM) & (follows >= self.fails[rows])

    def host_ratio(self) -> float:
        """The median of the confirmed r's, recomputed at most every HOST_EVERY intervals once
        known (a host fact that moves slowly; the median of 10,000 r's costs ~2 ms)."""
        due = not np.isfinite(self._host_ratio) or self.interval - self._host_at >= HOST_EVERY
        if self._host_stale and due:
            learned = self.ratio[self._trusted(slice(None)) & np.isfinite(self.ratio)]
            self._host_ratio = float(np.median(learned)) if len(learned) else np.nan
            self._host_stale = False
            self._host_at = self.interval
        return self._host_ratio

    def _tracking(
        self, rows: slice | np.ndarray, cap: np.ndarray, reading: np.ndarray, lo: np.ndarray
    ) -> np.ndarray:
        """Push this interval into the history; True where usage followed the cap (step 1)."""
        caps, ratios = self.cap_hist[:, rows], self.ratio_hist[:, rows]
        caps[1:], ratios[1:] = caps[:-1].copy(), ratios[:-1].copy()
        caps[0], ratios[0] = cap, reading
        if not isinstance(rows, slice):  # fancy indexing made a copy
            self.cap_hist[:, rows], self.ratio_hist[:, rows] = caps, ratios
        with np.errstate(invalid="ignore"):  # NaN (an interval without a cap) fails all
            up, down = caps[0] >= caps[1], caps[0] <= caps[1]
            for j in range(1, HISTORY - 1):
                up &= caps[j] >= caps[j + 1]
                down &= caps[j] <= caps[j + 1]
            total = caps[0] / caps[-1]
            moved = (up & (total >= 1.0 + TRACK_MOVE)) | (down & (total <= 1.0 - TRACK_MOVE))
            low = ratios.min(axis=0)
            out = moved & (ratios.max(axis=0) - low <= TRACK_BAND) & (low >= lo)
        # usage moved with the cap: the least-squares slope of log usage on log cap over the
        # window >= TRACK_SLOPE (1 pinned; 0 for a usage of its own the cap moved around, as
        # when the guard's own r moves the caps); only where the rest holds (few domains)
        idx = np.flatnonzero(out)
        if len(idx):
            log_cap = np.log(caps[:, idx])
            log_use = log_cap + np.log(np.maximum(ratios[:, idx], 1e-9))
            dc = log_cap - log_cap.mean(axis=0)
            du = log_use - log_use.mean(axis=0)
            slope = (dc * du).sum(axis=0) / np.maximum((dc * dc).sum(axis=0), 1e-12)
            out[idx] = slope >= TRACK_SLOPE
        return out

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
        margin = par["guard_margin"]

        # 3. the outcome of the probe in flight (started one interval ago)
        probe_cap, probe_usage = self.probe_cap[rows], self.probe_usage[rows]
        in_flight = known & np.isfinite(probe_cap)
        followed = np.zeros(len(y), dtype=bool)
        if in_flight.any():  # most intervals have no probe in flight: nothing to judge
            with np.errstate(invalid="ignore", divide="ignore"):
                rise = safe_cap / probe_cap
                followed = in_flight & (rise >= MIN_RISE)
                followed &= y >= probe_usage + margin * probe_cap
                # and moved with the cap: log-log slope >= FOLLOW_SLOPE (a pinned domain's usage
                # rises as its cap does, slope 1; a steady one's noise fakes a point, not that)
                rose = np.log(np.maximum(y, 1e-9) / np.maximum(probe_usage, 1e-9))
                followed &= rose >= FOLLOW_SLOPE * np.log(np.maximum(rise, 1e-9))
                pinned_reading = probe_usage / probe_cap
            failed = in_flight & ~followed
            if followed.any():
                old = self.ratio[rows]
                seen = np.clip(pinned_reading, par["guard_min_ratio"], 1.0)
                mixed = np.where(
                    np.isfinite(old), (1 - LEARN_WEIGHT) * old + LEARN_WEIGHT * seen, seen
                )
                self.ratio[rows] = np.where(followed, mixed, old)
                self.follows[rows] += followed
                self._host_stale = True
                self.backoff_len[rows] = np.where(followed, BACKOFF_MIN, self.backoff_len[rows])
            if failed.any():
                self.fails[rows] += failed
                self._host_stale = True
                length = self.backoff_len[rows]
                self.backoff_until[rows] = np.where(
                    failed, self.interval + length, self.backoff_until[rows]
                )
                self.backoff_len[rows] = np.where(
                    failed, np.minimum(2 * length, BACKOFF_MAX), length
                )
            self.probe_cap[rows] = np.where(in_flight, np.nan, probe_cap)
            self.probe_usage[rows] = np.where(in_flight, np.nan, probe_usage)

        # 1. pinned, on evidence only (the module's docstring)
        own = ratio = self.confirmed(rows)
        host = self.host_ratio()
        if np.isfinite(host):
            ratio = np.where(np.isfinite(ratio), ratio, host)
        threshold = np.where(np.isfinite(ratio), ratio - margin, par["guard_min_ratio"])
        reading = np.where(known, y / safe_cap, np.nan)
        tracking = self._tracking(
            rows, np.where(known, cap, np.nan), reading, par["guard_min_ratio"]
        )
        with np.errstate(invalid="ignore"):
            spread = np.full(len(y), np.nan) if usage_std is None else usage_std / safe_cap
            flat_now = known & (spread <= np.minimum(FLAT_ALONE, par["guard_flat"]))
            flat = flat_now & self.was_flat[rows]
            self.was_flat[rows] = flat_now
            throttling = (
                False
                if throttled is None
                else np.nan_to_num(throttled, nan=0.0) >= par["throttle_threshold"]
            )
        at_cap = reading >= 1.0 - margin
        # at a_min the filter cannot move the cap down, so a pin there never shows as
        # tracking: reading like a pin at the floor is a suspicion, probed with the back-off
        at_floor = known & (cap <= par["a_min"] * FLOOR_TOLERANCE) & (reading >= threshold)
        still = followed & (reading >= threshold)
        # where the backend counts throttling (cgroup), the counters say it: no guessing
        counted = False if throttled is None else np.isfinite(throttled)
        evidence = ((flat & (reading >= threshold)) | tracking | at_cap | still) & ~counted
        pinned = known & (evidence | (at_floor & ~counted) | throttling)
        # what the saturated gauge shows: pinned beyond doubt (usage at the cap itself, at a
        # learned r, throttling, or a probe that usage followed), not merely suspected
        sure = known & ((evidence & (np.isfinite(ratio) | at_cap)) | throttling | followed)
        # usage at the cap itself or throttling cut a back-off short; weaker evidence waits
        urgent = known & ((at_cap & ~counted) | throttling | followed)
        return GuardStep(self, rows, known, pinned, followed, urgent, safe_cap, ratio, own, y, sure)


@dataclass(frozen=True)
class GuardStep:
    """Steps 2, 4 and 5 of one interval, called by the bank at their place."""

    guard: Guard
    rows: slice | np.ndarray
    known: np.ndarray  # guard on and the cap in force known
    pinned: np.ndarray  # step 1
    followed: np.ndarray  # step 3: the probe in flight was followed
    urgent: np.ndarray  # evidence that may probe during a back-off
    cap: np.ndarray  # the cap in force (1 where unknown)
    ratio: np.ndarray  # the domain's r, else the host's (NaN where neither is known)
    own_ratio: np.ndarray  # the domain's confirmed r (NaN: none), as the metrics show it
    usage: np.ndarray
    sure: np.ndarray  # pinned beyond doubt (the saturated gauge)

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
            scaled = np.maximum(alloc, separated)
        scaled = np.where(self.known, scaled, alloc)
        room = self.cap < a_max * (1.0 - 1e-9)
        may = (g.interval >= g.backoff_until[self.rows]) | self.urgent
        probe = self.pinned & room & may
        if probe.any():
            scaled = np.where(probe, np.maximum(scaled, par["guard_growth"] * self.cap), scaled)
            g.probe_cap[self.rows] = np.where(probe, self.cap, g.probe_cap[self.rows])
            g.probe_usage[self.rows] = np.where(probe, self.usage, g.probe_usage[self.rows])
        out = np.minimum(np.maximum(scaled, a_min), a_max)
        return np.where(self.known, out, alloc)

    @property
    def probing(self) -> np.ndarray:
        return np.isfinite(self.guard.probe_cap[self.rows])
