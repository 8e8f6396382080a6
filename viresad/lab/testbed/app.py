"""The web tier: a WSGI auction site rendering RUBiS's browsing pages from the database.

Pages (GET, read-only; the names of RUBiS's servlets): `/` (Home), `/Browse`,
`/BrowseCategories`, `/SearchItemsInCategory?category=&page=`, `/BrowseRegions`,
`/BrowseCategoriesInRegion?region=`, `/SearchItemsInRegion?category=&region=&page=`,
`/ViewItem?itemId=`, `/ViewUserInfo?userId=`, `/ViewBidHistory?itemId=`,
`/AboutMe?userId=` (RUBiS asks for a login there; this read-only variant takes the id).
Unknown paths are 404, bad or missing ids 400, a database error 500.

The queries are those of RUBiS's PHP pages for the same page (db.py has RUBiS's schema and
indexes): the searches filter the open items (`end_date >= auction_now()`, the database's
own clock, db.py) of a category, or of a category whose sellers live in a region, sort them
by end date and page with LIMIT/OFFSET; ViewItem reads the item, its seller, and its
maximum bid and bid count from the bids; ViewUserInfo joins the comments to their authors;
ViewBidHistory joins the bids to their bidders; AboutMe adds the items sold, bid on (with
the user's highest bid) and bought.

`make_app(connect)` builds the app over any DB-API connection factory whose cursors take
`%s` placeholders (psycopg 3 in the testbed; the tests pass a stub). The module-level
`application` (for `gunicorn viresad.lab.testbed.app:application`) connects with psycopg to
the DSN in `VIRESAD_TESTBED_DSN`, one autocommit connection per worker process, opened on
the first request (after the fork) and reopened after an error.

Render cost: rendering one of these pages in Python takes about 1 ms of CPU, far less than
the paper's PHP tier (its knee, 1,350 clients at 7 s think time saturating one CPU, means
~5 ms per request). `render_cpu_ms` (env `VIRESAD_TESTBED_RENDER_CPU_MS`, 0 = off) makes
every 200 page cost at least that much CPU time of the worker process (measured with
`time.process_time`, so a throttled worker does not count time it did not run): the
emulated template work gives the web tier a calibrated demand per request, like the
simulated host's demand per client.
"""

from __future__ import annotations

import contextlib
import html
import os
import time
from collections.abc import Callable, Iterable
from typing import Any
from urllib.parse import parse_qs

PAGE_SIZE = 25

Start = Callable[[str, list[tuple[str, str]]], Any]


class BadRequest(Exception):
    pass


def _int(q: dict[str, list[str]], name: str, default: int | None = None) -> int:
    vals = q.get(name)
    if not vals:
        if default is None:
            raise BadRequest(f"missing {name}")
        return default
    try:
        value = int(vals[0])
    except ValueError:
        raise BadRequest(f"{name} must be an integer") from None
    if value < 0:
        raise BadRequest(f"{name} must be >= 0")
    return value


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _page(title: str, body: Iterable[str]) -> str:
    return "".join(
        [
            '<!DOCTYPE html><html><head><meta charset="utf-8"><title>viresad auction: ',
            _e(title),
            "</title></head><body><h1>",
            _e(title),
            "</h1>",
            '<p><a href="/">Home</a> | <a href="/Browse">Browse</a></p>',
            *body,
            "</body></html>",
        ]
    )


def _table(header: Iterable[str], rows: Iterable[Iterable[object]]) -> str:
    out = ['<table border="1"><tr>']
    out += [f"<th>{_e(h)}</th>" for h in header]
    out.append("</tr>")
    for row in rows:
        out.append("<tr>")
        out += [f"<td>{cell}</td>" for cell in row]
        out.append("</tr>")
    out.append("</table>")
    return "".join(out)


def _items_table(rows: list[tuple]) -> str:
    return _table(
        ("Item", "Price", "Bids", "Ends"),
        (
            (
                f'<a href="/ViewItem?itemId={r[0]}">{_e(r[1])}</a>',
                _e(r[3] or r[2]),
                _e(r[4]),
                _e(r[5]),
            )
            for r in rows
        ),
    )


