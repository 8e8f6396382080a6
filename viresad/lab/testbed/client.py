"""The client emulator: closed-loop emulated users walking RUBiS's browsing mix.

Each emulated client is one asyncio task: think, pick the next page from the transition
table, send one HTTP/1.1 GET on a new connection (the sync server closes it after the
reply), read the whole reply, record (completion time, response time, status), repeat.
The response time runs from before `connect` to the last byte, so it includes the wait in
the server's listen queue: that is where a capped web tier makes clients wait. One event
loop in one process drives all clients (no thread or process per client: the load
generator stays small on the machine's second CPU, and every request is timed exactly).

Think time, by the workload's `think_model` (viresad.workloads; THINK_SAMPLERS here):
* `exponential` (WL1): TPC-W's, as RUBiS's client draws it with its TPC-W think time on:
  exponential with the workload's mean (7 s), truncated at 70 s (`min(Exp(7 s), 70 s)`).
* `transition` (WL2): RUBiS's client with its TPC-W think time off. Its rules, read in
  RUBiS's `edu/rice/rubis/client/TransitionTable.java` (`nextState`) and `UserSession.java`
  (`run`): the next page is drawn from the current page's column, then the client sleeps
  the "Transition waiting time" of the page it goes to (the last column, milliseconds,
  deterministic per page) and requests it. A Back transition sleeps the Back row's waiting
  time (0 in the table) and requests the previous page; End of Session sleeps the End row's
  (0) and the new session requests Home at once. Implemented as such (RUBiS's slow-down
  factor is 1; its bounded transitions per session and its reset to Home after an error
  reply are not).
Each client starts with one think so that clients added at once do not fire in step: an
exponential one, or under `transition` a uniform offset in [0, 2 x the workload's mean).

Transition table (`browse_only_transitions.txt`, from the RUBiS distribution, Copyright
2002 Rice University, E. Cecchet and J. Marguerite, BSD-style licence; see README.md
here, "Licence and citation (RUBiS)"): columns are the FROM state, rows the TO state; the
"Back probability" row sends the client to the page it came from, "End of Session" ends
the session (the client starts a new one at Home after a think). A column's probabilities
are normalized to sum to one (the shipped columns sum to 0.99-1.2).

Page parameters are drawn uniformly from the generated id ranges (RUBiS's client parses
the ids out of the previous page; this one keeps the session's category and region, and
`SearchItemsInCategory`/`SearchItemsInRegion` repeated from themselves ask the next page).
"""

from __future__ import annotations

import asyncio
import itertools
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources

THINK_MAX_S = 70.0  # TPC-W's truncation
BACK = "Back"

# The browsing mix's pages and the app's URL for each (None = no parameters)
PAGES = {
    "Home": "/",
    "Browse": "/Browse",
    "BrowseCategories": "/BrowseCategories",
    "SearchItemsInCategory": "/SearchItemsInCategory",
    "BrowseRegions": "/BrowseRegions",
    "BrowseCategoriesInRegion": "/BrowseCategoriesInRegion",
    "SearchItemsInRegion": "/SearchItemsInRegion",
    "ViewItem": "/ViewItem",
    "ViewUserInfo": "/ViewUserInfo",
    "ViewBidHistory": "/ViewBidHistory",
    "AboutMe": "/AboutMe",
}


def think_time(rng: random.Random, mean_s: float, max_s: float = THINK_MAX_S) -> float:
    """TPC-W think time: exponential with mean `mean_s`, truncated at `max_s`."""
    return min(rng.expovariate(1.0 / mean_s), max_s)


# How a Session reached its current page (Session.move)
START, PAGE, BACK_MOVE, END = "start", "page", "back", "end"
END_ROW = "End of Session"


