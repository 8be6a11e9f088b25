"""An in-memory transport with the Zenoh bus's interface, and a mesh that runs services' `setup` in one process.

Payloads travel encoded, through the same `Receiver` as on Zenoh (decode, times, sender, counting), so a test of
a service's shell on this transport exercises the real validation; what it does not exercise is Zenoh itself
(sessions, QoS on the wire, authentication), which the process tests keep.

Latest-only streams keep one sample per subscription (a slow handler sees the newest, never a queue); reliable
streams are delivered in order, and a publisher waits while a subscriber's queue is full, as with Zenoh's BLOCK.
Liveliness events reach a watcher on a thread of its own, as Zenoh's callbacks do, never on the declaring thread.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from common.bus import BusConfig, Counters, Subscription, Transport
from common.keys import STREAMS, Stream
from common.messages import Message, ServiceStatus, decode, encode
from common.service import RuntimeContext

log = logging.getLogger("omnirace.memory")

FIFO_DEPTH = 64  # what a reliable subscription holds before its publisher waits (Zenoh's FifoChannel(64))


def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete `key` is in the key expression `expr` (`*`: one chunk, `**`: any number of chunks)."""

    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


class Closed(Exception):
    """The channel was closed: its worker ends."""


class Channel:
    """What a subscription's worker takes samples from: the newest one only, or a bounded FIFO."""

    def __init__(self, latest_only: bool, depth: int = FIFO_DEPTH):
        self.latest_only = latest_only
        self.depth = depth
        self._items: collections.deque[Any] = collections.deque()
        self._cond = threading.Condition()
        self._closed = False

    def push(self, item: Any) -> None:
        with self._cond:
            if self.latest_only:
                self._items.clear()
            else:
                while len(self._items) >= self.depth and not self._closed:
                    self._cond.wait()
            if self._closed:
                return
            self._items.append(item)
            self._cond.notify_all()

    def recv(self) -> Any:
        with self._cond:
            while not self._items:
                if self._closed:
                    raise Closed
                self._cond.wait()
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._items.clear()
            self._cond.notify_all()


