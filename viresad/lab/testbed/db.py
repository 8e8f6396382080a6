"""The database tier: a private PostgreSQL cluster holding RUBiS-like auction data.

`PostgresCluster` runs the `postgres` server as the `postgres` user (the server refuses
root) on a data directory of its own, listening on 127.0.0.1 and a port of its own, with
its Unix socket in a fresh run directory: it never touches the machine's own clusters. The
server runs in the foreground as a child of the testbed (no pg_ctl daemonizing), so the
testbed can place it in the db cgroup before it forks its backends (they inherit the group)
and always knows the process to stop.

The data is made once and reused (`database(sizes)`): the first run generates it into
`DATA_ROOT/<key>` (the key names the sizes, the data seed and SCHEMA_VERSION), later runs
start the server on that directory, `prepare` it (vacuum only if anything was written,
statistics reset, tables and indexes loaded into shared buffers) and stop it again, so a
run's set-up and tear-down take seconds. The browsing mix is read-only, so the data a run
sees is the data the first run made. A lock file keeps two runs off one directory.

Durability is off (fsync, synchronous_commit, full_page_writes): a crash costs at most a
regeneration.

Data (`generate`, inside the server with `generate_series` and a seeded `random()`): the
seven tables of RUBiS's schema that its browsing pages read (users, items, bids, buy_now,
comments, categories, regions), at RUBiS-like volume (Sizes): 100,000 users in 62 regions,
66,000 items (twice RUBiS's open items, for the paper's share of db work: README.md here)
spread unevenly over 20 categories, up to 20 bids per item, up to 10 comments per user;
the indexes are RUBiS's (items by category and by seller,
users by region, bids by item and user, comments by both users): a category search reads
and sorts every item of the category, a region search also joins their sellers.
"""

from __future__ import annotations

import contextlib
import fcntl
import glob
import hashlib
import json
import os
import pwd
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

PG_USER = "postgres"
PG_PROGRAMS = ("initdb", "postgres")
# Where the generated clusters live between runs (VIRESAD_TESTBED_DATA overrides it).
DATA_ROOT = Path(os.environ.get("VIRESAD_TESTBED_DATA", "/var/tmp/viresad-testbed"))
SCHEMA_VERSION = 2  # bump when SCHEMA, INDEXES or generate change: a new key, a new cluster
DATA_SEED = 1  # one database for every run seed: the seeds vary the clients, not the data
READY = "viresad-data.json"  # written once generation is complete
LOCK_TIMEOUT_S = 600.0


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
    """Row counts of the generated database (RUBiS's generator: 1M users, ~33,000 open
    items over 20 categories, up to 20 bids per item, 62 regions). The items are doubled so
    that the db tier does the paper's share of the work (1.44 ms of CPU per request against
    0.66 ms with 33,000: viresad/lab/testbed/README.md); the users are fewer, which only
    one index lookup per user page sees."""

    users: int = 100_000
    items: int = 66_000
    max_bids_per_item: int = 20  # uniform 0..max per item, ~10 on average
    max_comments_per_user: int = 10  # uniform 0..max per user, as comments received
    buy_now_share: float = 0.1  # items with a buy-now price (RUBiS: 10 %)
    categories: int = 20
    regions: int = 62
    category_skew: float = 1.5  # category = 1 + floor(n * U^skew): category 1 the largest

    @property
    def key(self) -> str:
        """The name of this database's directory under DATA_ROOT."""
        text = json.dumps({**asdict(self), "seed": DATA_SEED, "v": SCHEMA_VERSION}, sort_keys=True)
        return f"rubis-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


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

SERVER_SETTINGS = {
    "listen_addresses": "127.0.0.1",
    "fsync": "off",
    "synchronous_commit": "off",
    "full_page_writes": "off",
    "max_connections": "40",
    "shared_buffers": "256MB",  # the whole database fits: runs read no disk
    "jit": "off",  # compiled plans would make a query's cost depend on its history
    "logging_collector": "off",
    "autovacuum": "off",  # read-only runs; prepare() vacuums when something was written
}


class PostgresCluster:
    """A private server on `data` (a cluster directory): `init()` (a new one), `start()`,
    `connect()`, `stop()`, `cleanup()` (removes the run directory, and `data` too when the
    cluster was `ephemeral`)."""

    def __init__(
        self,
        data: Path | None = None,
        bin_dir: Path | None = None,
        port: int | None = None,
        base_dir: str | None = None,
    ) -> None:
        found = bin_dir or find_pg_bin()
        if found is None:
            raise RuntimeError("no PostgreSQL server binaries (initdb, postgres) found")
        self.bin_dir = Path(found)
        self.port = port or free_port()
        self.base = Path(tempfile.mkdtemp(prefix="viresad-testbed-pg-", dir=base_dir))
        self.ephemeral = data is None
        self.data = self.base / "data" if data is None else Path(data)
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
        self.data.mkdir(parents=True, exist_ok=True)  # initdb takes an empty directory
        os.chown(self.data, self.uid, self.gid)
        os.chmod(self.data, 0o700)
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
        cmd = [str(self.bin_dir / "postgres"), "-D", str(self.data), "-p", str(self.port)]
        cmd += ["-k", str(self.base)]
        for name, value in SERVER_SETTINGS.items():
            cmd += ["-c", f"{name}={value}"]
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


