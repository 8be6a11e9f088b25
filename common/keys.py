"""Every key expression of the system and its QoS, and the names of the services that use them. Nothing else
builds key strings or lists the services.

Pure: no zenoh import; `common.bus` maps `QoS` onto zenoh's options.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from common.messages import Command, Frame, Gesture, Hand, Message, ServiceStatus, Telemetry

ROOT = "omnirace"
_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


class Congestion(enum.StrEnum):
    DROP = "drop"
    BLOCK = "block"


class Priority(enum.StrEnum):
    REAL_TIME = "real_time"
    INTERACTIVE_HIGH = "interactive_high"
    DATA = "data"


@dataclass(frozen=True)
class QoS:
    congestion: Congestion
    priority: Priority
    express: bool
    latest_only: bool  # subscribers keep only the newest sample (RingChannel(1)); a slow consumer never queues
    reliable: bool


LATEST_ONLY = QoS(Congestion.DROP, Priority.DATA, express=True, latest_only=True, reliable=False)
CONTROL = QoS(Congestion.BLOCK, Priority.INTERACTIVE_HIGH, express=True, latest_only=False, reliable=True)


class Service(enum.StrEnum):
    """Every process with a name on the bus: service = package (services/<name>) = console command (`omnirace
    <name>`) = compose service = its liveliness token and status key. Listed in pipeline order."""

    CAPTURE = "capture"
    HANDPOSE = "handpose"
    GESTURE = "gesture"
    ARBITER = "arbiter"
    FLIGHTLINK = "flightlink"
    SIM = "sim"
    PILOT = "pilot"
    RECORDER = "recorder"
    DASHBOARD = "dashboard"
    RC = "rc"  # the remote-controller baseline: sticks -> Command
    FOXGLOVE = "foxglove"  # the live relay to the Foxglove app (its WebSocket protocol)

    @property
    def rig(self) -> bool:
        """A stand-in or test rig (the simulated copter, the scripted pilot), never part of a flight deployment."""
        return self in (Service.SIM, Service.PILOT)


# A flight deployment's services, in the order `omnirace run` starts them (the autopilot's stand-in first).
PERCEPTION = (Service.CAPTURE, Service.HANDPOSE, Service.GESTURE)
PIPELINE = (*PERCEPTION, Service.ARBITER, Service.FLIGHTLINK)


class Stream(enum.StrEnum):
    """The data streams, named by the last chunk of their key."""

    FRAME = "frame"
    HAND = "hand"
    GESTURE = "gesture"
    COMMAND = "command"
    TELEMETRY = "telemetry"


@dataclass(frozen=True)
class StreamSpec:
    stream: Stream
    payload: type[Message]
    qos: QoS
    behaviour: str
    # The payload field that names its sender, for a stream published on one key per sender
    # (omnirace/<vehicle>/<stream>/<sender>): the router's access rules can then let each identity put on its own
    # key only, and a receiver refuses a payload that claims another sender than its key. "" = one key for all.
    sender_field: str = ""


STREAMS: dict[Stream, StreamSpec] = {
    s.stream: s
    for s in (
        StreamSpec(Stream.FRAME, Frame, LATEST_ONLY, "latest-only: congestion DROP, express; a slow consumer never queues frames"),
        StreamSpec(Stream.HAND, Hand, LATEST_ONLY, "latest-only, like frames"),
        StreamSpec(Stream.GESTURE, Gesture, LATEST_ONLY, "latest-only"),
        StreamSpec(
            Stream.COMMAND,
            Command,
            CONTROL,
            "reliable, BLOCK, high priority; published at a steady rate (>= 20 Hz) even when nothing changes, so silence "
            "means failure; one key per source, and a Command whose `source` is not its key's last chunk is refused",
            sender_field="source",
        ),
        StreamSpec(Stream.TELEMETRY, Telemetry, LATEST_ONLY, "latest-only, >= 10 Hz"),
    )
}

STATUS_PAYLOAD = ServiceStatus


def check_vehicle(vehicle: str) -> str:
    if not _VEHICLE_RE.match(vehicle):
        raise ValueError(f"vehicle id {vehicle!r} must be 1-64 letters, digits, '_' or '-'")
    return vehicle


def check_service(name: str) -> str:
    if not _VEHICLE_RE.match(name):
        raise ValueError(f"service name {name!r} must be letters, digits, '_' or '-'")
    return name


@dataclass(frozen=True)
class Keys:
    """The key expressions of one vehicle."""

    vehicle: str = "drone1"

    def __post_init__(self) -> None:
        check_vehicle(self.vehicle)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.vehicle}"

    def stream(self, stream: Stream) -> str:
        """What a subscriber of the whole stream declares: for a stream with one key per sender, every sender's."""
        base = f"{self.prefix}/{Stream(stream).value}"
        return f"{base}/*" if STREAMS[Stream(stream)].sender_field else base

    def publication(self, stream: Stream, sender: str = "") -> str:
        """The key a publisher puts on: a stream with one key per sender needs the sender's name, others ignore it."""
        if not STREAMS[Stream(stream)].sender_field:
            return self.stream(stream)
        if not sender:
            raise ValueError(f"the {Stream(stream).value} stream has one key per sender: name the sender")
        return f"{self.prefix}/{Stream(stream).value}/{check_service(str(sender))}"

    def key_for(self, msg: Message) -> str:
        """The key `msg` is published on: its stream's, and for a stream with one key per sender, its sender's."""
        spec = next((sp for sp in STREAMS.values() if isinstance(msg, sp.payload)), None)
        if spec is None:
            raise ValueError(f"{type(msg).__name__} is not the payload of a stream")
        return self.publication(spec.stream, str(getattr(msg, spec.sender_field)) if spec.sender_field else "")

    def alive(self, service: str) -> str:
        return f"{self.prefix}/alive/{check_service(service)}"

    def status(self, service: str) -> str:
        return f"{self.prefix}/status/{check_service(service)}"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/*"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def resolve(self, expr: str) -> str:
        """A key expression from a user: `hand`, `**`, `status/*` are relative to this vehicle (a stream's name means
        the whole stream, every sender of it); a full `omnirace/...` expression (or Zenoh's admin space `@/...`)
        passes through."""
        if expr.startswith(f"{ROOT}/") or expr.startswith("@"):
            return expr
        if expr in Stream.__members__.values():
            return self.stream(Stream(expr))
        return f"{self.prefix}/{expr}"

    def retarget(self, key: str) -> str:
        """The same key for this vehicle: omnirace/<any>/rest -> omnirace/<vehicle>/rest."""
        parts = key.split("/")
        if len(parts) >= 3 and parts[0] == ROOT:
            return "/".join([ROOT, self.vehicle, *parts[2:]])
        return key

    def parse(self, key: str) -> tuple[str, str | None]:
        """('stream'|'alive'|'status'|'other', stream or service name) for a key of this vehicle."""
        parts = key.split("/")
        stream = stream_of(key)
        if stream is not None:
            return "stream", stream.value
        if len(parts) == 4 and parts[0] == ROOT and parts[2] in ("alive", "status"):
            return parts[2], parts[3]
        return "other", None


def stream_of(key: str) -> Stream | None:
    """The stream a concrete key of any vehicle belongs to: omnirace/<v>/hand, omnirace/<v>/command/<sender>."""
    parts = key.split("/")
    if len(parts) not in (3, 4) or parts[0] != ROOT or parts[2] not in Stream.__members__.values():
        return None
    stream = Stream(parts[2])
    per_sender = bool(STREAMS[stream].sender_field)
    if len(parts) != (4 if per_sender else 3) or (per_sender and "*" in parts[3]):
        return None
    return stream


def wrong_sender(key: str, msg: Message) -> str:
    """Why `msg` may not be believed on `key` ("" when it may): it claims another sender than the key names.

    The router lets each identity put on its own sender key only, so the key is the proof of who sent it; a
    payload claiming someone else is an impostor, or a key published from the wrong process.
    """
    stream = stream_of(key)
    if stream is None or not (field := STREAMS[stream].sender_field):
        return ""
    claimed = str(getattr(msg, field, ""))
    sender = key.rsplit("/", 1)[-1]
    if claimed != sender:
        return f"{field} {claimed[:32]!r} published on the key of {sender!r}"
    return ""


def payload_for_key(key: str) -> type[Message] | None:
    """The payload type a key carries, for any vehicle (used by inspection tools)."""
    stream = stream_of(key)
    if stream is not None:
        return STREAMS[stream].payload
    parts = key.split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] == "status":
        return ServiceStatus
    return None


def key_table() -> list[tuple[str, str, str]]:
    """(key template, payload, behaviour) rows: the key table of docs/design.md, Keys and QoS."""
    prefix = f"{ROOT}/<vehicle>"
    rows = [(f"{prefix}/{s.stream.value}" + (f"/<{s.sender_field}>" if s.sender_field else ""), s.payload.SCHEMA,
             s.behaviour) for s in STREAMS.values()]
    rows.append((f"{prefix}/alive/<service>", "liveliness token",
                 "a dead process disappears in milliseconds (kill -9), a hung one after the lease"))
    rows.append((f"{prefix}/status/<service>", "queryable -> ServiceStatus", "on demand"))
    return rows