class Hub:
    """The shared medium of one in-memory mesh: subscriptions by key expression, liveliness tokens, status."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._matched = threading.Condition(self._lock)
        self._subs: list[tuple[str, Channel]] = []
        self._tokens: collections.Counter[str] = collections.Counter()
        self._watchers: list[tuple[str, Channel]] = []
        self._queryables: dict[str, Callable[[], bytes]] = {}

    def subscribe(self, expr: str, channel: Channel) -> None:
        with self._lock:
            self._subs.append((expr, channel))
            self._matched.notify_all()

    def unsubscribe(self, channel: Channel) -> None:
        with self._lock:
            self._subs = [(e, c) for e, c in self._subs if c is not channel]
            self._watchers = [(e, c) for e, c in self._watchers if c is not channel]
        channel.close()

    def put(self, key: str, data: bytes) -> None:
        with self._lock:
            targets = [c for e, c in self._subs if key_matches(e, key)]
        for c in targets:  # outside the lock: a full FIFO makes this publisher wait, not the whole mesh
            c.push((key, data))

    def matching(self, key: str) -> bool:
        with self._lock:
            return any(key_matches(e, key) for e, _ in self._subs)

    def wait_matched(self, key: str, timeout: float) -> bool:
        with self._matched:
            return self._matched.wait_for(lambda: any(key_matches(e, key) for e, _ in self._subs), timeout)

    def declare_token(self, key: str) -> Token:
        with self._lock:
            self._tokens[key] += 1
            first = self._tokens[key] == 1
            watchers = [c for e, c in self._watchers if key_matches(e, key)] if first else []
        for c in watchers:
            c.push((key, True))
        return Token(self, key)

    def undeclare_token(self, key: str) -> None:
        with self._lock:
            if self._tokens[key] <= 0:
                return
            self._tokens[key] -= 1
            last = self._tokens[key] == 0
            if last:
                del self._tokens[key]
            watchers = [c for e, c in self._watchers if key_matches(e, key)] if last else []
        for c in watchers:
            c.push((key, False))

    def watch(self, expr: str, channel: Channel) -> None:
        """Liveliness events of `expr` into `channel`, starting with the tokens alive now (Zenoh's history)."""
        with self._lock:
            self._watchers.append((expr, channel))
            alive = [k for k in self._tokens if key_matches(expr, k)]
        for k in alive:
            channel.push((k, True))

    def declare_queryable(self, key: str, reply: Callable[[], bytes]) -> None:
        with self._lock:
            self._queryables[key] = reply

    def undeclare_queryable(self, key: str) -> None:
        with self._lock:
            self._queryables.pop(key, None)

    def query(self, key: str) -> bytes | None:
        with self._lock:
            reply = self._queryables.get(key)
        return reply() if reply is not None else None

    def query_all(self, expr: str) -> list[tuple[str, bytes]]:
        """(key, reply) of every queryable in the key expression `expr`."""
        with self._lock:
            replies = [(k, fn) for k, fn in self._queryables.items() if key_matches(expr, k)]
        return [(k, fn()) for k, fn in replies]  # outside the lock: a reply may query in turn


class Token:
    """A liveliness token: the service it names is alive until `undeclare()`."""

    def __init__(self, hub: Hub, key: str):
        self._hub = hub
        self.key = key
        self._declared = True

    def undeclare(self) -> None:
        if self._declared:
            self._declared = False
            self._hub.undeclare_token(self.key)


class MemoryPublisher:
    """A typed publisher of one stream; the payload goes out encoded, as on Zenoh."""

    def __init__(self, hub: Hub, key: str, msg_type: type[Message], counters: Counters | None):
        self.key = key
        self.msg_type = msg_type
        self._hub = hub
        self._counters = counters

    @property
    def matching(self) -> bool:
        return self._hub.matching(self.key)

    def wait_matched(self, timeout: float) -> bool:
        return self._hub.wait_matched(self.key, timeout)

    def put(self, msg: Message) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        self._hub.put(self.key, encode(msg))
        if self._counters is not None:
            self._counters.add(published=1)


class MemoryBus(Transport):
    """One process's view of an in-memory mesh, with the interface of the Zenoh `Bus`."""

    def __init__(self, hub: Hub, cfg: BusConfig, counters: Counters | None = None,
                 logger: logging.Logger | None = None):
        super().__init__(cfg, counters, logger)
        self.hub = hub
        self._channels: list[Channel] = []
        self._watch_threads: list[threading.Thread] = []

    def publisher(self, stream: Stream, sender: str = "") -> MemoryPublisher:
        spec = STREAMS[stream]
        return MemoryPublisher(self.hub, self.keys.publication(stream, sender), spec.payload, self.counters)

    def subscribe(self, stream: Stream, handler: Callable[[Any], None], *,
                  name: str | None = None) -> Subscription:
        channel = Channel(latest_only=STREAMS[stream].qos.latest_only)
        self._channels.append(channel)
        self.hub.subscribe(self.keys.stream(stream), channel)
        receive = self.receiver(stream, handler)
        where = f"receive on {receive.key}"

        def loop() -> None:
            while True:
                try:
                    key, data = channel.recv()
                except Closed:
                    return  # the bus closed: the service is stopping
                except Exception as e:  # as on Zenoh: count it and keep the stream
                    self.counters.error(self.log, where, e)
                    continue
                receive(data, key)

        worker = name or f"sub-{stream.value}"

        def undeclare() -> None:
            with contextlib.suppress(ValueError):
                self._channels.remove(channel)
            self.hub.unsubscribe(channel)  # closes the channel: the worker returns

        handle = Subscription(self, worker, undeclare)
        handle.thread = self._spawn(worker, loop)
        return handle

    def _replies(self, key_expr: str, timeout: float) -> Iterator[tuple[str, bytes]]:
        # every queryable of this mesh is in this process and answers at once
        yield from self.hub.query_all(key_expr)

    def watch_alive(self, services: Iterable[str], on_change: Callable[[str, bool], None]) -> None:
        wanted = {str(s) for s in services}
        channel = Channel(latest_only=False, depth=1 << 16)
        self._channels.append(channel)

        def loop() -> None:
            while True:
                try:
                    key, alive = channel.recv()
                except Closed:
                    return
                self._report_alive(wanted, on_change, key, alive)

        t = threading.Thread(target=loop, name="liveliness", daemon=True)
        t.start()
        self._watch_threads.append(t)  # not a subscription worker: its end never degrades the service
        self.hub.watch(self.keys.all_alive, channel)

    def put(self, stream: Stream, payload: Message | bytes, sender: str = "") -> None:
        """Put a message, or raw bytes as a hostile sender would, on `stream`'s key (of `sender`)."""
        data = payload if isinstance(payload, bytes) else encode(payload)
        self.hub.put(self.keys.publication(stream, sender), data)

    def close(self) -> None:
        """What closing a Zenoh session does to its subscriptions: every worker returns."""
        for c in self._channels:
            self.hub.unsubscribe(c)

    def join(self, timeout: float) -> None:
        super().join(timeout)
        for t in self._watch_threads:
            t.join(0.2)


class Spy:
    """Every message of one stream a test receives, with its arrival time (monotonic)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.received: list[tuple[float, Any]] = []

    def __call__(self, msg: Any) -> None:
        with self._cond:
            self.received.append((time.monotonic(), msg))
            self._cond.notify_all()

    @property
    def messages(self) -> list[Any]:
        with self._cond:
            return [m for _, m in self.received]

    def since(self, t0: float) -> list[tuple[float, Any]]:
        with self._cond:
            return [(t, m) for t, m in self.received if t >= t0]

    def wait(self, pred: Callable[[Any], bool], timeout: float, after: float = float("-inf")) -> Any:
        """The first message received since `after` (monotonic) for which `pred` holds, or None at the deadline."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self._cond:
            while True:
                for t, m in self.received[seen:]:
                    if t >= after and pred(m):
                        return m
                seen = len(self.received)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def wait_count(self, n: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.received) >= n, timeout)