# RUBiS's schema (rubis.sql) for the tables its browsing pages read, its column names.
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

# RUBiS's indexes (rubis.sql): category alone, not (category, end_date), so a search sorts.
INDEXES = """
CREATE INDEX items_category ON items (category);
CREATE INDEX items_seller ON items (seller);
CREATE INDEX users_region ON users (region);
CREATE INDEX users_auth ON users (nickname, password);
CREATE INDEX bids_item ON bids (item_id);
CREATE INDEX bids_user ON bids (user_id);
CREATE INDEX comments_from ON comments (from_user_id);
CREATE INDEX comments_to ON comments (to_user_id);
CREATE INDEX comments_item ON comments (item_id);
CREATE INDEX buy_now_buyer ON buy_now (buyer_id);
CREATE INDEX buy_now_item ON buy_now (item_id);
ANALYZE;
"""

TABLES = ("categories", "regions", "users", "items", "bids", "buy_now", "comments")


def generate(conn, sizes: Sizes = Sizes(), seed: int = DATA_SEED) -> dict[str, int]:
    """Create and fill the schema (deterministic for a seed, up to the clock: the dates are
    relative to the generation time, which `auction_now()` returns ever after, so a reused
    database's open auctions stay open); returns `ids(sizes)`."""
    u, n, c, r = sizes.users, sizes.items, sizes.categories, sizes.regions
    stmts = [
        "DROP SCHEMA public CASCADE",
        "CREATE SCHEMA public",
        *[s for s in SCHEMA.split(";") if s.strip()],
        # RUBiS's pages compare with NOW(); this database's now is the moment it was made
        "CREATE FUNCTION auction_now() RETURNS timestamp LANGUAGE sql IMMUTABLE AS "
        f"$$ SELECT timestamp '{time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())}' $$",
        # setseed takes [-1, 1]; one session, statements in a fixed order: same data per seed
        f"SELECT setseed({((seed * 7919) % 20000) / 10000.0 - 1.0})",
        f"INSERT INTO categories SELECT g, (ARRAY{list(CATEGORY_NAMES)!r})[1 + (g - 1) % "
        f"{len(CATEGORY_NAMES)}] || CASE WHEN g > {len(CATEGORY_NAMES)} THEN ' ' || g ELSE '' "
        f"END FROM generate_series(1, {c}) g",
        f"INSERT INTO regions SELECT g, 'Region ' || g FROM generate_series(1, {r}) g",
        f"""INSERT INTO users SELECT g, 'Great' || g, 'User' || g, 'user' || g,
            'password' || g, 'user' || g || '@example.org', (random() * 10)::int - 2,
            round((random() * 1000)::numeric, 2), auction_now() - random() * interval
            '700 days', 1 + floor(random() * {r})::int FROM generate_series(1, {u}) g""",
        f"""INSERT INTO items SELECT g, 'Item ' || g || ' ' || substr(md5(g::text), 1, 8),
            repeat('This is a very nice item number ' || g || '. ', 3 + (random() * 6)::int),
            p, 1 + (random() * 5)::int, p * 1.2,
            CASE WHEN random() < {sizes.buy_now_share} THEN p * 2 END, 0, NULL, s0,
            s0 + (1 + floor(random() * 7)) * interval '1 day',
            1 + floor(random() * {u})::int,
            1 + floor(power(random(), {sizes.category_skew}) * {c})::int
            FROM (SELECT g, round((1 + random() * 200)::numeric, 2) AS p,
                         auction_now() - random() * interval '6 days' AS s0
                  FROM generate_series(1, {n}) g) s""",
        f"""INSERT INTO bids SELECT row_number() OVER (), 1 + floor(random() * {u})::int,
            i.id, 1, b, b * 1.1, i.start_date + random() * (auction_now() - i.start_date)
            FROM (SELECT id, start_date, initial_price,
                         floor(random() * {sizes.max_bids_per_item + 1})::int AS k
                  FROM items) i,
            LATERAL (SELECT round((i.initial_price * (1 + random() * 0.5 * j))::numeric, 2)
                     AS b FROM generate_series(1, i.k) j) s""",
        f"""INSERT INTO comments SELECT row_number() OVER (), 1 + floor(random() * {u})::int,
            t.id, 1 + floor(random() * {n})::int, (random() * 10)::int - 5,
            auction_now() - random() * interval '700 days',
            'Comment about ' || t.id || ': ' || repeat('a fine trader ', 1 + (random() * 8)::int)
            FROM (SELECT id, floor(random() * {sizes.max_comments_per_user + 1})::int AS k
                  FROM users) t, LATERAL generate_series(1, t.k) j""",
        f"""INSERT INTO buy_now SELECT row_number() OVER (), 1 + floor(random() * {u})::int,
            id, 1, start_date + random() * (auction_now() - start_date)
            FROM items WHERE buy_now IS NOT NULL AND random() < 0.5""",
        """UPDATE items SET nb_of_bids = s.cnt, max_bid = s.mx FROM
            (SELECT item_id, count(*) AS cnt, max(bid) AS mx FROM bids GROUP BY item_id) s
            WHERE items.id = s.item_id""",
        *[s for s in INDEXES.split(";") if s.strip()],
        "VACUUM (FREEZE, ANALYZE)",
    ]
    with conn.cursor() as cur:
        for s in stmts:
            cur.execute(s)
    return ids(sizes)


