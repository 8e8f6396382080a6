"""The daemon process: logging, backend, metrics endpoint, signals, systemd notify.

The control loop (and reloads) run on their own thread; the main thread waits for a stop.
SIGTERM/SIGINT stop within STOP_BUDGET_S whatever the tools do: on_exit writes in parallel
until its deadline (what is left stays in the state file), the xentop child is ended.
SIGHUP reloads the config file (an invalid one is logged and the running one kept).
Signal handlers only set flags.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

from viresad import __version__, backends
from viresad.backends.base import Backend
from viresad.clock import Clock
from viresad.config import Config, ConfigError, load
from viresad.loop import ControlLoop
from viresad.metrics import Metrics, Snapshot, serve
from viresad.sdnotify import Notifier
from viresad.state import StateLocked, for_daemon

log = logging.getLogger("viresad")

_PRIORITY = {"DEBUG": 7, "INFO": 6, "WARNING": 4, "ERROR": 3, "CRITICAL": 2}


class _JournalFormatter(logging.Formatter):
    """`<N>` syslog priority prefixes when stderr goes to journald, plain text otherwise."""

    def __init__(self, journald: bool) -> None:
        fmt = "%(message)s" if journald else "%(asctime)s %(levelname)s %(message)s"
        super().__init__(fmt)
        self._journald = journald

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return f"<{_PRIORITY.get(record.levelname, 6)}>{text}" if self._journald else text


def setup_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JournalFormatter(bool(os.environ.get("JOURNAL_STREAM"))))
    root = logging.getLogger("viresad")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


def make_backend(config: Config) -> tuple[Backend, Clock]:
    """The selected backend, made by its registered factory, and the clock it runs on."""
    return backends.get(config.backend).create(config)


# SIGTERM to exit within STOP_BUDGET_S whatever the tools do (the unit's TimeoutStopSec is
# above it): on_exit writes until EXIT_WRITES_S after the signal, then each remaining step
# (the backend's close, the metrics server's shutdown) is waited for at most its own bound.
STOP_BUDGET_S = 2.0
EXIT_WRITES_S = 1.2  # measured: the rest of the stop takes up to 0.7 s on a loaded host
# Without a state file, what on_exit leaves undone cannot be finished later (no next start
# nor `viresad restore` knows of it): it writes on, each call bounded by the tool's timeout,
# up to this long. systemd's unit always has a state directory, so the 2-s stop holds there.
EXIT_WRITES_NO_STATE_S = 30.0
JOIN_S = 0.25  # the control thread, normally asleep; a tool call in flight is not waited for
CLOSE_S = 0.25
SERVER_S = 0.6  # socketserver's shutdown waits for its poll interval (0.5 s)


def _bounded(action: Callable[[], object], limit_s: float, what: str) -> None:
    """Run `action` on a daemon thread and wait at most `limit_s` (a hanging tool holds
    the backend's lock: it is abandoned, and systemd's KillMode ends its process)."""

    def run() -> None:
        try:
            action()
        except Exception:
            log.exception("%s failed", what)

    thread = threading.Thread(target=run, name=f"viresad-{what}", daemon=True)
    thread.start()
    thread.join(limit_s)
    if thread.is_alive():
        log.warning("%s did not finish within %.2f s: abandoned", what, limit_s)


def run_daemon(config: Config, config_path: str) -> int:
    setup_logging(config.log_level)
    notifier = Notifier()
    wake = threading.Event()  # ends loop.run(): for a stop or a reload
    terminate = threading.Event()  # a stop always wins over a pending reload
    reload_requested = threading.Event()
    stopped_at: list[float] = []  # time.monotonic() of the first stop signal

    def on_stop(signum: int, _frame: object) -> None:
        if not stopped_at:
            stopped_at.append(time.monotonic())
            log.info("received %s: stopping", signal.Signals(signum).name)
        terminate.set()
        wake.set()

    def on_hup(_signum: int, _frame: object) -> None:
        reload_requested.set()
        wake.set()

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGHUP, on_hup)

    try:
        state = for_daemon(config.state_file, config.backend)
    except StateLocked as exc:
        log.error("%s: not starting", exc)
        return 1
    metrics = Metrics()
    backend, clock = make_backend(config)
    for collector in backend.collectors():
        metrics.add_collector(collector)
    server = None
    address = config.metrics.address
    failure: list[BaseException] = []
    shutdown: threading.Thread | None = None  # the metrics server's
    try:
        if address is not None:
            server = serve(metrics, *address)
            log.info("metrics on http://%s:%d/metrics", address[0], server[0].server_port)
        loop = ControlLoop(config, backend, clock, metrics, state=state)

        def control() -> None:
            """The loop and reloads, on their own thread: the main thread stays free to
            stop on time even while a tool call hangs."""
            try:
                _control(loop, config_path, metrics, notifier, wake, terminate, reload_requested)
            except BaseException as exc:  # re-raised by the main thread after on_exit
                failure.append(exc)
                terminate.set()

        worker = threading.Thread(target=control, name="viresad-control", daemon=True)
        worker.start()
        while not terminate.wait(0.5):  # a timed wait: signal handlers run meanwhile
            if not worker.is_alive():
                break
        start_s = stopped_at[0] if stopped_at else time.monotonic()
        notifier.stopping()
        if server is not None:  # its shutdown waits for a poll of up to 0.5 s: meanwhile
            shutdown = threading.Thread(target=server[0].shutdown, daemon=True)
            shutdown.start()
        worker.join(JOIN_S)
        try:
            writes_s = EXIT_WRITES_S if loop.keeps_state else EXIT_WRITES_NO_STATE_S
            loop.on_exit(deadline=start_s + writes_s)
        except Exception:  # the state keeps what was not done
            log.exception("on_exit failed")
    finally:
        _bounded(backend.close, CLOSE_S, "backend close")
        if server is not None:
            if shutdown is None:
                shutdown = threading.Thread(target=server[0].shutdown, daemon=True)
                shutdown.start()
            shutdown.join(SERVER_S)
            if not shutdown.is_alive():  # closing under a running serve_forever would raise
                server[0].server_close()
    if failure:
        raise failure[0]
    log.info("stopped")
    return 0


def _control(
    loop: ControlLoop,
    config_path: str,
    metrics: Metrics,
    notifier: Notifier,
    wake: threading.Event,
    terminate: threading.Event,
    reload_requested: threading.Event,
) -> None:
    loop.start()
    config = loop.config
    log.info(
        "viresad %s started: backend %s, %s every %gs, control every %gs%s",
        __version__,
        config.backend,
        config.controller.filter,
        config.sample_period,
        config.interval,
        " (dry run: no cap is written)" if config.dry_run else "",
    )
    notifier.ready(f"controlling with {config.backend}")

    def on_interval(snap: Snapshot) -> None:
        notifier.watchdog()
        notifier.status(f"interval {snap.interval}: {len(snap.domains)} domains")

    while not terminate.is_set():
        loop.run(wake, on_interval)
        wake.clear()
        if terminate.is_set():
            break
        if reload_requested.is_set():
            reload_requested.clear()
            notifier.reloading()
            _reload(loop, config_path, metrics)
            notifier.ready("reloaded")
        if terminate.is_set() or reload_requested.is_set():
            wake.set()  # a signal arrived while reloading: handle it next round


def _reload(loop: ControlLoop, config_path: str, metrics: Metrics) -> None:
    """Load the file again and apply it. A reload never ends the daemon: any failure of
    loading (a ConfigError, or any exception the validator raises on an input it did not
    foresee) is "invalid config, kept the running one", counted and logged."""
    try:
        new = load(config_path)
    except ConfigError as exc:
        metrics.config_reloads.labels("invalid").inc()
        for problem in exc.problems:
            log.error("reload rejected, keeping the running config: %s", problem)
        return
    except Exception as exc:  # a validator bug must not crash-loop the unit on this file
        metrics.config_reloads.labels("invalid").inc()
        log.exception(
            "reload rejected, keeping the running config: %s: cannot load: %r", config_path, exc
        )
        return
    loop.apply_config(new)
    setup_logging(loop.config.log_level)
    metrics.config_reloads.labels("ok").inc()
    log.info("configuration reloaded from %s", config_path)