@dataclass(frozen=True)
class TransitionTable:
    states: tuple[str, ...]
    # for each FROM state: (to-states incl. BACK and None = end, cumulative probabilities)
    choices: dict[str, tuple[tuple[str | None, ...], tuple[float, ...]]]
    wait_ms: dict[str, float]

    @classmethod
    def parse(cls, text: str) -> TransitionTable:
        lines = [ln.rstrip("\r") for ln in text.split("\n")]
        start = next(i for i, ln in enumerate(lines) if ln.startswith("From"))
        n_cols = len(lines[start].split("\t")) - 2  # label column, waiting time column
        states: list[str] = []
        matrix: list[list[float]] = []
        back = end = None
        wait: dict[str, float] = {}
        for ln in lines[start + 1 :]:
            cells = ln.split("\t")
            if not cells or not cells[0].strip():
                break
            label = cells[0].strip()
            values = [float(c) if c.strip() else 0.0 for c in cells[1 : n_cols + 1]]
            if label == "Back probability":
                back = values
                wait[BACK] = _wait_cell(cells, n_cols)
            elif label == END_ROW:
                end = values
                wait[END_ROW] = _wait_cell(cells, n_cols)
            elif label.endswith("probability"):
                continue
            else:
                states.append(label)
                matrix.append(values)
                if len(cells) > n_cols + 1 and cells[n_cols + 1].strip():
                    wait[label] = float(cells[n_cols + 1])
        if len(states) != n_cols or back is None or end is None:
            raise ValueError(
                f"transition table: {len(states)} states for {n_cols} columns, "
                "or no Back/End of Session row"
            )
        choices = {}
        for j, frm in enumerate(states):
            targets: list[str | None] = []
            probs: list[float] = []
            for i, to in enumerate(states):
                if matrix[i][j] > 0:
                    targets.append(to)
                    probs.append(matrix[i][j])
            if back[j] > 0:
                targets.append(BACK)
                probs.append(back[j])
            if end[j] > 0:
                targets.append(None)
                probs.append(end[j])
            total = sum(probs)
            if total <= 0:
                continue
            acc, cum = 0.0, []
            for p in probs:
                acc += p / total
                cum.append(acc)
            cum[-1] = 1.0
            choices[frm] = (tuple(targets), tuple(cum))
        return cls(tuple(states), choices, wait)

    @classmethod
    def packaged(cls) -> TransitionTable:
        text = resources.files(__package__).joinpath("browse_only_transitions.txt")
        return cls.parse(text.read_text(encoding="utf-8"))

    def probability(self, frm: str, to: str | None) -> float:
        targets, cum = self.choices[frm]
        out, prev = 0.0, 0.0
        for t, c in zip(targets, cum, strict=True):
            if t == to:
                out += c - prev
            prev = c
        return out

    def reachable(self, start: str = "Home") -> set[str]:
        seen, todo = {start}, [start]
        while todo:
            for t in self.choices.get(todo.pop(), ((), ()))[0]:
                if t not in (None, BACK) and t not in seen:
                    seen.add(t)
                    todo.append(t)
        return seen

    def draw(self, rng: random.Random, frm: str) -> str | None:
        targets, cum = self.choices[frm]
        u = rng.random()
        for t, c in zip(targets, cum, strict=True):
            if u < c:
                return t
        return targets[-1]


def _wait_cell(cells: list[str], n_cols: int) -> float:
    """A row's "Transition waiting time" (ms), 0 when the cell is empty."""
    text = cells[n_cols + 1].strip() if len(cells) > n_cols + 1 else ""
    return float(text) if text else 0.0


