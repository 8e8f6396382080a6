"""The real two-tier testbed (viresad.lab.testbed): unit tests that run anywhere, and short
real runs that skip with testbed_unavailable_reason()'s reason where they cannot run."""

from __future__ import annotations

import collections
import io
import json
import math
import random
import statistics
from pathlib import Path

import pytest

from viresad.lab.testbed import app as app_mod
from viresad.lab.testbed import db as db_mod
from viresad.lab.testbed.client import (
    BACK,
    PAGES,
    Request,
    Session,
    TransitionTable,
    think_time,
    window_metrics,
)
from viresad.lab.testbed.run import (
    DEFAULT_SCALE,
    pid_alive,
    run_testbed,
    schedule,
    testbed_unavailable_reason,
)
from viresad.params import FilterParams
from viresad.workloads import WL1

IDS = {"users": 50, "items": 40, "categories": 5, "regions": 7}


# ------------------------------------------------------------------ app against a stub DB


class StubCursor:
    """Answers the app's SQL by keyword with canned rows; remembers the queries."""

    def __init__(self, log: list[tuple[str, tuple]]) -> None:
        self.log = log
        self.rows: list[tuple] = []

    def execute(self, sql: str, params: tuple = ()) -> None:
        self.log.append((sql, params))
        s = " ".join(sql.split())
        if s.startswith("SELECT id, name FROM categories"):
            self.rows = [(1, "Books"), (2, "Toys & <Games>")]
        elif s.startswith("SELECT id, name FROM regions"):
            self.rows = [(1, "Region 1")]
        elif "FROM categories WHERE id" in s or "FROM regions WHERE id" in s:
            self.rows = [("Books",)] if params[0] in (1, 2) else []
        elif s.startswith("SELECT name FROM items"):
            self.rows = [("Item 1",)] if params[0] == 1 else []
        elif s.startswith("SELECT i.id, i.name, i.description"):
            self.rows = (
                [(1, "Item 1", "desc", 10, 2, None, "t0", "t1", 3, "user3")]
                if params[0] == 1
                else []
            )
        elif s.startswith("SELECT max(bid), count(*) FROM bids"):
            self.rows = [(12, 7)]
        elif s.startswith("SELECT bid, qty FROM bids"):
            self.rows = [(12, 1), (11, 1)]
        elif "FROM items i" in s:
            self.rows = [(i, f"Item {i}", 10, 11, 2, "t1") for i in range(3)]
        elif s.startswith("SELECT u.nickname"):
            self.rows = (
                [("user3", "Great", "User", "u@x", 5, "t", "Region 1")]
                if params[0] in (1, 3)
                else []
            )
        elif "FROM comments" in s:
            self.rows = [("t", 5, "nice", 4, "user4")]
        elif "FROM bids" in s:
            self.rows = [(12, 1, "t", 4, "user4")]
        else:
            raise AssertionError(f"unexpected SQL {sql!r}")

    def fetchall(self) -> list[tuple]:
        return list(self.rows)

    def fetchone(self) -> tuple | None:
        return self.rows[0] if self.rows else None

    def close(self) -> None:
        pass


class StubConn:
    def __init__(self, fail: bool = False) -> None:
        self.log: list[tuple[str, tuple]] = []
        self.fail = fail
        self.closed = False

    def cursor(self) -> StubCursor:
        if self.fail:
            raise ConnectionError("database down")
        return StubCursor(self.log)

    def close(self) -> None:
        self.closed = True


def call(app, path: str, query: str = "", method: str = "GET") -> tuple[str, str]:
    got = {}

    def start(status, headers):
        got["status"] = status
        got["headers"] = dict(headers)

    body = b"".join(
        app(
            {
                "PATH_INFO": path,
                "QUERY_STRING": query,
                "REQUEST_METHOD": method,
                "wsgi.input": io.BytesIO(),
            },
            start,
        )
    )
    assert int(got["headers"]["Content-Length"]) == len(body)
    return got["status"], body.decode()


@pytest.fixture
def stub():
    conn = StubConn()
    return conn, app_mod.make_app(lambda: conn)


