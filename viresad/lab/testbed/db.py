"""The database tier: a private PostgreSQL cluster and the auction data generated at start.

`PostgresCluster` runs `initdb` and the `postgres` server as the `postgres` user (the
server refuses root) on a fresh private data directory, listening on 127.0.0.1 and a
port of its own, with its Unix socket inside the data directory: it never touches the
machine's own clusters. The server runs in the foreground as a child of the testbed
(no pg_ctl daemonizing), so the testbed can place it in the db cgroup before it forks its
backends (they inherit the group) and always knows the process to stop.

Durability is switched off (fsync, synchronous_commit, full_page_writes): the data is
regenerated at every start and only read during a run.

`generate(conn, sizes, seed)` creates the auction schema of RUBiS's browsing pages (users,
items, bids, buy_now, comments, categories, regions) and fills it inside the server with
`generate_series` and a seeded `random()`, in a few seconds.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

PG_USER = "postgres"
PG_PROGRAMS = ("initdb", "postgres")


def find_pg_bin() -> Path | None:
    """The directory holding initdb and postgres: Debian's /usr/lib/postgresql/N/bin (the
    newest N), else wherever PATH finds them (symlinks resolved, e.g. /usr/local/bin/postgres
    -> /usr/lib/postgresql/15/bin/postgres on the project machine)."""
    candidates = sorted(
        glob.glob("/usr/lib/postgresql/*/bin"),
        key=lambda p: [int(x) if x.isdigit() else 0 for x in Path(p).parent.name.split(".")],
        reverse=True,
    )
    for directory in candidates:
        if all(os.access(Path(directory, p), os.X_OK) for p in PG_PROGRAMS):
            return Path(directory)
    found = [shutil.which(p) for p in PG_PROGRAMS]
    if all(found):
        dirs = {Path(os.path.realpath(f)).parent for f in found if f}
        if len(dirs) == 1:
            return dirs.pop()
    return None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class Sizes:
    """Row counts of the generated database (RUBiS's default is far larger: 1M users)."""

    users: int = 20_000
    items: int = 10_000
    bids_per_item: int = 10
    comments: int = 20_000
    buy_now: int = 2_000
    categories: int = 20
    regions: int = 62
    page_size: int = 25  # items per search result page (as the app renders them)


CATEGORY_NAMES = (
    "Antiques",
    "Art",
    "Books",
    "Business",
    "Clothing",
    "Coins",
    "Collectibles",
    "Computers",
    "Consumer Electronics",
    "Dolls",
    "Home and Garden",
    "Jewelry",
    "Movies",
    "Music",
    "Photo",
    "Pottery",
    "Sports",
    "Stamps",
    "Tickets",
    "Toys",
)


class PostgresCluster:
    """A private cluster: `init()`, `start(preexec)`, `connect()`, `stop()`, `cleanup()`."""

    def __init__(
        self, bin_dir: Path | None = None, port: int | None = None, base_dir: str | None = None
    ) -> None:
        found = bin_dir or find_pg_bin()
        if found is None:
            raise RuntimeError("no PostgreSQL server binaries (initdb, postgres) found")
        self.bin_dir = Path(found)
        self.port = port or free_port()
        self.base = Path(tempfile.mkdtemp(prefix="viresad-testbed-pg-", dir=base_dir))
        self.data = self.base / "data"
        self.log_path = self.base / "server.log"
        self.proc: subprocess.Popen[bytes] | None = None
        pw = pwd.getpwnam(PG_USER)
        self.uid, self.gid = pw.pw_uid, pw.pw_gid
        os.chown(self.base, self.uid, self.gid)
        os.chmod(self.base, 0o700)

    @property
    def dsn(self) -> str:
        return f"host=127.0.0.1 port={self.port} user={PG_USER} dbname=postgres"

    def _as_postgres(self, extra: Callable[[], None] | None = None) -> Callable[[], None]:
        uid, gid = self.uid, self.gid

        def setup() -> None:
            if extra is not None:
                extra()  # as root: cgroup moves
            os.setgroups([])
            os.setgid(gid)
            os.setuid(uid)

        return setup

    def init(self) -> None:
        cmd = [
            str(self.bin_dir / "initdb"),
            "-D",
            str(self.data),
            "-U",
            PG_USER,
            "--auth=trust",
            "-E",
            "UTF8",
            "--locale=C",
            "--no-sync",
        ]
        res = subprocess.run(
            cmd, preexec_fn=self._as_postgres(), capture_output=True, cwd=self.base, check=False
        )
        if res.returncode != 0:
            raise RuntimeError(f"initdb failed: {res.stderr.decode(errors='replace')[-2000:]}")

    def start(self, preexec: Callable[[], None] | None = None, timeout_s: float = 30.0) -> int:
        """Start the server in the foreground (its own session); `preexec` runs in the child
        as root before it becomes postgres (the testbed moves it into the db cgroup)."""
        cmd = [
            str(self.bin_dir / "postgres"),
            "-D",
            str(self.data),
            "-p",
            str(self.port),
            "-k",
            str(self.base),
            "-c",
            "listen_addresses=127.0.0.1",
            "-c",
            "fsync=off",
            "-c",
            "synchronous_commit=off",
            "-c",
            "full_page_writes=off",
            "-c",
            "max_connections=40",
            "-c",
            "shared_buffers=64MB",
            "-c",
            "logging_collector=off",
        ]
        log = open(self.log_path, "ab")  # noqa: SIM115 - handed to the child
        try:
            self.proc = subprocess.Popen(
                cmd,
                preexec_fn=self._as_postgres(preexec),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=log,
                cwd=self.base,
                start_new_session=True,
            )
        finally:
            log.close()
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"postgres exited at start (code {self.proc.returncode}): {self.log_tail()}"
                )
            try:
                with self.connect(connect_timeout=2):
                    return self.proc.pid
            except Exception:
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"postgres not ready after {timeout_s} s: {self.log_tail()}"
                    ) from None
                time.sleep(0.2)

    def log_tail(self, n: int = 2000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def connect(self, **kw: object):  # -> psycopg.Connection
        import psycopg

        return psycopg.connect(self.dsn, autocommit=True, **kw)  # type: ignore[arg-type]

    def stop(self, timeout_s: float = 15.0) -> None:
        """Fast shutdown (SIGINT), then SIGKILL of its whole process group."""
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)  # stragglers of the group, if any

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self.base, ignore_errors=True)