@dataclass
class Session:
    """One user's walk: the current page, the pages to go back to, its category/region."""

    table: TransitionTable
    rng: random.Random
    ids: dict[str, int]
    state: str | None = None  # None: a new session starts at Home
    stack: list[str] = field(default_factory=list)
    category: int = 1
    region: int = 1
    page: int = 0
    move: str = START  # how the current page was reached: START, PAGE, BACK_MOVE or END

    def next_state(self) -> str:
        if self.state is None:
            self.stack.clear()
            self.state, self.move = "Home", START
            return self.state
        nxt = self.table.draw(self.rng, self.state)
        if nxt is None:  # end of session: the next request starts a new one at Home
            self.stack.clear()
            self.state, self.move = "Home", END
            return self.state
        if nxt == BACK:
            nxt = self.stack.pop() if self.stack else "Home"
            self.move = BACK_MOVE
        else:
            self.move = PAGE
            self.stack.append(self.state)
            if len(self.stack) > 50:
                del self.stack[0]
        prev, self.state = self.state, nxt
        self._params(prev, nxt)
        return nxt

    def _params(self, prev: str, nxt: str) -> None:
        rnd = self.rng.randint
        if nxt in ("SearchItemsInCategory", "SearchItemsInRegion"):
            if prev == nxt:
                self.page += 1
            else:
                self.page = 0
                self.category = rnd(1, self.ids["categories"])
        elif nxt == "BrowseCategoriesInRegion":
            self.region = rnd(1, self.ids["regions"])

    def url(self, state: str) -> str:
        rnd = self.rng.randint
        path = PAGES.get(state)
        if path is None:
            raise ValueError(f"page {state!r} is not in the browsing mix")
        if state == "SearchItemsInCategory":
            return f"{path}?category={self.category}&page={self.page}"
        if state == "SearchItemsInRegion":
            return f"{path}?category={self.category}&region={self.region}&page={self.page}"
        if state == "BrowseCategoriesInRegion":
            return f"{path}?region={self.region}"
        if state in ("ViewItem", "ViewBidHistory"):
            return f"{path}?itemId={rnd(1, self.ids['items'])}"
        if state in ("ViewUserInfo", "AboutMe"):
            return f"{path}?userId={rnd(1, self.ids['users'])}"
        return path


class ExponentialThink:
    """WL1: min(Exp(mean), max) before every request, the first one included."""

    def __init__(self, rng: random.Random, table: TransitionTable, mean_s: float, max_s: float):
        self.rng, self.mean_s, self.max_s = rng, mean_s, max_s

    def before(self, session: Session) -> float:
        return think_time(self.rng, self.mean_s, self.max_s)


class TransitionThink:
    """WL2: the waiting time of the move just made (module docstring), in seconds; the
    client's first request waits a uniform offset in [0, 2 x mean) instead."""

    def __init__(self, rng: random.Random, table: TransitionTable, mean_s: float, max_s: float):
        self.rng, self.table, self.mean_s = rng, table, mean_s
        self.started = False

    def before(self, session: Session) -> float:
        if not self.started:
            self.started = True
            return self.rng.uniform(0.0, 2.0 * self.mean_s)
        wait = self.table.wait_ms
        row = {START: None, END: END_ROW, BACK_MOVE: BACK}.get(session.move, session.state)
        return wait.get(row, 0.0) / 1000.0 if row is not None else 0.0


THINK_SAMPLERS: dict[str, type[ExponentialThink] | type[TransitionThink]] = {
    "exponential": ExponentialThink,
    "transition": TransitionThink,
}


@dataclass(frozen=True)
class Request:
    done_s: float  # clock at the last byte (or the failure)
    rt_s: float
    status: int  # HTTP status; 0 = connection error or timeout
    state: str


async def http_get(host: str, port: int, path: str, timeout_s: float) -> int:
    """One GET on a new connection; returns the status once the whole reply is read."""

    async def go() -> int:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            writer.write(
                f"GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode("ascii")
            )
            await writer.drain()
            data = await reader.read()
        finally:
            writer.close()
        try:
            return int(data.split(b" ", 2)[1])
        except (IndexError, ValueError):
            return 0

    try:
        # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancellation that
        # arrives as the reply does (the client then outlived its run; a sweep hung so)
        async with asyncio.timeout(timeout_s):
            return await go()
    except (TimeoutError, OSError):
        return 0