@pytest.mark.parametrize(
    ("path", "query", "needle"),
    [
        ("/", "", "Browse"),
        ("/Browse", "", "BrowseCategories"),
        ("/BrowseCategories", "", "/SearchItemsInCategory?category=2"),
        ("/SearchItemsInCategory", "category=1&page=2", "/ViewItem?itemId=1"),
        ("/BrowseRegions", "", "/BrowseCategoriesInRegion?region=1"),
        ("/BrowseCategoriesInRegion", "region=1", "/SearchItemsInRegion?category=2&region=1"),
        ("/SearchItemsInRegion", "category=1&region=1", "/ViewItem?itemId=2"),
        ("/ViewItem", "itemId=1", "/ViewUserInfo?userId=3"),
        ("/ViewUserInfo", "userId=3", "nice"),
        ("/ViewBidHistory", "itemId=1", "/ViewUserInfo?userId=4"),
        ("/AboutMe", "userId=3", "Items you sell"),
    ],
)
def test_every_page_renders(stub, path, query, needle):
    _, app = stub
    status, body = call(app, path, query)
    assert status == "200 OK", body
    assert needle in body
    assert body.startswith("<!DOCTYPE html>") and body.endswith("</html>")


def test_pages_escape_and_pass_parameters(stub):
    conn, app = stub
    _, body = call(app, "/BrowseCategories")
    assert "Toys &amp; &lt;Games&gt;" in body
    call(app, "/SearchItemsInCategory", "category=2&page=3")
    sql, params = conn.log[-1]
    assert "LIMIT %s OFFSET %s" in sql and params == (2, app_mod.PAGE_SIZE, 3 * app_mod.PAGE_SIZE)


@pytest.mark.parametrize(
    ("path", "query", "status"),
    [
        ("/nothing", "", "404"),
        ("/ViewItem", "", "400"),
        ("/ViewItem", "itemId=x", "400"),
        ("/ViewItem", "itemId=-1", "400"),
        ("/ViewItem", "itemId=99", "400"),
        ("/SearchItemsInCategory", "category=9", "400"),
    ],
)
def test_bad_requests(stub, path, query, status):
    _, app = stub
    assert call(app, path, query)[0].startswith(status)


def test_post_is_refused(stub):
    _, app = stub
    assert call(app, "/", method="POST")[0].startswith("405")


def test_database_error_is_500_and_reconnects():
    conns = [StubConn(fail=True), StubConn()]
    app = app_mod.make_app(lambda: conns.pop(0))
    assert call(app, "/BrowseCategories")[0].startswith("500")
    assert call(app, "/BrowseCategories")[0] == "200 OK"
    assert not conns


def test_render_cost_burns_cpu_time():
    import time

    app = app_mod.make_app(lambda: StubConn(), render_cpu_ms=20)
    t = time.process_time()
    assert call(app, "/")[0] == "200 OK"
    assert time.process_time() - t >= 0.019


# ------------------------------------------------------------------ client


def test_think_time_is_truncated_exponential_mean_7():
    rng = random.Random(5)
    xs = [think_time(rng, WL1.think_s) for _ in range(200_000)]
    assert max(xs) == 70.0
    assert min(xs) >= 0
    # E[min(X, 70)] = 7 (1 - e^-10)
    assert statistics.fmean(xs) == pytest.approx(7.0 * (1 - math.exp(-10)), rel=0.01)
    assert statistics.median(xs) == pytest.approx(7.0 * math.log(2), rel=0.02)
    assert sum(x == 70.0 for x in xs) / len(xs) == pytest.approx(math.exp(-10), abs=1e-4)


def test_transition_table_parses_the_browsing_mix():
    t = TransitionTable.packaged()
    assert len(t.states) == 27
    assert t.states[0] == "Home" and "ViewBidHistory" in t.states
    reach = t.reachable("Home")
    assert reach <= set(PAGES), reach - set(PAGES)  # read-only pages only
    assert {"ViewItem", "SearchItemsInRegion", "ViewBidHistory", "ViewUserInfo"} <= reach
    assert t.probability("Home", "Browse") == pytest.approx(1.0)
    # Browse: 0.7 categories, 0.29 regions, 0.0005 home (normalized by 0.9905)
    assert t.probability("Browse", "BrowseCategories") == pytest.approx(0.7 / 0.9905)
    for frm, (_targets, cum) in t.choices.items():
        assert cum[-1] == 1.0 and list(cum) == sorted(cum), frm
    assert t.probability("ViewUserInfo", BACK) > 0
    assert t.probability("SearchItemsInCategory", None) > 0  # end of session
    assert t.wait_ms["Home"] == 3000


