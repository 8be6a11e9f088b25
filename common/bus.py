"""The Zenoh side: session configuration, typed publishers and latest-only subscribers.

Embedded default (no router, no multicast): every process is a peer on loopback. Each known node listens on a
fixed port (`port_base` + its slot) and connects to all the others' ports, retrying quickly, so processes can
start in any order and a restarted one rejoins within a second. `--connect tcp/HOST:7447` makes the process a
client of a router instead; `--zenoh-config FILE` (json5) passes a full Zenoh configuration through.

Every session authenticates (Zenoh's user/password authentication) with the user's mesh secret: a process that
does not hold it gets no link to the mesh, so it can neither see the traffic nor command the vehicle. In peer mode
each node also accepts links only from holders of the secret (a dictionary file next to it); a router's dictionary
must hold `user` and the secret.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import random
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common import credentials
from common.config import ConfigError, env_name, from_namespace, option
from common.keys import STREAMS, Congestion, Keys, Priority, QoS, Service, Stream, check_vehicle, wrong_sender
from common.messages import Header, Message, MessageError, ServiceStatus, decode, encode

log = logging.getLogger("omnirace.bus")

# Slots of the embedded peer mesh: one fixed loopback port per service, then a few for short-lived tools (spy,
# record, replay, command, tests), which take the first free one so that two tools find each other too.
NODE_SLOTS = tuple(s.value for s in Service)
TOOL_SLOTS = 6
MESH_SIZE = len(NODE_SLOTS) + TOOL_SLOTS
DEFAULT_PORT_BASE = 7450
TOOL_CONNECT_TIMEOUT_S = 10.0  # how long a command-line tool waits for its router before it says so and stops
CONNECT_NOTICE_S = 1.0  # a wait longer than this is said, so that a tool never looks hung
ENCODING = "application/msgpack"

_ZENOH_PRIORITY = {
    Priority.REAL_TIME: zenoh.Priority.REAL_TIME,
    Priority.INTERACTIVE_HIGH: zenoh.Priority.INTERACTIVE_HIGH,
    Priority.DATA: zenoh.Priority.DATA,
}
_ZENOH_CONGESTION = {Congestion.DROP: zenoh.CongestionControl.DROP, Congestion.BLOCK: zenoh.CongestionControl.BLOCK}


@dataclass(frozen=True)
class BusConfig:
    vehicle: str = option("drone1", "vehicle id: the <vehicle> in omnirace/<vehicle>/... keys")
    connect: tuple[str, ...] = option((), "router endpoint(s), e.g. tcp/192.168.1.10:7447: run as a Zenoh client; "
                                          "empty = embedded peer mode on loopback")
    listen: tuple[str, ...] = option((), "extra endpoint(s) to listen on (peer mode), e.g. tcp/0.0.0.0:7460")
    zenoh_config: Path | None = option(None, "a Zenoh json5 configuration file, passed through as it is "
                                             "(its own authentication: --user and --secret-file are not used)")
    user: str = option("omnirace", "the Zenoh user this process authenticates as (to the mesh, or to the router)")
    secret_file: Path | None = option(None, "the file holding the mesh's secret (the Zenoh password), readable by "
                                            "this user only; created at random on first use "
                                            f"(none = $XDG_CONFIG_HOME/{credentials.APP_DIR}/{credentials.SECRET_NAME}"
                                            f", else ~/.config/{credentials.APP_DIR}/{credentials.SECRET_NAME})")
    port_base: int = option(DEFAULT_PORT_BASE, "first loopback port of the embedded peer mesh (one port per service)")
    lease_s: float = option(2.0, "Zenoh transport lease in seconds: a hung process's liveliness goes after this")
    max_clock_skew: float = option(0.25, "seconds a received message may be dated ahead of this machine's clock "
                                         "(the senders' clock error); later ones are rejected as lying")

    def validate(self) -> None:
        try:
            check_vehicle(self.vehicle)
        except ValueError as e:
            raise ConfigError(f"--vehicle: {e}") from None
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise ConfigError(f"--connect/--listen endpoint {ep!r} must look like tcp/HOST:PORT")
        if not 1024 <= self.port_base <= 65535 - MESH_SIZE:
            raise ConfigError(f"--port-base {self.port_base} must be between 1024 and {65535 - MESH_SIZE}")
        if self.zenoh_config is not None and not self.zenoh_config.is_file():
            raise ConfigError(f"--zenoh-config {self.zenoh_config}: no such file")
        if not 0.5 <= self.lease_s <= 60:
            raise ConfigError(f"--lease-s {self.lease_s} must be between 0.5 and 60")
        if not 0.0 <= self.max_clock_skew <= 60:
            raise ConfigError(f"--max-clock-skew {self.max_clock_skew} must be between 0 and 60 seconds")
        if not self.user or any(c.isspace() or c in ":/" for c in self.user):
            raise ConfigError(f"--user {self.user!r} must be a non-empty name without spaces, ':' or '/'")
        if self.zenoh_config is None:
            self.secret()  # created on first use; a secret others can read is refused here, in one line

    @classmethod
    def of_this_user(cls, **fields: Any) -> BusConfig:
        """A configuration made in code (tests, benches, the demo) for processes it starts: `fields`, with the
        credentials from OMNIRACE_USER / OMNIRACE_SECRET_FILE, as those child processes will read them."""
        names = [env_name(n) for n in ("user", "secret_file")]
        return dataclasses.replace(from_namespace(cls, None, {k: os.environ[k] for k in names if k in os.environ}),
                                   **fields)

    def secret(self) -> str:
        """The mesh secret this process authenticates with (created on first use)."""
        try:
            return credentials.ensure_secret(self.secret_file)
        except (credentials.CredentialsError, OSError) as e:
            raise ConfigError(f"--secret-file: {e}") from None

    @property
    def keys(self) -> Keys:
        return Keys(self.vehicle)

    @property
    def embedded(self) -> bool:
        return not self.connect and self.zenoh_config is None

    def mesh_endpoints(self) -> list[str]:
        return [f"tcp/127.0.0.1:{self.port_base + i}" for i in range(MESH_SIZE)]


def _free_tool_endpoint(cfg: BusConfig) -> str:
    for i in range(len(NODE_SLOTS), MESH_SIZE):
        port = cfg.port_base + i
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return f"tcp/127.0.0.1:{port}"
    return "tcp/127.0.0.1:0"  # every tool slot taken: this tool still reaches the services


def zenoh_config(cfg: BusConfig, node: str | None, connect_timeout: float | None = None) -> zenoh.Config:
    """The Zenoh configuration for one process; `node` names its slot in the embedded mesh (None: a tool).
    `connect_timeout`: a client gives up on its router after this many seconds (None: it keeps trying)."""
    conf = zenoh.Config.from_file(str(cfg.zenoh_config)) if cfg.zenoh_config is not None else zenoh.Config()
    for path, value in _settings(cfg, node, listening=True, connect_timeout=connect_timeout).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def external_tool_config(cfg: BusConfig) -> dict[str, Any]:
    """A Zenoh configuration (as json) for a tool of another project, such as the `zenoh` CLI, on this mesh.

    It connects like one of our tools and authenticates the same way, but listens nowhere: it is saved to a file
    and used later, when the tool slot it would have taken may be in use.
    """
    if cfg.zenoh_config is not None:
        raise ConfigError(f"--zenoh-config {cfg.zenoh_config}: give that file to the tool itself")
    nested: dict[str, Any] = {}
    for path, value in _settings(cfg, None, listening=False).items():
        *parents, leaf = path.split("/")
        node = nested
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def _settings(cfg: BusConfig, node: str | None, listening: bool,
              connect_timeout: float | None = None) -> dict[str, Any]:
    """Zenoh configuration path -> value, on top of Zenoh's defaults or of the --zenoh-config file."""
    out: dict[str, Any] = {}
    if cfg.zenoh_config is None:
        out["scouting/multicast/enabled"] = False
        # A client only proves who it is to its router; a peer that listens also checks who links to it.
        if cfg.connect or not listening:
            out["transport/auth/usrpwd"] = {"user": cfg.user, "password": cfg.secret()}
        else:
            out["transport/auth/usrpwd"] = mesh_auth(cfg)
        out["transport/link/tx/lease"] = int(cfg.lease_s * 1000)
        out["connect/retry"] = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}
    if cfg.connect:
        out["mode"] = "client"
        out["connect/endpoints"] = list(cfg.connect)
        if connect_timeout is None:
            # A service keeps trying its router instead of giving up at start (services may start before it).
            out["connect/timeout_ms"] = {"router": -1, "peer": -1, "client": -1}
            out["connect/exit_on_failure"] = {"router": False, "peer": False, "client": False}
        else:
            # A tool's user is waiting: no router (or one refusing the credentials) fails the open in time.
            out["connect/timeout_ms"] = {"router": -1, "peer": -1, "client": max(1, int(connect_timeout * 1000))}
            out["connect/exit_on_failure"] = {"router": False, "peer": False, "client": True}
    elif cfg.zenoh_config is None:
        out["mode"] = "peer"
        mesh = cfg.mesh_endpoints()
        if listening:
            mine = mesh[NODE_SLOTS.index(node)] if node in NODE_SLOTS else _free_tool_endpoint(cfg)
            out["listen/endpoints"] = [mine, *cfg.listen]
        else:
            mine = ""
            out["listen/endpoints"] = []
        out["connect/endpoints"] = [ep for ep in mesh if ep != mine]
        out["connect/exit_on_failure"] = {"router": False, "peer": False, "client": False}
    elif cfg.listen:
        out["listen/endpoints"] = list(cfg.listen)
    return out


