"""viresad on a real Xen 4.17 Dom0 (QEMU TCG), against the real xl, xentop and schedulers.

Run with `pytest -m realxen` (see realxen/README.md). Skips unless qemu-system-x86_64 is
installed, ~3 GiB of memory is free and the images are cached or can be built. Every
assertion reads the hypervisor (`xl sched-credit2` / `xl sched-credit`, `xentop -b`),
recorded once a second inside Dom0 by realxen/recorder.py while the daemon runs there as in
production (`python3 -m viresad --config ...`, real /usr/sbin/xl and /usr/sbin/xentop).

One boot per scheduler runs one scenario (the `scenario` fixture); the tests check it:
  guests: steady (duty 30, pre-capped at 90 by hand), mid (duty 50, destroyed mid-run),
          excl (duty 20, in `exclude`, capped at 20 by hand), late (created mid-run, after
          mid's end, at duty 15, steps to 60)
  Under TCG each guest costs ~40 points above its duty (realxen/README.md): the hand cap on
  excl and mid's end before late's creation leave late room for its step.
  1. the daemon (on_exit: restore) for ~2.5 minutes, recorder on; on the credit2 host it
     starts with dry_run: true (nothing may be written) and a SIGHUP reload turns it off
  2. SIGTERM: the caps found at start are put back
"""

from __future__ import annotations

import os
import re
import statistics
import sys
import time

import pytest
from support.paths import REPO

sys.path.insert(0, str(REPO))  # realxen/ is a top-level folder, not part of the package
from realxen import host as rx
from realxen.recorder import CAPS_EVERY_S

pytestmark = pytest.mark.realxen

_reason = rx.preflight()
if _reason:
    pytest.skip(f"real Xen host unavailable: {_reason}", allow_module_level=True)

C = 0.8
A_MIN, A_MAX = 20, 100
TOL = 5.0  # percent points of usage (emulation is noisy)
GUARD_MARGIN = 0.05  # guard_margin: the default, which config/host.yaml leaves as it is
INTERVAL = 5
PRECAP = 90  # set by hand on `steady` before the daemon starts
EXCL_CAP = 20  # set by hand on `excl`, which viresad must never write
# `late` steps up this long after its boot (its own clock): on a slow Dom0 the daemon's
# intervals take 10-20 s, and `late`, at a_min while it is built, needs several to converge
STEP_AFTER_S = 120
LATE_DUTY_PCT = 60  # `late`'s demand after its step
# Pinned, a guest reads ~0.85 of its cap here (issue 14), so usage / c raises the cap by
# only ~6 % an interval; and on a slow Dom0 the daemon's intervals stretch. The scenario
# ends this many intervals after the step.
STEP_INTERVALS = 12
# On the slow emulated Dom0 the daemon's intervals take 6-8 s, not INTERVAL
DAEMON_INTERVAL_S = 1.5 * INTERVAL


# VIRESAD_REALXEN_GUARD=probe|off runs the suite with that saturation guard for every guest
# (an experiment: the committed default is what config/host.yaml leaves it at)
GUARD = os.environ.get("VIRESAD_REALXEN_GUARD", "")


def config(dry_run: bool = False, on_exit: str = "restore") -> str:
    settings: dict[str, object] = {"exclude": "[excl]", "dry_run": dry_run, "on_exit": on_exit}
    return rx.host_config(**settings, **({"guard": GUARD} if GUARD else {}))


def expected_cap(usage: float, divisor: float = C) -> float:
    return min(A_MAX, max(A_MIN, usage / divisor))


def watch_ratios(h: rx.Host, until: float, res: dict) -> None:
    """Wait until Dom0's time `until`, reading the daemon's learned r's (usage / cap of a
    pinned interval, viresad_domain_pinned_ratio) about once an interval into res["ratios"]."""
    while (t := h.now()) < until:
        try:
            page = h.metrics()
            res["ratios"].append((t, rx.parse_metrics(page, "viresad_domain_pinned_ratio")))
        except rx.HostError:
            pass
        time.sleep(min(INTERVAL, max(0.2, until - t)))  # each h.now() is a Dom0 command