def test_session_walk_follows_the_table():
    t = TransitionTable.packaged()
    s = Session(t, random.Random(3), IDS)
    pairs = collections.Counter()
    prev = None
    for _ in range(100_000):
        state = s.next_state()
        url = s.url(state)
        assert url.startswith(PAGES[state])
        if prev is not None:
            pairs[(prev, state)] += 1
        prev = state
    seen = {a for a, _ in pairs} | {b for _, b in pairs}
    assert seen <= set(PAGES)
    out = collections.Counter()
    for (a, _b), n in pairs.items():
        out[a] += n
    # Home is always followed by Browse; Browse mostly by BrowseCategories
    assert pairs[("Home", "Browse")] == out["Home"]
    assert pairs[("Browse", "BrowseCategories")] / out["Browse"] == pytest.approx(0.707, abs=0.02)


def test_session_parameters_stay_in_range():
    s = Session(TransitionTable.packaged(), random.Random(1), IDS)
    for _ in range(5000):
        url = s.url(s.next_state())
        for part in url.partition("?")[2].split("&"):
            if part:
                key, value = part.split("=")
                limit = {
                    "category": IDS["categories"],
                    "region": IDS["regions"],
                    "itemId": IDS["items"],
                    "userId": IDS["users"],
                    "page": 10**6,
                }[key]
                assert 0 <= int(value) <= limit
    s.page = 0
    s.state = "SearchItemsInCategory"
    s._params("SearchItemsInCategory", "SearchItemsInCategory")
    assert s.page == 1


def test_window_metrics():
    reqs = [
        Request(1.0, 0.2, 200, "Home"),
        Request(4.0, 0.4, 200, "Home"),
        Request(5.0, 1.0, 200, "Home"),
        Request(6.0, 9.0, 0, "Home"),
        Request(7.0, 0.1, 500, "Home"),
    ]
    w = window_metrics(reqs, [0.0, 5.0, 10.0, 15.0])
    assert w[0] == (pytest.approx((0.2 + 0.4 + 1.0) / 3), 3, 0)
    assert math.isnan(w[1][0]) and w[1][1:] == (0, 2)
    assert math.isnan(w[2][0]) and w[2][1:] == (0, 0)


def test_schedule_scales_the_papers_clients():
    target = schedule("wl1", 0.5)
    assert target(0) == 350 and target(49) == 350
    assert target(50) == 600 and target(124) == 600 and target(125) == 350
    assert target(150) == 600 and target(225) == 350
    assert schedule("wl1", 1.0)(60) == 1200
    assert schedule("wl2", 0.5, static_clients=900)(60) == 900
    assert schedule("wl1", 0.5, static_clients=900)(0) == 900


def test_view_item_reads_the_bids():
    conn = StubConn()
    status, body = call(app_mod.make_app(lambda: conn), "/ViewItem", "itemId=1")
    assert status == "200 OK"
    sqls = [" ".join(sql.split()) for sql, _ in conn.log]
    assert any(s.startswith("SELECT max(bid), count(*) FROM bids WHERE item_id") for s in sqls)
    # quantity 2: the two winning bids are listed; the price is the maximum bid
    assert "Winning bid" in body and "<td>12</td>" in body and ">7</a>" in body


def test_searches_use_the_databases_clock():
    conn = StubConn()
    app = app_mod.make_app(lambda: conn)
    call(app, "/SearchItemsInCategory", "category=1")
    call(app, "/SearchItemsInRegion", "category=1&region=1")
    searches = [sql for sql, _ in conn.log if "ORDER BY i.end_date LIMIT" in sql]
    assert len(searches) == 2
    assert all(
        "end_date >= auction_now()" in sql and "now()" not in sql.replace("auction_now()", "")
        for sql in searches
    )