def mesh_auth(cfg: BusConfig) -> dict[str, str]:
    """`transport/auth/usrpwd` for a node that accepts links (a peer, or `omnirace router`): its own identity and
    the dictionary of who may link to it, which holds only `user` with this user's secret."""
    secret = cfg.secret()
    return {"user": cfg.user, "password": secret, "dictionary_file": str(_dictionary(cfg, secret))}


def _dictionary(cfg: BusConfig, secret: str) -> Path:
    """The `user:password` file Zenoh checks incoming links against, derived from the secret (and kept in step)."""
    secret_file = cfg.secret_file if cfg.secret_file is not None else credentials.default_secret_file()
    try:
        return credentials.ensure_dictionary(secret_file, cfg.user, secret)
    except (credentials.CredentialsError, OSError) as e:
        raise ConfigError(f"--secret-file: the dictionary next to it: {e}") from None


def _ephemeral_ports() -> tuple[int, int]:
    """The kernel's range for outgoing connections' local ports (Linux), or the IANA default."""
    try:
        lo, hi = (int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 49152, 65535


def find_free_port_base(span: int = MESH_SIZE) -> int:
    """A run of `span` free loopback TCP ports, so a private mesh (tests, benchmarks) never joins another one.

    The run lies outside the ephemeral range: the mesh's own peers connect to each other from ephemeral ports,
    and one of those taking a listener's port between this check and the service's start fails the start.
    """
    lo, hi = _ephemeral_ports()
    ranges = [(10000, lo - span)] if lo - span > 10000 else []
    ranges.append((hi + 1, 65535 - span))
    rng = random.Random()
    for _ in range(200):
        a, b = rng.choice([r for r in ranges if r[1] > r[0]] or [(10000, 65535 - span)])
        base = rng.randrange(a, b)
        try:
            for port in range(base, base + span):
                with socket.socket() as s:
                    s.bind(("127.0.0.1", port))
        except OSError:
            continue
        return base
    raise RuntimeError("no free range of loopback ports")


def open_session(cfg: BusConfig, node: str | None = None) -> zenoh.Session:
    return zenoh.open(zenoh_config(cfg, node))


def wait_for_peers(session: zenoh.Session, timeout: float = 1.5) -> bool:
    """For short-lived tools: give the mesh a moment to connect; True once a peer or router is linked."""
    deadline = time.monotonic() + timeout
    info = session.info
    while time.monotonic() < deadline:
        if info.peers_zid() or info.routers_zid():
            # gossip brings the remaining peers of the mesh shortly after the first one
            time.sleep(0.2)
            return True
        time.sleep(0.02)
    return False


def encoding_for(msg_type: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding(ENCODING).with_schema(msg_type.SCHEMA)


def schema_of(encoding: zenoh.Encoding | None) -> str | None:
    """The schema name of an `application/msgpack;<Schema>` encoding."""
    if encoding is None:
        return None
    text = str(encoding)
    if text.startswith(ENCODING + ";"):
        return text[len(ENCODING) + 1 :]
    return None


def untimely(header: Header, now: float, max_skew: float) -> str:
    """Why a received header's times cannot be believed ("" when they can): a time of 0, or one in the future.

    A message without a real header would skip every staleness check downstream, and one dated ahead would
    look fresh for as long as its sender's clock lies; both are refused where they arrive.
    """
    latest = now + max_skew
    t = header.capture_time
    if t <= 0.0:
        return "capture_time 0: the message has no real header"
    if t > latest:
        return f"capture_time {t - now:.3f} s in the future (more than the {max_skew} s clock skew allowed)"
    for stage, stamp in header.stamps.items():
        if stamp <= 0.0 or stamp > latest:
            return f"stamp {stage[:32]!r} at {stamp!r} is 0 or in the future"
    return ""


# ---------------------------------------------------------------------------------------------------------

MAX_ERROR_CHARS = 1000  # what `last_error` keeps of a reason: a status line, not the payload that caused it


class Counters:
    """Received / published / rejected counts and the last error, shared by a service's threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received = 0
        self.published = 0
        self.rejected = 0
        self.errors = 0
        self.last_error = ""
        self._burst_last = 0.0
        self._burst_count = 0

    def add(self, received: int = 0, published: int = 0) -> None:
        with self._lock:
            self.received += received
            self.published += published

    def reject(self, logger: logging.Logger, where: str, reason: str, quiet_s: float = 2.0) -> None:
        """Count a bad payload; log the first of a burst, and the size of the previous burst when a new one starts."""
        now = time.monotonic()
        with self._lock:
            self.rejected += 1
            self.last_error = f"{where}: {reason}"[:MAX_ERROR_CHARS]
            new_burst = now - self._burst_last > quiet_s
            previous = self._burst_count
            if new_burst:
                self._burst_count = 0
            self._burst_count += 1
            self._burst_last = now
        if new_burst:
            tail = f" (previous burst: {previous} rejected)" if previous > 1 else ""
            logger.warning("rejected payload on %s: %s; further rejects in this burst are only counted%s", where, reason, tail)

    def note(self, reason: str) -> None:
        """Make `reason` the last error without counting anything (a state change the status must show)."""
        with self._lock:
            self.last_error = reason[:MAX_ERROR_CHARS]

    def error(self, logger: logging.Logger, where: str, exc: BaseException) -> None:
        with self._lock:
            self.errors += 1
            self.last_error = f"{where}: {type(exc).__name__}: {exc}"[:MAX_ERROR_CHARS]
            first = self.errors == 1 or self.errors % 100 == 0
        if first:
            logger.error("error in %s (%d so far): %s", where, self.errors, exc, exc_info=exc)


def declare_raw_publisher(session: zenoh.Session, key: str, msg_type: type[Message] | None, qos: QoS | None) -> Any:
    """A zenoh publisher of raw bytes with a stream's QoS and encoding (replay, fuzzing); plain without them."""
    if msg_type is None or qos is None:
        return session.declare_publisher(key)
    return session.declare_publisher(
        key,
        encoding=encoding_for(msg_type),
        congestion_control=_ZENOH_CONGESTION[qos.congestion],
        priority=_ZENOH_PRIORITY[qos.priority],
        express=qos.express,
    )


class Publisher:
    """Typed publisher of one stream with its QoS and encoding."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[Message], qos: QoS, counters: Counters | None):
        self.key = key
        self.msg_type = msg_type
        self._counters = counters
        self._pub = declare_raw_publisher(session, key, msg_type, qos)

    @property
    def matching(self) -> bool:
        """Whether a subscriber of this key is known now."""
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout: float) -> bool:
        """Block until a subscriber of this key is known (True) or `timeout` passes (False)."""
        matched = threading.Event()
        listener = self._pub.declare_matching_listener(lambda status: matched.set() if status.matching else None)
        try:
            return self.matching or matched.wait(timeout)
        finally:
            listener.undeclare()

    def put(self, msg: Message) -> None:
        if not isinstance(msg, self.msg_type):
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, not {type(msg).__name__}")
        self._pub.put(encode(msg))
        if self._counters is not None:
            self._counters.add(published=1)


class Receiver:
    """One subscription's receive path, the same on every transport: count the sample, decode it, refuse one whose
    times cannot be believed or (on a stream with one key per sender) that claims another sender than its key, and
    call the handler. A bad payload is counted as rejected, a handler's exception as an error; neither ends the
    subscription."""

    def __init__(self, key: str, msg_type: type[Message], handler: Callable[[Any], None], counters: Counters,
                 logger: logging.Logger, max_skew: float, per_sender: bool = False):
        self.key = key
        self.msg_type = msg_type
        self.handler = handler
        self.counters = counters
        self.log = logger
        self.max_skew = max_skew
        self.per_sender = per_sender

    def __call__(self, payload: Any, key_expr: Any = None) -> None:
        """`payload`: the bytes, or a transport's buffer with `to_bytes()` (read here: one that cannot be read is
        the payload's fault). `key_expr`: the key it came on, which a per-sender stream checks the sender against."""
        counters, key = self.counters, self.key
        counters.add(received=1)
        try:
            data = payload if isinstance(payload, bytes) else payload.to_bytes()
            msg = decode(data, self.msg_type)
            why = untimely(msg.header, time.time(), self.max_skew)
            if self.per_sender and not why:
                why = wrong_sender(str(key_expr), msg)
        except Exception as e:  # decode raises MessageError only; anything else is still the payload's
            counters.reject(self.log, key, str(e) or type(e).__name__)
            return
        if why:
            counters.reject(self.log, key, why)
            return
        try:
            self.handler(msg)
        except Exception as e:  # a handler bug must not kill the stream
            counters.error(self.log, f"handler of {key}", e)


class Subscription:
    """One subscription of a service, as its `subscribe` returns it. Most last as long as the service; one that
    is wanted only for a while (the dashboard's frames, while a page is open) is ended with `close()`, after
    which its worker returns and the watchdog does not take it for a worker that died."""

    def __init__(self, transport: Transport, name: str, undeclare: Callable[[], None]):
        self.name = name
        self._transport = transport
        self._undeclare = undeclare
        self.thread: threading.Thread | None = None
        self.closed = False

    def close(self, timeout: float = 1.0) -> None:
        if self.closed:
            return
        self.closed = True
        self._transport._retire(self.thread)  # first, so that the watchdog never sees it end unannounced
        try:
            self._undeclare()
        except Exception as e:  # the session may be closing already: the worker ends all the same
            self._transport.log.debug("closing %s: %s", self.name, e)
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout)


class Transport:
    """What the service runtime needs of a bus, whatever carries the bytes: typed publishers, subscriptions whose
    handlers run on worker threads through `Receiver`, liveliness watching, status queries, and the workers'
    health.

    `Bus` is the Zenoh transport; `common.memory.MemoryBus` carries the same encoded payloads inside one process,
    for tests of a service's shell.
    """

    def __init__(self, cfg: BusConfig, counters: Counters | None = None, logger: logging.Logger | None = None):
        self.cfg = cfg
        self.keys = cfg.keys
        self.counters = counters or Counters()
        self.log = logger or log
        self._threads: list[threading.Thread] = []
        self._threads_lock = threading.Lock()
        self.closing = False  # set by the runtime before it closes the transport: workers may end from then on

    def publisher(self, stream: Stream, sender: str = "") -> Any:
        """A typed publisher of `stream` (`put(msg)`); `sender`: who publishes, for a stream with one key per
        sender (Command: its source)."""
        raise NotImplementedError

    def subscribe(self, stream: Stream, handler: Callable[[Any], None], *,
                  name: str | None = None) -> Subscription:
        """Decode each sample of `stream` and call `handler(msg)` on a worker thread, until the transport or the
        returned `Subscription` closes.

        Latest-only streams keep one sample: while the handler works, newer samples replace older ones, so a slow
        consumer sees the newest and never a queue. Reliable streams are delivered in order. Bad payloads are
        counted and dropped.
        """
        raise NotImplementedError

    def _replies(self, key_expr: str, timeout: float) -> Iterator[tuple[str, bytes]]:
        """(key, payload) of each answer to a query of `key_expr` that comes within `timeout` seconds."""
        raise NotImplementedError

    def query_statuses(self, timeout: float, service: str | None = None) -> list[ServiceStatus]:
        """The status of every running service (or of `service`) that answers within `timeout` seconds, all
        asked at once. A reply that does not decode is counted as rejected and left out."""
        expr = self.keys.resolve("status/*") if service is None else self.keys.status(service)
        out = []
        for key, data in self._replies(expr, timeout):
            try:
                out.append(decode(data, ServiceStatus))
            except MessageError as e:
                self.counters.reject(self.log, key, str(e))
        return out

    def query_status(self, service: str, timeout: float) -> ServiceStatus | None:
        """`service`'s status, or None when it gives none within `timeout` seconds."""
        return next(iter(self.query_statuses(timeout, service)), None)

    def watch_alive(self, services: Iterable[str], on_change: Callable[[str, bool], None]) -> None:
        """Call `on_change(service, alive)` when one of `services` appears on the bus (its liveliness token) or
        goes; those alive already are reported at once."""
        raise NotImplementedError

    def receiver(self, stream: Stream, handler: Callable[[Any], None]) -> Receiver:
        spec = STREAMS[stream]
        return Receiver(self.keys.stream(stream), spec.payload, handler, self.counters, self.log,
                        self.cfg.max_clock_skew, per_sender=bool(spec.sender_field))

    def _report_alive(self, wanted: set[str], on_change: Callable[[str, bool], None], key: str, alive: bool) -> None:
        """One liveliness token of `key` appeared or went: tell `on_change` if it is one of the `wanted` services."""
        kind, name = self.keys.parse(key)
        if kind != "alive" or name not in wanted:
            return
        try:
            on_change(name, alive)
        except Exception as e:  # a handler bug must not end the watch
            self.counters.error(self.log, f"liveliness of {name}", e)

    def _spawn(self, name: str, loop: Callable[[], None]) -> threading.Thread:
        t = threading.Thread(target=loop, name=name, daemon=True)
        with self._threads_lock:
            self._threads.append(t)
        t.start()
        return t

    def _retire(self, thread: threading.Thread | None) -> None:
        """A worker whose subscription was closed on purpose: its end is no failure."""
        with self._threads_lock:
            self._threads = [t for t in self._threads if t is not thread]

    def dead_workers(self) -> list[str]:
        """The names of subscription workers that ended although the bus is not closing."""
        if self.closing:
            return []
        with self._threads_lock:
            threads = list(self._threads)
        return [t.name for t in threads if not t.is_alive()]

    def join(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._threads_lock:
            threads = list(self._threads)
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))