ITEM_COLS = "i.id, i.name, i.initial_price, i.max_bid, i.nb_of_bids, i.end_date"


class Pages:
    """One method per page: (cursor, query) -> (title, html body parts)."""

    @staticmethod
    def home(cur, q):
        return "Welcome", [
            "<p>An auction site in the spirit of RUBiS.</p>",
            '<p><a href="/Browse">Browse</a> | <a href="/AboutMe">About me</a></p>',
        ]

    @staticmethod
    def browse(cur, q):
        return "Browse", [
            '<ul><li><a href="/BrowseCategories">Browse all items by category'
            '</a></li><li><a href="/BrowseRegions">Browse items in a region'
            "</a></li></ul>"
        ]

    @staticmethod
    def browse_categories(cur, q):
        cur.execute("SELECT id, name FROM categories ORDER BY id")
        rows = cur.fetchall()
        items = "".join(
            f'<li><a href="/SearchItemsInCategory?category={r[0]}">{_e(r[1])}</a></li>'
            for r in rows
        )
        return "All categories", [f"<ul>{items}</ul>"]

    @staticmethod
    def search_items_in_category(cur, q):
        category, page = _int(q, "category"), _int(q, "page", 0)
        cur.execute("SELECT name FROM categories WHERE id = %s", (category,))
        row = cur.fetchone()
        if row is None:
            raise BadRequest(f"no category {category}")
        # RUBiS's SearchItemsByCategory: the open items of the category by end date
        cur.execute(
            f"SELECT {ITEM_COLS} FROM items i WHERE i.category = %s AND "
            "i.end_date >= auction_now() ORDER BY i.end_date LIMIT %s OFFSET %s",
            (category, PAGE_SIZE, page * PAGE_SIZE),
        )
        rows = cur.fetchall()
        nxt = f'<p><a href="/SearchItemsInCategory?category={category}&page={page + 1}">Next'
        return f"Items in category {row[0]}", [_items_table(rows), nxt + " page</a></p>"]

    @staticmethod
    def browse_regions(cur, q):
        cur.execute("SELECT id, name FROM regions ORDER BY id")
        items = "".join(
            f'<li><a href="/BrowseCategoriesInRegion?region={r[0]}">{_e(r[1])}</a></li>'
            for r in cur.fetchall()
        )
        return "All regions", [f"<ul>{items}</ul>"]

    @staticmethod
    def browse_categories_in_region(cur, q):
        region = _int(q, "region")
        cur.execute("SELECT name FROM regions WHERE id = %s", (region,))
        row = cur.fetchone()
        if row is None:
            raise BadRequest(f"no region {region}")
        cur.execute("SELECT id, name FROM categories ORDER BY id")
        items = "".join(
            f'<li><a href="/SearchItemsInRegion?category={r[0]}&region={region}">'
            f"{_e(r[1])}</a></li>"
            for r in cur.fetchall()
        )
        return f"Categories in {row[0]}", [f"<ul>{items}</ul>"]

    @staticmethod
    def search_items_in_region(cur, q):
        category, region, page = _int(q, "category"), _int(q, "region"), _int(q, "page", 0)
        cur.execute(
            f"SELECT {ITEM_COLS} FROM items i JOIN users u ON u.id = i.seller "
            "WHERE i.category = %s AND u.region = %s AND i.end_date >= auction_now() "
            "ORDER BY i.end_date LIMIT %s OFFSET %s",
            (category, region, PAGE_SIZE, page * PAGE_SIZE),
        )
        rows = cur.fetchall()
        return f"Items in category {category}, region {region}", [_items_table(rows)]

    @staticmethod
    def view_item(cur, q):
        item = _int(q, "itemId")
        cur.execute(
            "SELECT i.id, i.name, i.description, i.initial_price, i.quantity, "
            "i.buy_now, i.start_date, i.end_date, u.id, u.nickname "
            "FROM items i JOIN users u ON u.id = i.seller WHERE i.id = %s",
            (item,),
        )
        r = cur.fetchone()
        if r is None:
            raise BadRequest(f"no item {item}")
        # RUBiS's ViewItem reads the maximum bid and the bid count from the bids
        cur.execute("SELECT max(bid), count(*) FROM bids WHERE item_id = %s", (item,))
        max_bid, nb_bids = cur.fetchone() or (None, 0)
        winners = ""
        if r[4] > 1 and nb_bids:  # several units: the current winning bids
            cur.execute(
                "SELECT bid, qty FROM bids WHERE item_id = %s ORDER BY bid DESC LIMIT %s",
                (item, r[4]),
            )
            winners = _table(("Winning bid", "Qty"), ((_e(b), _e(n)) for b, n in cur.fetchall()))
        return _e(r[1]), [
            f"<p>{_e(r[2])}</p>",
            _table(
                ("Field", "Value"),
                [
                    ("Current price", _e(max_bid or r[3])),
                    ("Quantity", _e(r[4])),
                    ("Buy now", _e(r[5] if r[5] is not None else "-")),
                    ("Bids", f'<a href="/ViewBidHistory?itemId={r[0]}">{_e(nb_bids)}</a>'),
                    ("Started", _e(r[6])),
                    ("Ends", _e(r[7])),
                    ("Seller", f'<a href="/ViewUserInfo?userId={r[8]}">{_e(r[9])}</a>'),
                ],
            ),
            winners,
        ]

    @staticmethod
    def view_user_info(cur, q):
        user = _int(q, "userId")
        cur.execute(
            "SELECT u.nickname, u.firstname, u.lastname, u.email, u.rating, "
            "u.creation_date, r.name FROM users u JOIN regions r ON r.id = u.region "
            "WHERE u.id = %s",
            (user,),
        )
        r = cur.fetchone()
        if r is None:
            raise BadRequest(f"no user {user}")
        cur.execute(
            "SELECT c.date, c.rating, c.comment, f.id, f.nickname FROM comments c "
            "JOIN users f ON f.id = c.from_user_id WHERE c.to_user_id = %s "
            "ORDER BY c.date DESC",
            (user,),
        )
        comments = _table(
            ("Date", "From", "Rating", "Comment"),
            (
                (
                    _e(c[0]),
                    f'<a href="/ViewUserInfo?userId={c[3]}">{_e(c[4])}</a>',
                    _e(c[1]),
                    _e(c[2]),
                )
                for c in cur.fetchall()
            ),
        )
        info = _table(
            ("Field", "Value"),
            [
                ("Name", _e(f"{r[1]} {r[2]}")),
                ("Email", _e(r[3])),
                ("Rating", _e(r[4])),
                ("Member since", _e(r[5])),
                ("Region", _e(r[6])),
            ],
        )
        return f"Information about {r[0]}", [info, "<h2>Comments</h2>", comments]

    @staticmethod
    def view_bid_history(cur, q):
        item = _int(q, "itemId")
        cur.execute("SELECT name FROM items WHERE id = %s", (item,))
        r = cur.fetchone()
        if r is None:
            raise BadRequest(f"no item {item}")
        cur.execute(
            "SELECT b.bid, b.qty, b.date, u.id, u.nickname FROM bids b JOIN users u "
            "ON u.id = b.user_id WHERE b.item_id = %s ORDER BY b.date DESC",
            (item,),
        )
        bids = _table(
            ("Bid", "Qty", "Date", "Bidder"),
            (
                (
                    _e(b[0]),
                    _e(b[1]),
                    _e(b[2]),
                    f'<a href="/ViewUserInfo?userId={b[3]}">{_e(b[4])}</a>',
                )
                for b in cur.fetchall()
            ),
        )
        return f"Bid history of {r[0]}", [bids]

    @staticmethod
    def about_me(cur, q):
        user = _int(q, "userId", 1)
        title, body = Pages.view_user_info(cur, {"userId": [str(user)]})
        cur.execute(
            f"SELECT {ITEM_COLS} FROM items i WHERE i.seller = %s ORDER BY i.end_date", (user,)
        )
        selling = _items_table(cur.fetchall())
        # RUBiS's AboutMe: the items the user bid on, with the user's own highest bid
        cur.execute(
            f"SELECT {ITEM_COLS}, max(b.bid) FROM items i JOIN bids b ON b.item_id = i.id "
            "WHERE b.user_id = %s GROUP BY i.id ORDER BY i.end_date",
            (user,),
        )
        bidding = _items_table(cur.fetchall())
        cur.execute(
            f"SELECT {ITEM_COLS} FROM items i JOIN buy_now n ON n.item_id = i.id "
            "WHERE n.buyer_id = %s ORDER BY n.date DESC",
            (user,),
        )
        bought = _items_table(cur.fetchall())
        return title.replace("Information about", "About"), [
            *body,
            "<h2>Items you sell</h2>",
            selling,
            "<h2>Items you bid on</h2>",
            bidding,
            "<h2>Items you bought</h2>",
            bought,
        ]