SCHEMA = """
CREATE TABLE categories (id int PRIMARY KEY, name text NOT NULL);
CREATE TABLE regions (id int PRIMARY KEY, name text NOT NULL);
CREATE TABLE users (
  id int PRIMARY KEY, firstname text, lastname text, nickname text NOT NULL,
  password text, email text, rating int, balance numeric(10,2),
  creation_date timestamp, region int NOT NULL REFERENCES regions);
CREATE TABLE items (
  id int PRIMARY KEY, name text, description text, initial_price numeric(10,2),
  quantity int, reserve_price numeric(10,2), buy_now numeric(10,2), nb_of_bids int,
  max_bid numeric(10,2), start_date timestamp, end_date timestamp,
  seller int NOT NULL REFERENCES users, category int NOT NULL REFERENCES categories);
CREATE TABLE bids (
  id int PRIMARY KEY, user_id int NOT NULL REFERENCES users, item_id int NOT NULL
  REFERENCES items, qty int, bid numeric(10,2), max_bid numeric(10,2), date timestamp);
CREATE TABLE buy_now (
  id int PRIMARY KEY, buyer_id int NOT NULL REFERENCES users, item_id int NOT NULL
  REFERENCES items, qty int, date timestamp);
CREATE TABLE comments (
  id int PRIMARY KEY, from_user_id int NOT NULL REFERENCES users, to_user_id int NOT NULL
  REFERENCES users, item_id int NOT NULL REFERENCES items, rating int, date timestamp,
  comment text);
"""