class Bus(Transport):
    """A Zenoh session plus the typed helpers of one process. Subscriptions run their handler on a worker thread."""

    def __init__(self, session: zenoh.Session, cfg: BusConfig, counters: Counters | None = None,
                 logger: logging.Logger | None = None):
        super().__init__(cfg, counters, logger)
        self.session = session
        self._subs: list[Any] = []

    def publisher(self, stream: Stream, sender: str = "") -> Publisher:
        spec = STREAMS[stream]
        return Publisher(self.session, self.keys.publication(stream, sender), spec.payload, spec.qos, self.counters)

    def subscribe(self, stream: Stream, handler: Callable[[Any], None], *,
                  name: str | None = None) -> Subscription:
        # latest-only: RingChannel(1), where a newer sample replaces the one not taken yet
        spec = STREAMS[stream]
        key = self.keys.stream(stream)
        channel = zenoh.handlers.RingChannel(1) if spec.qos.latest_only else zenoh.handlers.FifoChannel(64)
        sub = self.session.declare_subscriber(key, channel)
        self._subs.append(sub)
        worker = name or f"sub-{stream.value}"

        def undeclare() -> None:
            with contextlib.suppress(ValueError):
                self._subs.remove(sub)
            sub.undeclare()  # closes the channel: the worker's recv() raises and it returns

        handle = Subscription(self, worker, undeclare)
        handle.thread = self._start_worker(worker, sub.handler, key, spec.payload, handler,
                                           per_sender=bool(spec.sender_field))
        return handle

    def _replies(self, key_expr: str, timeout: float) -> Iterator[tuple[str, bytes]]:
        for reply in self.session.get(key_expr, timeout=timeout):
            if reply.ok is not None:  # an error reply says nothing about the service's state
                yield str(reply.ok.key_expr), reply.ok.payload.to_bytes()

    def watch_alive(self, services: Iterable[str], on_change: Callable[[str, bool], None]) -> None:
        """See `Transport.watch_alive`: a dead process goes at once, a hung one after the lease."""
        wanted = {str(s) for s in services}

        def on(sample: zenoh.Sample) -> None:
            self._report_alive(wanted, on_change, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._subs.append(self.session.liveliness().declare_subscriber(self.keys.all_alive, on, history=True))

    def _start_worker(self, name: str, channel: Any, key: str, msg_type: type[Message], handler: Callable,
                      per_sender: bool = False) -> threading.Thread:
        """`per_sender`: the stream has one key per sender, so each sample's key must match who it claims to be."""
        counters, logger = self.counters, self.log
        receive = Receiver(key, msg_type, handler, counters, logger, self.cfg.max_clock_skew, per_sender)

        def loop() -> None:
            while True:
                try:
                    sample = channel.recv()
                except zenoh.ZError:
                    return  # the session closed: the service is stopping
                except Exception as e:  # not a closed channel: count it and keep the stream
                    counters.error(logger, f"receive on {key}", e)
                    continue
                receive(sample.payload, sample.key_expr if per_sender else None)

        return self._spawn(name, loop)


class ConnectError(RuntimeError):
    """A tool could not reach its router in time; the message is one line for the user."""


def open_tool_session(cfg: BusConfig, connect_timeout: float = TOOL_CONNECT_TIMEOUT_S,
                      say: Callable[[str], None] | None = None) -> zenoh.Session:
    """A tool's session. With --connect it gives up after `connect_timeout` seconds (ConnectError), saying what
    it waits for once the wait is noticeable; Ctrl-C interrupts the wait, which Zenoh's native open would not
    let through, so the open runs on a thread of its own."""
    conf = zenoh_config(cfg, None, connect_timeout if cfg.connect else None)
    result: dict[str, Any] = {}
    done = threading.Event()

    def opener() -> None:
        try:
            result["session"] = zenoh.open(conf)
        except Exception as e:  # given to the waiting thread, which says it in one line
            result["error"] = e
        done.set()

    threading.Thread(target=opener, name="zenoh open", daemon=True).start()
    if not done.wait(CONNECT_NOTICE_S) and cfg.connect:
        (say or _stderr)(f"waiting up to {connect_timeout:g} s for the router at {', '.join(cfg.connect)} "
                         f"(as user {cfg.user})")
    while not done.wait(0.1):
        pass
    if "error" in result:
        if cfg.connect:
            raise ConnectError(f"no router at {', '.join(cfg.connect)} within {connect_timeout:g} s: none "
                               f"listening there, or it refused the credentials of user {cfg.user}") from None
        raise ConnectError(f"cannot open a Zenoh session: {result['error']}") from None
    return result["session"]


def _stderr(text: str) -> None:
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


@contextlib.contextmanager
def tool_session(cfg: BusConfig, wait: float = 1.5,
                 connect_timeout: float = TOOL_CONNECT_TIMEOUT_S) -> Iterator[zenoh.Session]:
    """A short-lived session for CLI tools, given a moment to join the mesh or the router; ConnectError when a
    router given with --connect does not take it within `connect_timeout` seconds."""
    with open_tool_session(cfg, connect_timeout) as session:
        wait_for_peers(session, wait)
        yield session