class ClientEmulator:
    """`target(t)` closed-loop clients (t = seconds since start), adjusted every second,
    each thinking `think_mean_s` on average.

    A client whose index is no longer below the target stops after its current think or
    request. `think_model` is the workload's (THINK_SAMPLERS).
    """

    def __init__(
        self,
        host: str,
        port: int,
        target: Callable[[float], int],
        ids: dict[str, int],
        *,
        think_mean_s: float,
        think_model: str = "exponential",
        seed: int = 1,
        table: TransitionTable | None = None,
        think_max_s: float = THINK_MAX_S,
        timeout_s: float = 60.0,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.host, self.port, self.target, self.ids = host, port, target, ids
        self.table = table or TransitionTable.packaged()
        self.seed = seed
        if think_model not in THINK_SAMPLERS:
            raise ValueError(f"think_model must be one of {', '.join(THINK_SAMPLERS)}")
        self.think_model = think_model
        self.think_mean_s, self.think_max_s, self.timeout_s = think_mean_s, think_max_s, timeout_s
        self.now = now
        self.requests: list[Request] = []
        self.active: list[tuple[float, int]] = []  # (clock, running clients) every second
        self.t0 = 0.0
        self._tasks: dict[int, asyncio.Task[None]] = {}
        self._target_now = 0

    def sampler(self, rng: random.Random) -> ExponentialThink | TransitionThink:
        """One client's think times (its own sampler: TransitionThink keeps a first flag)."""
        kind = THINK_SAMPLERS[self.think_model]
        return kind(rng, self.table, self.think_mean_s, self.think_max_s)

    async def _client(self, index: int) -> None:
        rng = random.Random(self.seed * 1_000_003 + index)
        session = Session(self.table, rng, self.ids)
        think = self.sampler(rng)
        while True:
            # RUBiS's order: draw the next page, wait that move's think time, request it
            state = session.next_state()
            await asyncio.sleep(think.before(session))
            if index >= self._target_now:
                return
            path = session.url(state)
            t = self.now()
            status = await http_get(self.host, self.port, path, self.timeout_s)
            done = self.now()
            self.requests.append(Request(done, done - t, status, state))

    def _adjust(self) -> None:
        self._target_now = want = max(0, int(self.target(self.now() - self.t0)))
        for i, task in list(self._tasks.items()):
            if task.done():
                del self._tasks[i]
        for i in range(want):
            if i not in self._tasks:
                self._tasks[i] = asyncio.ensure_future(self._client(i))
        self.active.append((self.now(), want))

    async def run(
        self, stop: Callable[[], bool], t0: float | None = None, max_s: float = math.inf
    ) -> None:
        """Drive the clients until `stop()` or `max_s` seconds; then cancel them all."""
        self.t0 = self.now() if t0 is None else t0
        try:
            while not stop() and self.now() - self.t0 < max_s:
                self._adjust()
                next_tick = self.t0 + math.floor(self.now() - self.t0) + 1.0
                await asyncio.sleep(max(0.0, next_tick - self.now()))
        finally:
            # a client that outlives its cancel (a library swallowing it) stops at its next
            # check rather than running on, and the gather below waits for it
            self._target_now = 0
            for task in self._tasks.values():
                task.cancel()
            await asyncio.gather(*self._tasks.values(), return_exceptions=True)
            self._tasks.clear()


def window_metrics(requests: list[Request], edges: list[float]) -> list[tuple[float, int, int]]:
    """Per window (edges[k-1], edges[k]]: (mean RT of the successful requests completed in
    it, nan if none; completed successful requests; failed requests)."""
    out = []
    for lo, hi in itertools.pairwise(edges):
        ok = [r.rt_s for r in requests if lo < r.done_s <= hi and r.status == 200]
        bad = sum(1 for r in requests if lo < r.done_s <= hi and r.status != 200)
        out.append((sum(ok) / len(ok) if ok else math.nan, len(ok), bad))
    return out
