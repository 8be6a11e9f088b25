"""The runtime every service shares: session, liveliness token, status queryable, signals, clean stop.

A service's `main.py` loads its config and calls `run_service(name, cfg, bus_cfg, setup)`. `setup(ctx)` gets a
`ServiceContext`: it declares its subscriptions, publishers and loops through it; it may raise `StartupError`
for a missing camera, model or device, which stops the process with one line and exit code 1. SIGTERM or SIGINT
closes everything within a second.

The context is the seam between a service's shell and its transport: `run_service` builds it on the Zenoh bus,
`common.memory.MemoryMesh` on an in-memory one, so a shell's logic is tested without processes.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from typing import Any, Protocol

import zenoh

from common.bus import Bus, BusConfig, Counters, Subscription, Transport, open_session
from common.config import describe
from common.keys import Keys, Stream
from common.messages import Message, ServiceState, ServiceStatus, encode, new_header
from common.pacing import Steady

LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
WATCHDOG_PERIOD_S = 0.5


class StartupError(RuntimeError):
    """The service cannot start (no camera, no model, bad device): one line for the user, exit code 1."""


def setup_logging(level: str | int | None = None) -> None:
    level = level or os.environ.get("OMNIRACE_LOG_LEVEL", "INFO")
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=sys.stderr, force=True)


class Outlet(Protocol):
    """A typed publisher of one stream, on whatever transport."""

    key: str

    @property
    def matching(self) -> bool: ...

    def wait_matched(self, timeout: float) -> bool: ...

    def put(self, msg: Message) -> None: ...


class SteadyOutlet(Protocol):
    """A stream that never falls silent (see `RuntimeContext.steady`)."""

    @property
    def held_back(self) -> int: ...

    def changed(self) -> None: ...


class ServiceContext(Protocol):
    """What a service's setup sees of the runtime, whichever transport is under it."""

    name: str
    cfg: Any
    log: logging.Logger
    stop: threading.Event
    counters: Counters
    keys: Keys

    def publisher(self, stream: Stream, sender: str = "") -> Outlet: ...

    def subscribe(self, stream: Stream, handler: Callable[[Any], None]) -> Subscription: ...

    def watch_alive(self, services: Iterable[str], on_change: Callable[[str, bool], None]) -> None: ...

    def query_status(self, service: str, timeout: float) -> ServiceStatus | None: ...

    def query_statuses(self, timeout: float) -> list[ServiceStatus]: ...

    def steady(self, stream: Stream, sender: str, period_s: float, max_hz: float, burst: int,
               make_message: Callable[[], Message], lock: AbstractContextManager[Any] | None = None,
               name: str | None = None) -> SteadyOutlet: ...

    def thread(self, fn: Callable[[], None], name: str) -> threading.Thread: ...

    def every(self, period_s: float, fn: Callable[[], None], name: str) -> threading.Thread: ...

    def on_stop(self, fn: Callable[[], None]) -> None: ...

    def status_details(self, fn: Callable[[], dict[str, Any]]) -> None: ...

    def next_seq(self) -> int: ...


class SteadyPublisher:
    """One stream published at least every `period_s`, at once when its content changes, and never more than
    `max_hz` a second on average (bursts of `burst`): the schedule is `common.pacing.Steady`.

    Every publication is a fresh `make_message()` (a new header: receivers refuse a repeated seq), made under
    `lock`, which the service holds while it changes what that message says. The period counts every
    publication, whatever sent it: a stream that changes often has nothing to repeat. A change the rate cap
    holds back goes out from this publisher's own thread as soon as it has a token.
    """

    def __init__(self, ctx: RuntimeContext, outlet: Outlet, schedule: Steady, make_message: Callable[[], Message],
                 lock: AbstractContextManager[Any], name: str):
        self._ctx = ctx
        self._outlet = outlet
        self._schedule = schedule
        self._make = make_message
        self.lock = lock
        self.name = name
        self._wake = threading.Event()
        ctx.on_stop(self._wake.set)
        ctx.thread(self._run, name)

    @property
    def held_back(self) -> int:
        """Changes that had to wait for the rate cap, in all."""
        return self._schedule.held_back

    def changed(self) -> None:
        """What the message says changed: publish now, or as soon as the rate cap allows (from the thread)."""
        with self.lock:
            was_pending = self._schedule.pending
            if self._schedule.change(time.monotonic()):
                self._publish()
            elif not was_pending:
                self._wake.set()  # the thread's next wake-up is now the token's time, not the period's end

    def _publish(self) -> None:
        self._outlet.put(self._make())
        self._schedule.sent(time.monotonic())  # the gap is measured from the publication itself

    def _run(self) -> None:
        while not self._ctx.stop.is_set():
            self._wake.clear()
            with self.lock:
                now = time.monotonic()
                if self._schedule.poll(now):
                    try:
                        self._publish()
                    except Exception as e:  # a steady stream matters more than one failed put
                        self._ctx.counters.error(self._ctx.log, self.name, e)
                due = self._schedule.due(now)
            self._wake.wait(max(0.0, due - time.monotonic()))


