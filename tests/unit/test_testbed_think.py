"""The testbed client's think times (viresad/lab/testbed/client.py): WL1 TPC-W's exponential,
WL2 the RUBiS transition table's per-page waiting times. No PostgreSQL needed."""

import random
import statistics

import pytest

from viresad.lab.testbed.client import (
    BACK_MOVE,
    END,
    PAGE,
    ClientEmulator,
    ExponentialThink,
    Session,
    TransitionTable,
    TransitionThink,
)
from viresad.workloads import WL1, WL2

IDS = {"categories": 20, "regions": 62, "items": 1000, "users": 1000}
N = 200_000


def walk(model: str, n: int = N, seed: int = 1) -> list[tuple[str, str, float]]:
    """(move, page, think before it) for n successive requests of one client."""
    wl = WL1 if model == "exponential" else WL2
    client = ClientEmulator(
        "127.0.0.1", 1, lambda _t: 0, IDS, think_mean_s=wl.think_s, think_model=model
    )
    rng = random.Random(seed)
    session = Session(client.table, rng, IDS)
    think = client.sampler(rng)
    out = []
    for _ in range(n):
        state = session.next_state()
        out.append((session.move, state, think.before(session)))
    return out


def test_wl2_mean_think_is_at_most_wl1s():
    wl1 = statistics.fmean(t for _, _, t in walk(getattr(WL1, "think_model", "exponential")))
    wl2 = statistics.fmean(t for _, _, t in walk(getattr(WL2, "think_model", "exponential")))
    assert wl1 == pytest.approx(7.0, rel=0.02)  # min(Exp(7 s), 70 s): 6.9997 s
    assert wl2 <= wl1
    assert wl2 < 0.7 * wl1  # clearly heavier, not a tie
    # the workload declares the table walk's mean per request; the client walks the same
    assert wl2 == pytest.approx(WL2.think_s, rel=0.03)


def test_wl2_waits_are_the_tables_per_page_times():
    table = TransitionTable.packaged()
    seen = set()
    for i, (move, page, wait) in enumerate(walk("transition", 50_000)):
        if i == 0:
            assert 0.0 <= wait < 2 * WL2.think_s  # the start-up offset
        elif move == PAGE:
            assert wait == table.wait_ms[page] / 1000.0
        else:  # Back and End of Session rows wait 0, the new session's Home at once
            assert move in (BACK_MOVE, END) and wait == 0.0
        seen.add(move)
    assert seen >= {PAGE, BACK_MOVE, END}
    assert table.wait_ms["Home"] == 3000 and table.wait_ms["ViewItem"] == 7000


def test_sampler_follows_the_think_model():
    def client(model):
        return ClientEmulator("h", 1, lambda _t: 0, IDS, think_mean_s=7.0, think_model=model)

    rng = random.Random(1)
    assert isinstance(client("exponential").sampler(rng), ExponentialThink)
    assert isinstance(client("transition").sampler(rng), TransitionThink)
    with pytest.raises(ValueError, match="think_model"):
        client("lognormal")


def test_a_client_that_outlives_its_cancel_still_ends_the_run(monkeypatch):
    """3.11's asyncio.wait_for can swallow a cancellation arriving with the reply (a sweep
    point hung so, 2026-12-24): such a client must stop at its next check, not run on."""
    import asyncio

    from viresad.lab.testbed import client as client_mod

    swallowed: set[asyncio.Task] = set()

    async def reply_races_the_cancel(host, port, path, timeout_s):
        try:
            await asyncio.sleep(0.2)  # think ~0: a client is inside a request at the cancel
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if task in swallowed:  # once per client, so that the old code fails, not hangs
                raise
            swallowed.add(task)  # as wait_for returning the reply instead of raising
        return 200

    monkeypatch.setattr(client_mod, "http_get", reply_races_the_cancel)
    emulator = ClientEmulator("h", 1, lambda _t: 3, IDS, think_mean_s=1e-4, timeout_s=1.0)

    async def main():
        await asyncio.wait_for(emulator.run(stop=lambda: False, max_s=0.3), timeout=3)

    asyncio.run(main())  # TimeoutError: a client ran on after the run's end
    assert len(swallowed) == 3 and not emulator._tasks
    # the run checks its end once a second: ~5 requests each, not a client running on
    assert 3 <= len(emulator.requests) <= 30
