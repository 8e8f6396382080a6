"""The daemon process: logging, backend, metrics endpoint, signals, systemd notify.

SIGTERM/SIGINT stop the loop (within one sleep), apply on_exit and end the xentop child;
SIGHUP reloads the config file (an invalid one is logged and the running one kept).
Signal handlers only set flags; all work happens in the loop's thread.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading

from viresad import __version__, backends
from viresad.backends.base import Backend
from viresad.clock import Clock
from viresad.config import Config, ConfigError, load
from viresad.loop import ControlLoop
from viresad.metrics import Metrics, Snapshot, serve
from viresad.sdnotify import Notifier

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


def run_daemon(config: Config, config_path: str) -> int:
    setup_logging(config.log_level)
    notifier = Notifier()
    wake = threading.Event()  # ends loop.run(): for a stop or a reload
    terminate = threading.Event()  # a stop always wins over a pending reload
    reload_requested = threading.Event()

    def on_stop(signum: int, _frame: object) -> None:
        log.info("received %s: stopping", signal.Signals(signum).name)
        terminate.set()
        wake.set()

    def on_hup(_signum: int, _frame: object) -> None:
        reload_requested.set()
        wake.set()

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGHUP, on_hup)

    metrics = Metrics()
    backend, clock = make_backend(config)
    for collector in backend.collectors():
        metrics.add_collector(collector)
    server = None
    address = config.metrics.address
    try:
        if address is not None:
            server = serve(metrics, *address)
            log.info("metrics on http://%s:%d/metrics", address[0], server[0].server_port)
        loop = ControlLoop(config, backend, clock, metrics)
        loop.start()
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
        notifier.stopping()
        loop.on_exit()
    finally:
        backend.close()
        if server is not None:
            server[0].shutdown()
            server[0].server_close()
    log.info("stopped")
    return 0


def _reload(loop: ControlLoop, config_path: str, metrics: Metrics) -> None:
    try:
        new = load(config_path)
    except ConfigError as exc:
        metrics.config_reloads.labels("invalid").inc()
        for problem in exc.problems:
            log.error("reload rejected, keeping the running config: %s", problem)
        return
    loop.apply_config(new)
    setup_logging(loop.config.log_level)
    metrics.config_reloads.labels("ok").inc()
    log.info("configuration reloaded from %s", config_path)