INDEXES = """
CREATE INDEX items_category ON items (category, end_date);
CREATE INDEX items_seller ON items (seller);
CREATE INDEX users_region ON users (region);
CREATE INDEX bids_item ON bids (item_id);
CREATE INDEX bids_user ON bids (user_id);
CREATE INDEX comments_to ON comments (to_user_id);
CREATE INDEX buy_now_buyer ON buy_now (buyer_id);
ANALYZE;
"""


def generate(conn, sizes: Sizes = Sizes(), seed: int = 1) -> dict[str, int]:
    """Create and fill the schema (deterministic for a seed); returns the id ranges the
    client draws from: {"users", "items", "categories", "regions"} (ids are 1..n)."""
    u, n, c, r = sizes.users, sizes.items, sizes.categories, sizes.regions
    nb = n * sizes.bids_per_item
    # setseed takes [-1, 1]; one session, statements in a fixed order: same data per seed
    stmts = [
        "DROP SCHEMA public CASCADE",
        "CREATE SCHEMA public",
        *[s for s in SCHEMA.split(";") if s.strip()],
        f"SELECT setseed({((seed * 7919) % 20000) / 10000.0 - 1.0})",
        f"INSERT INTO categories SELECT g, (ARRAY{list(CATEGORY_NAMES)!r})[1 + (g - 1) % "
        f"{len(CATEGORY_NAMES)}] || CASE WHEN g > {len(CATEGORY_NAMES)} THEN ' ' || g ELSE '' "
        f"END FROM generate_series(1, {c}) g",
        f"INSERT INTO regions SELECT g, 'Region ' || g FROM generate_series(1, {r}) g",
        f"""INSERT INTO users SELECT g, 'Great' || g, 'User' || g, 'user' || g,
            'password' || g, 'user' || g || '@example.org', (random() * 10)::int - 2,
            round((random() * 1000)::numeric, 2), now() - random() * interval '700 days',
            1 + (random() * ({r} - 1))::int FROM generate_series(1, {u}) g""",
        f"""INSERT INTO items SELECT g, 'Item ' || g || ' ' || substr(md5(g::text), 1, 8),
            repeat('This is a very nice item number ' || g || '. ', 3 + (random() * 6)::int),
            p, 1 + (random() * 5)::int, p * 1.2, CASE WHEN random() < 0.1 THEN p * 2 END,
            0, 0, now() - random() * interval '7 days', now() + (1 + random() * 30) * interval
            '1 day', 1 + (random() * ({u} - 1))::int, 1 + (random() * ({c} - 1))::int
            FROM (SELECT g, round((1 + random() * 200)::numeric, 2) AS p
                  FROM generate_series(1, {n}) g) s""",
        f"""INSERT INTO bids SELECT g, 1 + (random() * ({u} - 1))::int,
            1 + (random() * ({n} - 1))::int, 1, b, b * 1.1,
            now() - random() * interval '7 days'
            FROM (SELECT g, round((1 + random() * 300)::numeric, 2) AS b
                  FROM generate_series(1, {nb}) g) s""",
        f"""INSERT INTO comments SELECT g, 1 + (random() * ({u} - 1))::int,
            1 + (random() * ({u} - 1))::int, 1 + (random() * ({n} - 1))::int,
            (random() * 10)::int - 5, now() - random() * interval '700 days',
            'Comment ' || g || ': ' || repeat('a fine trader ', 1 + (random() * 8)::int)
            FROM generate_series(1, {sizes.comments}) g""",
        f"""INSERT INTO buy_now SELECT g, 1 + (random() * ({u} - 1))::int,
            1 + (random() * ({n} - 1))::int, 1, now() - random() * interval '30 days'
            FROM generate_series(1, {sizes.buy_now}) g""",
        """UPDATE items SET nb_of_bids = s.cnt, max_bid = s.mx FROM
            (SELECT item_id, count(*) AS cnt, max(bid) AS mx FROM bids GROUP BY item_id) s
            WHERE items.id = s.item_id""",
        *[s for s in INDEXES.split(";") if s.strip()],
    ]
    with conn.cursor() as cur:
        for s in stmts:
            cur.execute(s)
    return {"users": u, "items": n, "categories": c, "regions": r}