def divisors(scenario: dict, name: str, t0: float, t1: float) -> set[float]:
    """Every divisor d of allocation = prediction / d that the daemon may have used for `name`
    in [t0, t1]. The saturation guard's step 5 (viresad/filters/guard.py) allocates
    x / min(c, r - 2 margin) once r is known: the domain's own learned r, else the host's
    (the median of the learned ones, recomputed once a minute, NaN while none is learned).
    On this host pinned guests read ~0.75 of their cap, so a guard that learned r caps a
    guest at usage / 0.65, not / 0.8 (CI, 2026-12-24: late at 100 for usage 70.7, 30 for
    18.9)."""
    pages = scenario["ratios"]
    seen: set[float | None] = set()
    for t, ratios in pages:
        if not t0 - 2 * INTERVAL <= t <= t1 + INTERVAL:
            continue
        if name in ratios:
            seen.add(ratios[name])
            continue
        # the host's r as it may have been recomputed in the minute before
        minute = [r for u, r in pages if t - 14 * INTERVAL <= u <= t]
        seen |= {statistics.median(r.values()) if r else None for r in minute} or {None}
    return {C if r is None else min(C, max(r - 2 * GUARD_MARGIN, 0.05)) for r in seen} or {C}


def cap_distance(cap: int, usage: float, ds: set[float]) -> float:
    """How far cap is from usage / d, in points of usage, for the nearest of the divisors."""
    return min(abs(cap * d - expected_cap(usage, d) * d) for d in ds)


def assert_cap_serves(cap: int, usage: float, ds: set[float], detail: object) -> None:
    """cap is usage / d within TOL points of usage, for one of the divisors `ds`."""
    assert cap_distance(cap, usage, ds) <= TOL, (cap, usage, sorted(ds), detail)


