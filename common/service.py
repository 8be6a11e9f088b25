"""The runtime every service shares: session, liveliness token, status queryable, signals, clean stop.

A service's `main.py` loads its config and calls `run_service(name, cfg, setup)`. `setup(ctx)` declares its
subscriptions and loops through `ctx`; it may raise `StartupError` for a missing camera, model or device,
which stops the process with one line and exit code 1. SIGTERM or SIGINT closes everything within a second.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from common.bus import Bus, BusConfig, Counters, Publisher, open_session
from common.config import describe
from common.keys import Stream
from common.messages import ServiceState, ServiceStatus, encode, new_header

LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
WATCHDOG_PERIOD_S = 0.5


class StartupError(RuntimeError):
    """The service cannot start (no camera, no model, bad device): one line for the user, exit code 1."""


def setup_logging(level: str | int | None = None) -> None:
    level = level or os.environ.get("OMNIRACE_LOG_LEVEL", "INFO")
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=sys.stderr, force=True)


class ServiceContext:
    """What a service's setup gets: the bus, a stop event, loops that end with the service, its status."""

    def __init__(self, name: str, cfg: Any, bus: Bus, stop: threading.Event, log: logging.Logger):
        self.name = name
        self.cfg = cfg
        self.bus = bus
        self.stop = stop
        self.log = log
        self.counters: Counters = bus.counters
        self.state = ServiceState.STARTING
        self.details: dict[str, Any] = {}
        self._detail_fns: list[Callable[[], dict[str, Any]]] = []
        self._on_stop: list[Callable[[], None]] = []
        self._threads: list[threading.Thread] = []
        self.fatal = ""  # why the service stopped by itself, if it did
        self._seq = 0
        self._status_seq = 0
        self._seq_lock = threading.Lock()

    # --- wiring
    def publisher(self, stream: Stream) -> Publisher:
        return self.bus.publisher(stream)

    def subscribe(self, stream: Stream, handler: Callable[[Any], None]) -> None:
        self.bus.subscribe(stream, handler)

    def watch_alive(self, services: Iterable[str], on_change: Callable[[str, bool], None]) -> None:
        """`on_change(service, alive)` whenever one of `services` appears or goes (see `Bus.watch_alive`)."""
        self.bus.watch_alive(services, on_change)

    def next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def _next_status_seq(self) -> int:
        # status replies have their own numbering so that a data stream's seq has no gaps
        with self._seq_lock:
            self._status_seq += 1
            return self._status_seq

    def status_details(self, fn: Callable[[], dict[str, Any]]) -> None:
        """Add a function whose dict goes into `ServiceStatus.details` on every status query."""
        self._detail_fns.append(fn)

    def on_stop(self, fn: Callable[[], None]) -> None:
        """Run `fn` when the service stops (close a camera, a model, a serial port), newest first."""
        self._on_stop.append(fn)

    def thread(self, fn: Callable[[], None], name: str) -> threading.Thread:
        """Run `fn` on a daemon thread; an exception in it is logged, counted and stops the service."""

        def body() -> None:
            try:
                fn()
            except Exception as e:
                if not self.stop.is_set():
                    self.counters.error(self.log, name, e)
                    self.fatal = f"{name}: {e}"
                    self.stop.set()

        t = threading.Thread(target=body, name=name, daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def every(self, period_s: float, fn: Callable[[], None], name: str) -> threading.Thread:
        """Call `fn` at a steady rate (deadline-based, no drift) until the service stops.

        An exception in one call is counted and logged, and the loop goes on: a steady stream matters more.
        """

        def loop() -> None:
            next_t = time.monotonic()
            while not self.stop.is_set():
                try:
                    fn()
                except Exception as e:
                    if self.stop.is_set():
                        return
                    self.counters.error(self.log, name, e)
                next_t += period_s
                delay = next_t - time.monotonic()
                if delay < -period_s:  # fell far behind (suspended?): do not burst to catch up
                    next_t = time.monotonic()
                    delay = 0.0
                if self.stop.wait(max(0.0, delay)):
                    return

        return self.thread(loop, name)

    def check_workers(self) -> None:
        """Degrade the service, saying why, if a subscription worker has ended while the service runs.

        The workers are built not to end; one that does anyway means an input nobody hears any more, which the
        status must show instead of `running`.
        """
        dead = self.bus.dead_workers()
        if not dead or self.state is not ServiceState.RUNNING:
            return
        self.state = ServiceState.DEGRADED
        reason = f"subscription worker stopped: {', '.join(dead)}"
        self.details["dead_workers"] = dead
        self.details["degraded"] = reason
        self.counters.note(reason)
        self.log.error("%s; the service no longer hears that input", reason)

    # --- status
    def status(self, started: float) -> ServiceStatus:
        details = dict(self.details)
        for fn in self._detail_fns:
            try:
                details.update(fn())
            except Exception as e:
                details["details_error"] = str(e)
        c = self.counters
        return ServiceStatus(
            header=new_header(self.name, self._next_status_seq()),
            service=self.name,
            vehicle=self.bus.keys.vehicle,
            state=self.state,
            pid=os.getpid(),
            uptime=time.time() - started,
            received=c.received,
            published=c.published,
            rejected=c.rejected,
            errors=c.errors,
            last_error=c.last_error,
            details=details,
        )

    def _run_stop_hooks(self) -> None:
        for fn in reversed(self._on_stop):
            try:
                fn()
            except Exception as e:
                self.log.warning("while stopping: %s", e)


def run_service(name: str, cfg: Any, bus_cfg: BusConfig, setup: Callable[[ServiceContext], None],
                node: str | None = None) -> int:
    """Run one service until SIGTERM/SIGINT or a fatal error; returns the process exit code.

    `node` is the slot in the embedded mesh (default: the service name).
    """
    setup_logging()
    log = logging.getLogger(f"omnirace.{name}")
    log.info("config: %s", describe(cfg))
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    started = time.time()
    code = 0
    try:
        with open_session(bus_cfg, node or name) as session:
            bus = Bus(session, bus_cfg, logger=log)
            ctx = ServiceContext(name, cfg, bus, stop, log)

            def on_query(query: zenoh.Query) -> None:
                try:
                    query.reply(bus.keys.status(name), encode(ctx.status(started)))
                except Exception as e:  # a query racing the close must not print a traceback
                    log.debug("status reply failed: %s", e)

            queryable = session.declare_queryable(bus.keys.status(name), on_query)
            try:
                setup(ctx)
            except StartupError as e:
                log.error("%s", e)
                sys.stderr.write(f"{name}: {e}\n")
                ctx._run_stop_hooks()
                return 1
            token = session.liveliness().declare_token(bus.keys.alive(name))
            ctx.state = ServiceState.RUNNING
            ctx.every(WATCHDOG_PERIOD_S, ctx.check_workers, "watchdog")
            log.info("running on %s", bus.keys.prefix)
            stop.wait()
            ctx.state = ServiceState.STOPPING
            bus.closing = True
            log.info("stopping")
            token.undeclare()
            queryable.undeclare()
            ctx._run_stop_hooks()
            if ctx.fatal:
                log.error("stopped by an error: %s", ctx.fatal)
                code = 1
        # the session is closed: workers blocked in recv() return at once
        bus.join(0.5)
        for t in ctx._threads:
            t.join(0.2)
    except KeyboardInterrupt:
        pass
    log.info("stopped")
    return code