ROUTES: dict[str, Callable[[Any, dict[str, list[str]]], tuple[str, list[str]]]] = {
    "/": Pages.home,
    "/Home": Pages.home,
    "/Browse": Pages.browse,
    "/BrowseCategories": Pages.browse_categories,
    "/SearchItemsInCategory": Pages.search_items_in_category,
    "/BrowseRegions": Pages.browse_regions,
    "/BrowseCategoriesInRegion": Pages.browse_categories_in_region,
    "/SearchItemsInRegion": Pages.search_items_in_region,
    "/ViewItem": Pages.view_item,
    "/ViewUserInfo": Pages.view_user_info,
    "/ViewBidHistory": Pages.view_bid_history,
    "/AboutMe": Pages.about_me,
}


def burn_cpu(until_cpu_s: float) -> int:
    """Spin (string formatting, like template work) until process CPU time reaches it."""
    n = 0
    while time.process_time() < until_cpu_s:
        for i in range(200):
            n += len(f"<td>{i}</td>")
    return n


def make_app(
    connect: Callable[[], Any], render_cpu_ms: float = 0.0
) -> Callable[[dict, Start], list[bytes]]:
    """A WSGI app over `connect()` (a DB-API connection, reused until an error)."""
    render_s = max(0.0, render_cpu_ms) / 1000.0
    state: dict[str, Any] = {"conn": None, "pid": None}

    def connection():
        if state["conn"] is None or state["pid"] != os.getpid():
            state["conn"], state["pid"] = connect(), os.getpid()
        return state["conn"]

    def drop():
        conn, state["conn"] = state["conn"], None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()

    def reply(start: Start, status: str, text: str) -> list[bytes]:
        body = text.encode("utf-8")
        start(
            status,
            [("Content-Type", "text/html; charset=utf-8"), ("Content-Length", str(len(body)))],
        )
        return [body]

    def app(environ: dict, start: Start) -> list[bytes]:
        handler = ROUTES.get(environ.get("PATH_INFO") or "/")
        if handler is None:
            return reply(start, "404 Not Found", _page("Not found", ["<p>No such page.</p>"]))
        if environ.get("REQUEST_METHOD", "GET") not in ("GET", "HEAD"):
            return reply(start, "405 Method Not Allowed", _page("Not allowed", []))
        query = parse_qs(environ.get("QUERY_STRING", ""))
        cpu0 = time.process_time()
        try:
            cur = connection().cursor()
            try:
                title, body = handler(cur, query)
            finally:
                cur.close()
        except BadRequest as err:
            return reply(start, "400 Bad Request", _page("Bad request", [f"<p>{_e(err)}</p>"]))
        except Exception as err:  # database down, connection lost: reconnect next time
            drop()
            return reply(
                start,
                "500 Internal Server Error",
                _page("Error", [f"<p>{_e(type(err).__name__)}</p>"]),
            )
        page = _page(title, body)
        if render_s:
            burn_cpu(cpu0 + render_s)
        return reply(start, "200 OK", page)

    return app


def _psycopg_connect():
    import psycopg

    dsn = os.environ.get("VIRESAD_TESTBED_DSN")
    if not dsn:
        raise RuntimeError("VIRESAD_TESTBED_DSN is not set")
    return psycopg.connect(dsn, autocommit=True)


application = make_app(
    _psycopg_connect, float(os.environ.get("VIRESAD_TESTBED_RENDER_CPU_MS", "0") or 0)
)
