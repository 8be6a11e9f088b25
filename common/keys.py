"""Every key expression of the system and its QoS (ARCHITECTURE §2). Nothing else builds key strings.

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
            "reliable, BLOCK, high priority; published at a steady rate (>= 20 Hz) even when nothing changes, so silence means failure",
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
        return f"{self.prefix}/{Stream(stream).value}"

    def alive(self, service: str) -> str:
        return f"{self.prefix}/alive/{check_service(service)}"

    def status(self, service: str) -> str:
        return f"{self.prefix}/status/{check_service(service)}"

    @property
    def all_alive(self) -> str:
        return f"{self.prefix}/alive/*"

    @property
    def all_status(self) -> str:
        return f"{self.prefix}/status/*"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def resolve(self, expr: str) -> str:
        """A key expression from a user: `hand`, `**`, `status/*` are relative to this vehicle; a full
        `omnirace/...` expression (or Zenoh's admin space `@/...`) passes through."""
        return expr if expr.startswith(f"{ROOT}/") or expr.startswith("@") else f"{self.prefix}/{expr}"

    def retarget(self, key: str) -> str:
        """The same key for this vehicle: omnirace/<any>/rest -> omnirace/<vehicle>/rest."""
        parts = key.split("/")
        if len(parts) >= 3 and parts[0] == ROOT:
            return "/".join([ROOT, self.vehicle, *parts[2:]])
        return key

    def parse(self, key: str) -> tuple[str, str | None]:
        """('stream'|'alive'|'status'|'other', stream or service name) for a key of this vehicle."""
        parts = key.split("/")
        if len(parts) >= 3 and parts[0] == ROOT:
            if len(parts) == 3 and parts[2] in Stream.__members__.values():
                return "stream", parts[2]
            if len(parts) == 4 and parts[2] in ("alive", "status"):
                return parts[2], parts[3]
        return "other", None


def payload_for_key(key: str) -> type[Message] | None:
    """The payload type a key carries, for any vehicle (used by inspection tools)."""
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == ROOT:
        try:
            return STREAMS[Stream(parts[2])].payload
        except ValueError:
            return None
    if len(parts) == 4 and parts[0] == ROOT and parts[2] == "status":
        return ServiceStatus
    return None


def key_table() -> list[tuple[str, str, str]]:
    """(key template, payload, behaviour) rows of ARCHITECTURE §2, for documentation."""
    prefix = f"{ROOT}/<vehicle>"
    rows = [(f"{prefix}/{s.stream.value}", s.payload.SCHEMA, s.behaviour) for s in STREAMS.values()]
    rows.append((f"{prefix}/alive/<service>", "liveliness token",
                 "a dead process disappears in milliseconds (kill -9), a hung one after the lease"))
    rows.append((f"{prefix}/status/<service>", "queryable -> ServiceStatus", "on demand"))
    return rows