class _Running:
    def __init__(self, ctx: RuntimeContext, bus: MemoryBus, token: Token, supervisor: threading.Thread):
        self.ctx = ctx
        self.bus = bus
        self.token = token
        self.supervisor = supervisor
        self.code: int | None = None


class MemoryMesh:
    """Services' `setup` functions running in this process on one in-memory mesh, with the runtime of a real
    service around each (status, liveliness token, watchdog, stop hooks), and a bus for the test itself."""

    def __init__(self, vehicle: str = "test", max_clock_skew: float = 0.25):
        self.cfg = BusConfig(vehicle=vehicle, max_clock_skew=max_clock_skew)
        self.keys = self.cfg.keys
        self.hub = Hub()
        self._services: dict[str, _Running] = {}
        self._tool = MemoryBus(self.hub, self.cfg, logger=logging.getLogger("omnirace.test"))

    def __enter__(self) -> MemoryMesh:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def bus(self) -> MemoryBus:
        """The test's own bus: publishers and subscriptions of a tool on this mesh."""
        return self._tool

    def start(self, name: str, cfg: Any, setup: Callable[[Any], None]) -> RuntimeContext:
        """Run `setup` as the service `name` would at start; its liveliness token is declared once it returns.
        A `StartupError` from `setup` is raised here, after the service's stop hooks ran."""
        if name in self._services:
            raise RuntimeError(f"{name} is running already")
        logger = logging.getLogger(f"omnirace.{name}")
        bus = MemoryBus(self.hub, self.cfg, logger=logger)
        ctx = RuntimeContext(name, cfg, bus, threading.Event(), logger)
        started = time.time()
        status_key = self.keys.status(name)
        self.hub.declare_queryable(status_key, lambda: encode(ctx.status(started)))
        try:
            ctx.run_setup(setup)
        except BaseException:
            self.hub.undeclare_queryable(status_key)
            ctx.stop.set()
            ctx.run_stop_hooks()
            bus.closing = True
            bus.close()
            raise
        token = self.hub.declare_token(self.keys.alive(name))
        ctx.running()
        running = _Running(ctx, bus, token, threading.Thread())

        def supervise() -> None:
            # like a process: the service ends when its stop event is set, by the test or by a fatal error
            ctx.stop.wait()
            ctx.stopping()
            token.undeclare()
            self.hub.undeclare_queryable(status_key)
            running.code = ctx.finish()
            bus.close()
            ctx.join()

        running.supervisor = threading.Thread(target=supervise, name=f"runtime-{name}", daemon=True)
        running.supervisor.start()
        self._services[name] = running
        return ctx

    def stop(self, name: str, timeout: float = 5.0) -> int | None:
        """Stop `name` as SIGTERM would: its liveliness token goes, its stop hooks run; returns its exit code."""
        running = self._services.pop(name)
        running.ctx.stop.set()
        running.supervisor.join(timeout)
        return running.code

    def status(self, name: str) -> ServiceStatus:
        """What `omnirace status` would get from `name` (encoded and decoded, as over the wire)."""
        data = self.hub.query(self.keys.status(name))
        if data is None:
            raise LookupError(f"no status from {name}: it is not running")
        return decode(data, ServiceStatus)

    def alive(self, name: str) -> Token:
        """Declare `name`'s liveliness token from the test, as if that service ran."""
        return self.hub.declare_token(self.keys.alive(name))

    def put(self, stream: Stream, payload: Message | bytes, sender: str = "") -> None:
        self._tool.put(stream, payload, sender)

    def spy(self, stream: Stream) -> Spy:
        """Every message of `stream` from now on, decoded and checked like a service's input."""
        spy = Spy()
        self._tool.subscribe(stream, spy, name=f"spy-{stream.value}")
        return spy

    def services(self) -> Iterator[str]:
        return iter(list(self._services))

    def close(self) -> None:
        for name in reversed(list(self._services)):
            self.stop(name)
        self._tool.closing = True
        self._tool.close()
        self._tool.join(1.0)