def ids(sizes: Sizes) -> dict[str, int]:
    """The id ranges the client draws from (ids are 1..n)."""
    return {
        "users": sizes.users,
        "items": sizes.items,
        "categories": sizes.categories,
        "regions": sizes.regions,
    }


def prepare(conn) -> dict[str, float]:
    """A reused database's reset before a run: vacuum if a run wrote anything (the
    browsing mix does not), statistics reset, every table and index read into shared
    buffers (pg_prewarm where the server has it) so each run starts equally warm.
    Returns {"dead_tuples", "size_mb", "prewarm_blocks"}."""
    with conn.cursor() as cur:
        cur.execute("SELECT coalesce(sum(n_dead_tup), 0) FROM pg_stat_user_tables")
        dead = float(cur.fetchone()[0])
        if dead > 0:
            cur.execute("VACUUM ANALYZE")
        cur.execute("SELECT pg_stat_reset()")
        cur.execute("SELECT pg_database_size(current_database()) / 1048576.0")
        size_mb = float(cur.fetchone()[0])
        blocks = 0.0
        try:
            cur.execute("CREATE EXTENSION IF NOT EXISTS pg_prewarm")
            cur.execute(
                "SELECT coalesce(sum(pg_prewarm(c.oid)), 0) FROM pg_class c JOIN pg_namespace n"
                " ON n.oid = c.relnamespace WHERE n.nspname = 'public' AND c.relkind IN ('r', 'i')"
            )
            blocks = float(cur.fetchone()[0])
        except Exception:  # no pg_prewarm: a sequential read leaves the OS cache warm
            for table in TABLES:
                cur.execute(f"SELECT count(*) FROM {table}")
    return {"dead_tuples": dead, "size_mb": size_mb, "prewarm_blocks": blocks}


@contextlib.contextmanager
def _locked(path: Path, timeout_s: float) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{path} stays locked (another testbed run?)") from None
                time.sleep(0.5)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ready(data: Path, sizes: Sizes) -> bool:
    """True when `data` holds a complete database of these sizes."""
    try:
        meta = json.loads((data / READY).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return meta.get("key") == sizes.key and (data / "PG_VERSION").exists()


@contextlib.contextmanager
def database(
    sizes: Sizes = Sizes(),
    root: Path = DATA_ROOT,
    log: Callable[[str], None] | None = None,
    lock_timeout_s: float = LOCK_TIMEOUT_S,
) -> Iterator[Path]:
    """The cluster directory of `sizes`' database, generated on first use (into a
    temporary sibling, renamed once complete: an interrupted generation leaves no
    half-made database); held under an exclusive lock for the caller's run."""
    say = log or (lambda _m: None)
    data = root / sizes.key
    with _locked(root / f"{sizes.key}.lock", lock_timeout_s):
        if not ready(data, sizes):
            shutil.rmtree(data, ignore_errors=True)
            t0 = time.monotonic()
            say(f"generating the database {data} (once)")
            partial = root / f"{sizes.key}.partial"
            shutil.rmtree(partial, ignore_errors=True)
            cluster = PostgresCluster(data=partial)
            try:
                cluster.init()
                cluster.start()
                with cluster.connect() as conn:
                    generate(conn, sizes)
                cluster.stop()
                meta = {"key": sizes.key, "sizes": asdict(sizes), "seed": DATA_SEED}
                (partial / READY).write_text(json.dumps(meta) + "\n", encoding="utf-8")
                os.chown(partial / READY, cluster.uid, cluster.gid)
                partial.rename(data)
            finally:
                cluster.cleanup()
                shutil.rmtree(partial, ignore_errors=True)
            say(f"database generated in {time.monotonic() - t0:.1f} s")
        yield data