def test_database_key_and_readiness(tmp_path):
    sizes = db_mod.Sizes()
    assert sizes.key == db_mod.Sizes().key
    assert db_mod.Sizes(items=1000).key != sizes.key
    data = tmp_path / sizes.key
    data.mkdir()
    assert not db_mod.ready(data, sizes)  # nothing generated yet
    (data / "PG_VERSION").write_text("15\n")
    (data / db_mod.READY).write_text(json.dumps({"key": db_mod.Sizes(items=5).key}))
    assert not db_mod.ready(data, sizes)  # another database's
    (data / db_mod.READY).write_text(json.dumps({"key": sizes.key}))
    assert db_mod.ready(data, sizes)
    assert db_mod.ids(sizes) == {
        "users": sizes.users,
        "items": sizes.items,
        "categories": sizes.categories,
        "regions": sizes.regions,
    }


def test_oracle_and_unknown_controllers_are_refused():
    with pytest.raises(ValueError, match="simulated host"):
        run_testbed("oracle", "wl1", 1, FilterParams())
    with pytest.raises(ValueError, match="unknown controller"):
        run_testbed("bogus", "wl1", 1, FilterParams())
    with pytest.raises(ValueError, match="unknown workload"):
        run_testbed("kalman", "wl9", 1, FilterParams())


# ------------------------------------------------------------------ real short runs

ROW_KEYS = {
    "interval",
    "time_s",
    "clients",
    "web_usage_pct",
    "web_allocation_pct",
    "web_mrt_s",
    "db_usage_pct",
    "db_allocation_pct",
    "db_mrt_s",
    "mrt_s",
    "completed_requests",
}


def _leftovers() -> list[Path]:
    root = Path("/sys/fs/cgroup")
    return [
        p
        for sub in ("cpu", "cpuacct", "cpuset", "unified", "")
        for p in (root / sub).glob("viresad-testbed-*")
    ]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("controller", "mimo"), [("kalman", False), ("static", False), ("kalman", True)]
)
def test_real_run(controller, mimo):
    reason = testbed_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    before = set(_leftovers())
    params = FilterParams()
    res = run_testbed(controller, "wl1", 1, params, duration_s=60.0, mimo=mimo)
    assert len(res.rows) == 12
    assert {k for r in res.rows for k in r} == ROW_KEYS
    assert res.summary.completed_requests > 0
    assert sum(r["completed_requests"] for r in res.rows) == res.summary.completed_requests
    assert any(r["mrt_s"] > 0 for r in res.rows)
    assert all(r["web_usage_pct"] > 0 for r in res.rows[1:])
    assert res.rows[0]["clients"] == round(WL1.base_clients * DEFAULT_SCALE)
    # the database was generated once (or before) and reused: prepared, not re-created
    assert db_mod.ready(db_mod.DATA_ROOT / db_mod.Sizes().key, db_mod.Sizes())
    assert res.db_prepare["size_mb"] > 100 and res.db_prepare["dead_tuples"] == 0
    if controller == "static":
        for r in res.rows:
            assert r["web_allocation_pct"] == params.a_max
            assert r["db_allocation_pct"] == params.a_max
        assert res.summary.allocation_pct == {"web": params.a_max, "db": params.a_max}
    else:  # the filter lowers the caps of tiers using far less than a_max
        assert min(r["db_allocation_pct"] for r in res.rows) < params.a_max
    # every process is gone and every group removed
    assert res.pids, "no process was seen in the tier groups"
    assert [p for p in res.pids if pid_alive(p)] == []
    assert res.group_dirs and not any(d.exists() for d in res.group_dirs)
    assert set(_leftovers()) == before


@pytest.mark.parametrize("version", [1, 2])
def test_cpu_shares_reach_the_tiers_parent(tmp_path, version):
    """A weight counts among siblings: the tiers' parent gets their sum, so raised shares
    outweigh the machine's other processes and not just each other."""
    from support.cgroup_tree import Tree

    from viresad.backends.cgroup import CgroupConfig
    from viresad.lab.testbed.run import _set_weight

    tree = Tree(tmp_path, version)
    tree.add("tb/web")
    tree.add("tb/db")
    cg = CgroupConfig(root=str(tmp_path), domains=(("web", "tb/web"), ("db", "tb/db")))
    _set_weight(cg, 4096)
    name = "cpu.shares" if version == 1 else "cpu.weight"
    got = {rel: (tree.cpu / rel / name).read_text().strip() for rel in ("tb", "tb/web", "tb/db")}
    if version == 1:
        assert got == {"tb": "8192", "tb/web": "4096", "tb/db": "4096"}
    else:
        assert got == {"tb": "800", "tb/web": "400", "tb/db": "400"}