def wait_for_metrics(h: rx.Host, names: set[str], timeout: float = 420) -> dict[str, float]:
    """Poll /metrics in Dom0 until every name has a cap; fail with the daemon's log."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            caps = rx.parse_metrics(h.metrics(), "viresad_domain_cap_cpus")
            if names <= set(caps):
                return caps
        except rx.HostError:
            pass
        if not h.daemon_alive():
            break
        time.sleep(2)
    pytest.fail(f"daemon did not export caps for {sorted(names)}:\n{h.daemon_log()[-3000:]}")


def wait_for_log(h: rx.Host, text: str, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in h.daemon_log():
            return
        time.sleep(1)
    pytest.fail(f"daemon log never showed {text!r}:\n{h.daemon_log()[-3000:]}")


def consistent_snapshot(h: rx.Host) -> tuple[dict[str, int], dict[str, int]]:
    """(caps from /metrics in percent, caps from xl) taken with no write in between.

    The same page before and after the xl listing is not enough on this slow Dom0: a
    control step writes its caps seconds before it publishes them, so a listing inside
    that window shows caps the page does not have yet. A snapshot is taken when the two
    agree; after 10 tries, the last one (the test then shows the difference)."""
    for _ in range(10):
        m1 = rx.parse_metrics(h.metrics(), "viresad_domain_cap_cpus")
        xl = h.caps()
        m2 = rx.parse_metrics(h.metrics(), "viresad_domain_cap_cpus")
        page = {n: round(v * 100) for n, v in m2.items()}
        if m1 == m2 and all(xl.get(n) == cap for n, cap in page.items()):
            return page, xl
        time.sleep(1)
    return page, xl


def window(rows: list[dict], t0: float, t1: float) -> list[dict]:
    return [r for r in rows if t0 <= r["t"] <= t1]


def mean_usage(rows: list[dict], name: str) -> float:
    vals = [r["cpu"][name] for r in rows if name in r["cpu"]]
    assert vals, f"no xentop rows for {name}"
    return sum(vals) / len(vals)


def basis_usage(rows: list[dict], name: str, cap: int, listed_t: float) -> float:
    """The recorder's mean usage of `name` over the interval the daemon computed `cap` from,
    `cap` being listed at `listed_t`. A cap is the prediction from the interval before its
    write; the recorder lists caps every CAPS_EVERY_S, so the write came between the listing
    before the first one that shows `cap` and that one, after an interval of up to
    DAEMON_INTERVAL_S. The usage after the write would miss by what the guest moves from
    one interval to the next, 5-8 points under TCG (CI, 2026-12-25: mid at 65, written from
    52 %, then using 45.6 % in the 10 s before the check)."""
    listings: list[tuple[float, int]] = []
    for r in rows:
        if name in r.get("caps", {}) and (not listings or listings[-1][0] != r["caps_t"]):
            listings.append((r["caps_t"], r["caps"][name]))
    i = next(k for k, listing in enumerate(listings) if listing == (listed_t, cap))
    while i > 0 and listings[i - 1][1] == cap:
        i -= 1
    first_t = listings[i][0]
    before_t = listings[i - 1][0] if i else first_t - CAPS_EVERY_S
    return mean_usage(window(rows, before_t - DAEMON_INTERVAL_S, first_t), name)


def caps_of(rows: list[dict], name: str) -> list[int]:
    return [r["caps"][name] for r in rows if name in r.get("caps", {})]


def held_cap(rows: list[dict], name: str) -> tuple[int, float]:
    """The lowest cap of `name` in rows spanning two intervals or more, the cap held, and
    the time of the first listing that shows it there. The saturation guard probes a guest
    that reads most of its cap (here, pinned ones read ~0.8 of it) by raising its cap for
    one interval, and on this host that is most guests."""
    seen = [(r["caps"][name], r["caps_t"]) for r in rows if name in r.get("caps", {})]
    assert seen, f"no caps for {name} in the window"
    return min(seen)


def run_scenario(h: rx.Host) -> dict:
    res: dict = {"scheduler": h.scheduler, "boot_s": h.boot_seconds}
    t = time.monotonic()
    h.create_guests(
        {"steady": dict(duty_pct=30), "mid": dict(duty_pct=50), "excl": dict(duty_pct=20)}
    )
    res["create_s"] = time.monotonic() - t
    h.set_cap("steady", PRECAP)
    h.set_cap("excl", EXCL_CAP)
    res["caps_before"] = h.caps()

    h.start_recorder("rec")
    t = time.monotonic()
    dry = h.scheduler == "credit2"  # one host is enough: dry_run is scheduler-independent
    h.start_daemon(config(dry_run=dry), tag="viresad")
    wait_for_metrics(h, {"steady", "mid"})
    res["daemon_up_s"] = time.monotonic() - t
    if dry:  # a few intervals dry, then SIGHUP into the real run (one daemon start fewer)
        res["dry_start_t"] = h.now()
        h.sleep(2 * INTERVAL)
        res["dry_metrics"] = h.metrics()
        res["dry_caps_after"] = h.caps()
        res["dry_end_t"] = h.now()
        h.reload_daemon(config(), tag="viresad")
        wait_for_log(h, "reloaded")
    res["ratios"] = []
    watch_ratios(h, h.now() + 4 * INTERVAL, res)  # converge (Dom0's clock: see rx.Host.now)
    res["snap_a"] = consistent_snapshot(h)
    res["snap_a_t"] = h.now()

    # `late` counts STEP_AFTER_S from its boot: `xl create` returns just after it unpauses
    # the guest, and a slow Dom0 takes a minute or more to build it (the step then came
    # before the guest ran when it counted from the creation: CI, 2026-12-24)
    h.destroy("mid")
    res["mid_destroyed_t"] = h.now()
    res["late_create_t"] = h.now()
    h.create_guest("late", duty_pct=15, step=(LATE_DUTY_PCT, STEP_AFTER_S))
    up = h.now()
    res["late_created_t"], res["late_step_t"] = up, up + STEP_AFTER_S
    watch_ratios(h, res["late_step_t"] + STEP_INTERVALS * INTERVAL, res)
    res["snap_b"] = consistent_snapshot(h)
    res["metrics_b"] = h.metrics()
    res["snap_b_t"] = h.now()
    res["stop_s"] = h.stop_daemon()
    res["rows"] = h.stop_recorder("rec")
    if dry:
        res["dry_rows"] = window(res["rows"], res["dry_start_t"], res["dry_end_t"])
    res["caps_after"] = h.caps()
    res["log"] = h.daemon_log()
    return res


@pytest.fixture(scope="session", params=["credit2", "credit"])
def scenario(request):
    if "realxen" not in (request.config.getoption("markexpr") or "") and not os.environ.get(
        "VIRESAD_REALXEN"
    ):
        pytest.skip(
            "boots Xen under QEMU for ~10 minutes: run with -m realxen (or VIRESAD_REALXEN=1)"
        )
    t = time.monotonic()
    img = rx.build_images()
    build_s = time.monotonic() - t
    h = rx.boot(request.param, img=img)
    try:  # pytest.fail (a BaseException) inside must power off too, or QEMU is left running
        res = run_scenario(h)
    except Exception:
        log = h.daemon_log()[-3000:]
        raise RuntimeError(f"scenario failed; daemon log tail:\n{log}") from None
    finally:
        h.poweroff()
    res["build_s"] = build_s
    res["wall_s"] = time.monotonic() - t
    print(
        f"\nrealxen {request.param}: build {build_s:.0f} s, boot {res['boot_s']:.0f} s, "
        f"guests {res['create_s']:.0f} s, daemon up {res['daemon_up_s']:.0f} s, "
        f"stop {res['stop_s']:.1f} s, total {res['wall_s']:.0f} s"
    )
    if os.environ.get("VIRESAD_REALXEN_KEEP"):
        (h.run_dir / "result.repr").write_text(repr(res))
    return res


def converged_caps(scenario: dict) -> list[tuple[str, int, float, set[float], list[int]]]:
    """Per steady guest at the first snapshot: (name, cap held, the usage it came from,
    the divisors the daemon may have used, the window's caps)."""
    t0, t1 = scenario["snap_a_t"] - 2 * INTERVAL, scenario["snap_a_t"]
    rows = window(scenario["rows"], t0, t1)
    out = []
    for name in ("steady", "mid"):
        cap, listed_t = held_cap(rows, name)
        usage = basis_usage(scenario["rows"], name, cap, listed_t)
        out.append((name, cap, usage, divisors(scenario, name, t0, t1), caps_of(rows, name)))
    return out


def test_steady_guests_converge_to_usage_over_c(scenario):
    for name, cap, usage, ds, caps in converged_caps(scenario):
        assert_cap_serves(cap, usage, ds, (name, caps))


def test_step_up_raises_cap_within_a_few_intervals(scenario):
    rows, ts = scenario["rows"], scenario["late_step_t"]
    # Before: well before the step. A window that ends at the step saw the step already
    # (the guest counts its seconds on its own clock): CI once had caps 25 -> 33 in it.
    before_rows = window(rows, scenario["late_created_t"] + INTERVAL, ts - 3 * INTERVAL)
    before = caps_of(before_rows, "late")
    assert before, "late was not capped before its step"
    # After: the last two intervals of the STEP_INTERVALS after the step
    end = ts + STEP_INTERVALS * INTERVAL
    tail = window(rows, end - 2 * INTERVAL, end)
    u_before, u_after = mean_usage(before_rows, "late"), mean_usage(tail, "late")
    # On a slow emulated host each guest costs ~40 points over its duty: the host is nearly
    # full, and the step from duty 15 to 60 gave late only +9-11 points of usage (2026-12-24).
    assert u_after >= u_before + 5, f"late's usage did not rise ({u_before:.1f} -> {u_after:.1f})"
    # the cap held (probes aside: held_cap) rose with the usage, and ends at its usage / c
    cap, listed_t = held_cap(tail, "late")
    rise = cap - statistics.median(before)
    assert rise >= 0.5 * (u_after - u_before) / C, (
        u_before,
        u_after,
        before,
        caps_of(tail, "late"),
    )
    ds = divisors(scenario, "late", end - 2 * INTERVAL, end)
    usage = basis_usage(rows, "late", cap, listed_t)
    assert_cap_serves(cap, usage, ds, caps_of(tail, "late"))


def test_domain0_and_excluded_guest_keep_the_caps_they_had(scenario):
    rows = scenario["rows"]  # the dry run, where there is one, included
    # A row's caps can miss a domain (xl listed them while a guest was being created):
    # such a row says nothing about that domain, but most rows must show both.
    for name, cap in (("Domain-0", 0), ("excl", EXCL_CAP)):
        seen = [r["caps"][name] for r in rows if name in r.get("caps", {})]
        assert len(seen) > len(rows) // 2, (name, len(seen), len(rows))
        assert set(seen) == {cap}, (name, sorted(set(seen)))
    assert "excl" not in rx.parse_metrics(scenario["metrics_b"], "viresad_domain_cap_cpus")


def test_dry_run_writes_nothing(scenario):
    if scenario["scheduler"] != "credit2":
        pytest.skip("dry run is checked on the credit2 host only (scheduler-independent)")
    before = scenario["caps_before"]
    assert before["steady"] == PRECAP
    for r in (r for r in scenario["dry_rows"] if "caps" in r):
        assert r["caps"] == before, r
    assert scenario["dry_caps_after"] == before
    dry = rx.parse_metrics(scenario["dry_metrics"], "viresad_domain_cap_cpus")
    assert abs(dry["steady"] * 100 - PRECAP) > 10, dry  # it computed a cap of its own
    assert 'viresad_cap_writes_total{result="dry_run"}' in scenario["dry_metrics"]


def test_guest_created_mid_run_is_controlled(scenario):
    # up to 3 intervals before the step: the guest counts its seconds on its own clock, so a
    # window that ends at the step can see the step already (as in the step test)
    end = scenario["late_step_t"] - 3 * INTERVAL
    rows = window(scenario["rows"], scenario["late_created_t"], end)
    caps = caps_of(rows, "late")
    assert caps and caps[-1] > 0, caps
    # the last 20 s: two of the daemon's intervals on a slow Dom0 (held_cap)
    tail = window(rows, end - 4 * INTERVAL, end)
    cap, listed_t = held_cap(tail, "late")
    usage = basis_usage(scenario["rows"], "late", cap, listed_t)
    ds = divisors(scenario, "late", end - 4 * INTERVAL, end)
    assert_cap_serves(cap, usage, ds, caps_of(tail, "late"))


def test_destroyed_guest_is_dropped(scenario):
    m = scenario["metrics_b"]
    assert 'domain="mid"' not in m
    assert 'domain="late"' in m
    assert "mid" not in scenario["snap_b"][1]


def test_on_exit_restore_puts_back_caps_found_at_start(scenario):
    after = scenario["caps_after"]
    assert after["steady"] == PRECAP, after
    assert after["late"] == 0 and after["excl"] == EXCL_CAP and after["Domain-0"] == 0, after
    # every write of on_exit done (stop_daemon fails when the daemon outlives 30 s); not a
    # bound on seconds: on a slow Dom0 each xl write took 3-6 s (stop 18.7 s, 2026-12-24)
    assert re.search(r"on_exit restore: (\d+) of \1 domain\(s\) done", scenario["log"])


def test_metrics_serve_the_caps_the_hypervisor_shows(scenario):
    for snap in ("snap_a", "snap_b"):
        metrics, xl = scenario[snap]
        assert metrics, snap
        for name, cap in metrics.items():
            assert xl[name] == cap, (snap, name, metrics, xl)
