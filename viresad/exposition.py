"""The /metrics endpoint: a pre-rendered page behind a small, bounded HTTP server.

The registry is rendered (prometheus_client.generate_latest, and gzip) by one thread, on
demand and at most once per `MAX_AGE_S` (plus once per published snapshot): a scrape that
finds the page older than that, or a snapshot published since, asks for a new one and waits
for it (`RENDER_WAIT_S` at most, else it gets the last); every scrape meanwhile shares those
bytes. So the counters a scrape sees are at most a second old, a sparse scraper (Prometheus,
every 15 s) costs one render per scrape as before, and 200 scrapers cost no more than one.

The server is asyncio on one thread (standard library only), bound to the configured address:
- at most `MAX_CONNECTIONS` connections are served at once; beyond that the server stops
  accepting, so new ones wait in the kernel's listen backlog (`BACKLOG`), not refused;
- a request head must arrive whole within `REQUEST_TIMEOUT_S` (a deadline, not an idle
  timeout: a client trickling bytes is dropped) and the response be taken within
  `WRITE_TIMEOUT_S`, so a slow client holds one slot for a bounded time and nothing else;
- one request per connection (`Connection: close`), GET and HEAD of /metrics and of / (a
  link), 404 elsewhere, 405 for other methods, gzip when Accept-Encoding asks for it.
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from prometheus_client import CollectorRegistry, generate_latest

try:
    from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4
except ImportError:  # prometheus-client < 0.23 (Debian 12 ships 0.16), where LATEST is 0.0.4
    from prometheus_client.exposition import CONTENT_TYPE_LATEST as CONTENT_TYPE_PLAIN_0_0_4

log = logging.getLogger(__name__)

# Defaults, sized for one Prometheus (or a few) plus curl; see docs/operating.md "Scrapes".
MAX_CONNECTIONS = 128  # served at once: far under a systemd service's 1024 open files
BACKLOG = 1024  # connections the kernel queues meanwhile (capped by net.core.somaxconn)
REQUEST_TIMEOUT_S = 5.0  # to receive the whole request head
WRITE_TIMEOUT_S = 10.0  # to take the whole response (Prometheus' default scrape_timeout)
MAX_AGE_S = 1.0  # a page older than this is rendered anew for the next scrape
# A scrape waits this long for a new page, then takes the last one. A render takes
# milliseconds, but seconds on a slow Dom0 (Xen under QEMU TCG): there a 2-s wait served a
# page one control step old, whose caps were no longer the hypervisor's. Below Prometheus'
# default scrape_timeout (10 s).
RENDER_WAIT_S = 8.0
MAX_HEAD_BYTES = 8192  # a request head longer than this is refused (431)
GZIP_LEVEL = 6  # 1,000 domains: 357 kB -> 22 kB in 1.3 ms (level 9: 3.9 ms, same size)
LINGER_S = 2.0  # after the response, for the client to close its side
STOP_TIMEOUT_S = 2.0  # to wait for each thread at shutdown
RENDER_ERROR_LOG_EVERY_S = 60.0

_INDEX = (
    b"<html><head><title>viresad</title></head><body>"
    b'<h1>viresad</h1><p><a href="/metrics">Metrics</a></p></body></html>\n'
)


@dataclass(frozen=True)
class Limits:
    max_connections: int = MAX_CONNECTIONS
    backlog: int = BACKLOG
    request_timeout_s: float = REQUEST_TIMEOUT_S
    write_timeout_s: float = WRITE_TIMEOUT_S


@dataclass(frozen=True)
class Page:
    """One rendering, as whole HTTP responses ready to send."""

    body: bytes  # the exposition text, as generate_latest gives it
    identity: bytes  # status line + headers + body
    gzipped: bytes  # the same with the body gzip-compressed
    rendered_at_s: float  # time.monotonic()


def _response(status: str, content_type: str, body: bytes, extra: tuple[str, ...] = ()) -> bytes:
    head = [
        f"HTTP/1.1 {status}",
        f"Content-Type: {content_type}",
        f"Content-Length: {len(body)}",
        "Connection: close",
        *extra,
    ]
    return ("\r\n".join(head) + "\r\n\r\n").encode("ascii") + body


def _unavailable() -> Page:
    """What /metrics serves until a rendering succeeds (every one so far has failed)."""
    body = b"viresad: no metrics yet: rendering them failed (see the daemon's log)\n"
    response = _response("503 Service Unavailable", "text/plain; charset=utf-8", body)
    return Page(body=body, identity=response, gzipped=response, rendered_at_s=time.monotonic())


def _head_only(response: bytes) -> bytes:
    return response[: response.index(b"\r\n\r\n") + 4]


class Renderer:
    """Renders the registry into a `Page` on its own thread when asked; `page` is the last."""

    def __init__(self, registry: CollectorRegistry, max_age_s: float = MAX_AGE_S) -> None:
        self._registry = registry
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._waiting: list[Callable[[Page], None]] = []
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="viresad-render", daemon=True)
        self._logged_at = -RENDER_ERROR_LOG_EVERY_S
        self.published = 0  # snapshots published (poke)
        self._rendered = 0  # the value of `published` when the last render started
        self._rendered_at_s = 0.0  # when the last render (even a failed one) ended
        self.renders = 0
        self.page = _unavailable()  # kept if the first rendering fails (a collector raises)
        self.render_now()  # the first scrape finds a page

    def fresh(self) -> bool:
        age_s = time.monotonic() - self._rendered_at_s
        return self._rendered == self.published and age_s <= self.max_age_s

    def poke(self, *_args: object) -> None:
        """A snapshot was published: the next scrape gets a new page."""
        self.published += 1

    def request(self, done: Callable[[Page], None]) -> None:
        """Render soon, on the render thread, then call `done(page)` there."""
        with self._lock:
            self._waiting.append(done)
        self._wake.set()

    def render_now(self) -> Page:
        """Render on the calling thread (the render thread; start-up, tests)."""
        published, started_s = self.published, time.monotonic()
        try:
            self.page = self._render(started_s)
        except Exception:  # a backend's collector failing: keep serving the last good page
            if started_s - self._logged_at >= RENDER_ERROR_LOG_EVERY_S:
                self._logged_at = started_s
                log.exception("rendering /metrics failed; serving the last good page")
        # After the page (see fresh()); from the end, so a slow render is not redone at once.
        self._rendered, self._rendered_at_s = published, time.monotonic()
        return self.page

    def _render(self, started_s: float) -> Page:
        body = generate_latest(self._registry)
        self.renders += 1
        ctype = CONTENT_TYPE_PLAIN_0_0_4
        vary = ("Vary: Accept-Encoding",)
        return Page(
            body=body,
            identity=_response("200 OK", ctype, body, vary),
            gzipped=_response(
                "200 OK",
                ctype,
                gzip.compress(body, compresslevel=GZIP_LEVEL),
                ("Content-Encoding: gzip", *vary),
            ),
            rendered_at_s=started_s,
        )

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(STOP_TIMEOUT_S)

    def _run(self) -> None:
        while True:
            self._wake.wait()
            if self._stop.is_set():
                return
            self._wake.clear()
            with self._lock:
                waiting, self._waiting = self._waiting, []
            if waiting:  # else a wake-up for requests an earlier render already answered
                page = self.render_now()
                for done in waiting:
                    done(page)


@dataclass(frozen=True)
class Request:
    method: str
    path: str
    gzip: bool


class BadRequest(Exception):
    def __init__(self, status: str) -> None:
        super().__init__(status)
        self.status = status


def parse_head(head: bytes) -> Request:
    """The request line and the one header that matters (Accept-Encoding)."""
    try:
        lines = head.decode("latin-1").split("\r\n")
        method, target, version = lines[0].split(" ")
    except ValueError:
        raise BadRequest("400 Bad Request") from None
    if not version.startswith("HTTP/1."):
        raise BadRequest("505 HTTP Version Not Supported")
    wants_gzip = False
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if sep and name.strip().lower() == "accept-encoding":
            wants_gzip = wants_gzip or _accepts_gzip(value)
    return Request(method, target.split("?", 1)[0], wants_gzip)


def _accepts_gzip(value: str) -> bool:
    for item in value.split(","):
        coding, _, params = item.strip().partition(";")
        if coding.strip().lower() in ("gzip", "x-gzip"):
            q = params.strip().lower()
            return not (q.startswith("q=") and q[2:].strip() in ("0", "0.0", "0.00", "0.000"))
    return False


_NOT_FOUND = _response("404 Not Found", "text/plain; charset=utf-8", b"Not found: try /metrics\n")
_NOT_ALLOWED = _response(
    "405 Method Not Allowed", "text/plain; charset=utf-8", b"GET or HEAD\n", ("Allow: GET, HEAD",)
)
_INDEX_PAGE = _response("200 OK", "text/html; charset=utf-8", _INDEX)


def respond(request: Request, page: Page) -> bytes:
    if request.method not in ("GET", "HEAD"):
        return _NOT_ALLOWED
    if request.path == "/metrics":
        out = page.gzipped if request.gzip else page.identity
    elif request.path == "/":
        out = _INDEX_PAGE
    else:
        out = _NOT_FOUND
    return _head_only(out) if request.method == "HEAD" else out


def _error(status: str) -> bytes:
    return _response(status, "text/plain; charset=utf-8", status.encode("ascii") + b"\n")


class ExpositionServer:
    """The bounded server. `server_port`, `shutdown()` and `server_close()` as socketserver's,
    which the daemon calls."""

    def __init__(
        self,
        renderer: Renderer,
        host: str,
        port: int,
        limits: Limits,
    ) -> None:
        self.renderer = renderer
        self.limits = limits
        self._sock = _listen(host, port, limits.backlog)
        self.server_address = self._sock.getsockname()
        self.server_port: int = self.server_address[1]
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._stopped = False
        self.connections = 0  # accepted and not yet closed (tests, at most max_connections)
        self._next_page: asyncio.Future[Page] | None = None  # the render scrapes wait for
        self._next_page_for = -1  # the renderer's `published` when it was asked for
        self.thread = threading.Thread(target=self._run, name="viresad-metrics", daemon=True)

    def start(self) -> None:
        self.renderer.start()
        self.thread.start()
        self._started.wait(STOP_TIMEOUT_S)

    def shutdown(self) -> None:
        """Stop serving: open connections are dropped, the threads joined (bounded)."""
        if self._stopped:
            return
        self._stopped = True
        if self.thread.is_alive():
            with contextlib.suppress(RuntimeError):  # the loop already closed
                self._loop.call_soon_threadsafe(self._main.cancel)
            self.thread.join(STOP_TIMEOUT_S)
        self.renderer.stop()
        self.server_close()

    def server_close(self) -> None:
        self._sock.close()

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._main = self._loop.create_task(self._serve())
        self._loop.call_soon(self._started.set)
        with contextlib.suppress(asyncio.CancelledError):
            self._loop.run_until_complete(self._main)
        self._loop.close()

    async def _serve(self) -> None:
        loop = asyncio.get_running_loop()
        slots = asyncio.Semaphore(self.limits.max_connections)
        tasks: set[asyncio.Task[None]] = set()
        try:
            while True:
                await slots.acquire()  # at the limit, stop accepting: the backlog queues
                try:
                    conn, _addr = await loop.sock_accept(self._sock)
                except OSError as exc:  # EMFILE and the like: wait, don't spin
                    slots.release()
                    log.warning("metrics: accept failed: %s", exc)
                    await asyncio.sleep(0.1)
                    continue
                task = loop.create_task(self._handle(conn, slots))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _handle(self, conn: socket.socket, slots: asyncio.Semaphore) -> None:
        loop = asyncio.get_running_loop()
        self.connections += 1
        try:
            conn.setblocking(False)
            try:
                head = await asyncio.wait_for(self._read_head(conn), self.limits.request_timeout_s)
                request = parse_head(head)
                page = await self._page() if request.path == "/metrics" else self.renderer.page
                out = respond(request, page)
            except BadRequest as exc:
                out = _error(exc.status)
            except TimeoutError:
                return  # slowloris, or a client that connected and said nothing
            await asyncio.wait_for(loop.sock_sendall(conn, out), self.limits.write_timeout_s)
            conn.shutdown(socket.SHUT_WR)
            # Read to the client's close: closing with its bytes unread (a stray CRLF, a body)
            # would reset the connection and lose the end of the page still in our buffer.
            await asyncio.wait_for(_drain(loop, conn), LINGER_S)
        except (OSError, TimeoutError):
            pass  # the client went away or stopped reading: nothing to tell it
        finally:
            conn.close()
            self.connections -= 1
            slots.release()

    async def _page(self) -> Page:
        """The page if fresh, else the next one (one render for every scrape waiting)."""
        renderer = self.renderer
        if renderer.fresh():
            return renderer.page
        loop = asyncio.get_running_loop()
        pending = self._next_page
        if pending is None or pending.done() or self._next_page_for != renderer.published:
            pending = self._next_page = loop.create_future()
            self._next_page_for = renderer.published

            def done(page: Page, fut: asyncio.Future[Page] = pending) -> None:
                with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                    loop.call_soon_threadsafe(_resolve, fut, page)

            renderer.request(done)
        try:  # shielded: one scrape's timeout must not cancel the others' page
            return await asyncio.wait_for(asyncio.shield(pending), RENDER_WAIT_S)
        except TimeoutError:
            return renderer.page

    async def _read_head(self, conn: socket.socket) -> bytes:
        loop = asyncio.get_running_loop()
        buf = b""
        while b"\r\n\r\n" not in buf:
            if len(buf) > MAX_HEAD_BYTES:
                raise BadRequest("431 Request Header Fields Too Large")
            chunk = await loop.sock_recv(conn, 4096)
            if not chunk:
                raise OSError("closed before the request head was complete")
            buf += chunk
        return buf[: buf.index(b"\r\n\r\n")]


async def _drain(loop: asyncio.AbstractEventLoop, conn: socket.socket) -> None:
    while await loop.sock_recv(conn, 4096):
        pass


def _resolve(fut: asyncio.Future[Page], page: Page) -> None:
    if not fut.done():
        fut.set_result(page)


def _listen(host: str, port: int, backlog: int) -> socket.socket:
    """A listening socket on the configured address only (IPv4 or IPv6 literal or name)."""
    family, kind, proto, _, addr = socket.getaddrinfo(
        host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
    )[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(backlog)
        sock.setblocking(False)
    except OSError:
        sock.close()
        raise
    return sock


def start_server(
    registry: CollectorRegistry,
    host: str,
    port: int,
    max_age_s: float = MAX_AGE_S,
    limits: Limits | None = None,
) -> ExpositionServer:
    """Render once, then serve; the caller pokes `server.renderer` when a snapshot is out."""
    server = ExpositionServer(Renderer(registry, max_age_s), host, port, limits or Limits())
    server.start()
    return server