class RuntimeContext:
    """The runtime's `ServiceContext`: the transport, a stop event, loops that end with the service, its status."""

    def __init__(self, name: str, cfg: Any, bus: Transport, stop: threading.Event, log: logging.Logger):
        self.name = name
        self.cfg = cfg
        self.bus = bus
        self.keys = bus.keys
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
    def publisher(self, stream: Stream, sender: str = "") -> Outlet:
        """`sender`: who publishes, for a stream with one key per sender (Command: its source)."""
        return self.bus.publisher(stream, sender)

    def subscribe(self, stream: Stream, handler: Callable[[Any], None]) -> Subscription:
        """`handler(msg)` for each message of `stream` on a worker thread, until the service stops or the returned
        subscription is closed."""
        return self.bus.subscribe(stream, handler)

    def watch_alive(self, services: Iterable[str], on_change: Callable[[str, bool], None]) -> None:
        """`on_change(service, alive)` whenever one of `services` appears or goes (see `Transport.watch_alive`)."""
        self.bus.watch_alive(services, on_change)

    def query_status(self, service: str, timeout: float) -> ServiceStatus | None:
        """Another service's status, as `omnirace status` gets it; None when it gives none within `timeout`."""
        return self.bus.query_status(service, timeout)

    def query_statuses(self, timeout: float) -> list[ServiceStatus]:
        """The status of every running service (this one included) that answers within `timeout` seconds."""
        return self.bus.query_statuses(timeout)

    def steady(self, stream: Stream, sender: str, period_s: float, max_hz: float, burst: int,
               make_message: Callable[[], Message], lock: AbstractContextManager[Any] | None = None,
               name: str | None = None) -> SteadyPublisher:
        """A publisher of `stream` that never falls silent (see `SteadyPublisher`); call `.changed()` when what
        `make_message` would say changed. `lock` guards what `make_message` reads: pass the one the service
        holds while it changes that state (reentrant, so `.changed()` may be called with it held)."""
        return SteadyPublisher(self, self.publisher(stream, sender), Steady(period_s, max_hz, burst), make_message,
                               lock or threading.RLock(), name or str(Stream(stream).value))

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

    # --- lifecycle, the same on every transport
    def run_setup(self, setup: Callable[[ServiceContext], None]) -> None:
        """The service's own start: its subscriptions, publishers and loops (a `StartupError` passes through)."""
        setup(self)

    def running(self) -> None:
        """Setup is done and the liveliness token declared: the status says so, and the watchdog starts."""
        self.state = ServiceState.RUNNING
        self.every(WATCHDOG_PERIOD_S, self.check_workers, "watchdog")
        self.log.info("running on %s", self.keys.prefix)

    def stopping(self) -> None:
        """The stop event is set: from now on a subscription worker that ends is the transport closing."""
        self.state = ServiceState.STOPPING
        self.bus.closing = True
        self.log.info("stopping")

    def finish(self) -> int:
        """Run the stop hooks; the exit code: 1 if the service stopped by an error, else 0."""
        self.run_stop_hooks()
        if self.fatal:
            self.log.error("stopped by an error: %s", self.fatal)
            return 1
        return 0

    def join(self) -> None:
        """Once the transport is closed: its workers return at once, the service's loops at the stop event."""
        self.bus.join(0.5)
        for t in self._threads:
            t.join(0.2)

    def run_stop_hooks(self) -> None:
        for fn in reversed(self._on_stop):
            try:
                fn()
            except Exception as e:
                self.log.warning("while stopping: %s", e)


def run_service(name: str, cfg: Any, bus_cfg: BusConfig, setup: Callable[[ServiceContext], None],
                node: str | None = None) -> int:
    """Run one service on the Zenoh bus until SIGTERM/SIGINT or a fatal error; returns the process exit code.

    `bus_cfg`: how to reach the mesh (usually `cfg.bus`); `node`: the slot in the embedded mesh (default: the
    service name).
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
            ctx = RuntimeContext(name, cfg, bus, stop, log)

            def on_query(query: zenoh.Query) -> None:
                try:
                    query.reply(bus.keys.status(name), encode(ctx.status(started)))
                except Exception as e:  # a query racing the close must not print a traceback
                    log.debug("status reply failed: %s", e)

            queryable = session.declare_queryable(bus.keys.status(name), on_query)
            try:
                ctx.run_setup(setup)
            except StartupError as e:
                log.error("%s", e)  # the log is on stderr: said once
                ctx.run_stop_hooks()
                return 1
            token = session.liveliness().declare_token(bus.keys.alive(name))
            ctx.running()
            stop.wait()
            ctx.stopping()
            token.undeclare()
            queryable.undeclare()
            code = ctx.finish()
        # the session is closed: workers blocked in recv() return at once
        ctx.join()
    except KeyboardInterrupt:
        pass
    except zenoh.ZError as e:
        # a port of the mesh taken, or an endpoint that cannot be listened on: one line, not Zenoh's traceback
        log.error("cannot join the bus: %s", str(e).split(" at /")[0])
        return 1
    log.info("stopped")
    return code
