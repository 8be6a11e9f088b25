"""Every message that crosses the bus, as typed msgspec structs encoded as plain msgpack maps.

One module owns the structs; `schemas/` is generated from them (`omnirace schemas --write`). Arrays travel as
raw little-endian bytes with shape and dtype. Decoding validates: a wrong type, an inconsistent array or an
unknown schema version raises `MessageError` (a `ValueError`), never anything else.
"""

from __future__ import annotations

import enum
import math
import secrets
import time
from typing import Annotated, Any, ClassVar, TypeVar

import msgspec
import numpy as np

SCHEMA_VERSION = 1
NUM_LANDMARKS = 21
MAX_TIME = 1e11  # seconds since the epoch (year 5138): anything later is a corrupt clock, not a time
MAX_STAMPS = 32
MAX_IMAGE_SIDE = 8192  # pixels: more than any camera of the deployment, far less than a decoder bomb claims
MAX_PAYLOAD_BYTES = 1 << 20  # every message but a Frame: a Hand with its arrays is under 2 kB
MAX_SPEED_COEFFICIENT = 10  # the arbiter's speed coefficient (1..5), with room, never a speed in m/s

# Bounds that the decoder checks and the generated JSON Schema states. msgspec compares with `>=`/`<=`, which
# NaN fails and which bounds infinity, so a bounded float is a finite one.
Name = Annotated[str, msgspec.Meta(max_length=256)]  # service, stage, mode, state, note, reason
Text = Annotated[str, msgspec.Meta(max_length=4096)]  # status texts, errors
Id = Annotated[int, msgspec.Meta(ge=0)]
Time = Annotated[float, msgspec.Meta(ge=0.0, lt=MAX_TIME)]  # wall-clock seconds since the epoch
Seconds = Annotated[float, msgspec.Meta(ge=-1.0, lt=MAX_TIME)]  # a duration; -1 = unknown
Metres = Annotated[float, msgspec.Meta(ge=-1e7, le=1e7)]  # beyond any flight, not a corrupt number
MetresPerSecond = Annotated[float, msgspec.Meta(ge=-1e4, le=1e4)]
Radians = Annotated[float, msgspec.Meta(ge=-100.0, le=100.0)]  # angles and rates, wrapped or not
Unit = Annotated[float, msgspec.Meta(ge=-1.5, le=1.5)]  # a quaternion component, with rounding room
Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Pixels = Annotated[float, msgspec.Meta(ge=-1e6, le=1e6)]
ImageSide = Annotated[int, msgspec.Meta(ge=0, le=MAX_IMAGE_SIDE)]
Vector3 = Annotated[list[Metres], msgspec.Meta(min_length=3, max_length=3)]


class MessageError(ValueError):
    """A payload that cannot be accepted: undecodable, invalid, or of another schema version."""


class SchemaVersionError(MessageError):
    """The payload was written with a schema version this build does not read."""


# ---------------------------------------------------------------------------------------------------------
# Vocabulary


class Handedness(enum.StrEnum):
    LEFT = "left"
    RIGHT = "right"
    UNKNOWN = "unknown"


class GestureLabel(enum.StrEnum):
    ONE = "one"
    TWO = "two"
    THREE = "three"
    FOUR = "four"
    FIVE = "five"
    OKAY = "okay"
    ROCK = "rock"
    THUMBS_UP = "thumbs_up"
    NONE = "none"


class HandLandmark(enum.IntEnum):
    """MediaPipe's 21 hand landmarks."""

    WRIST = 0
    THUMB_CMC = 1
    THUMB_MCP = 2
    THUMB_IP = 3
    THUMB_TIP = 4
    INDEX_MCP = 5
    INDEX_PIP = 6
    INDEX_DIP = 7
    INDEX_TIP = 8
    MIDDLE_MCP = 9
    MIDDLE_PIP = 10
    MIDDLE_DIP = 11
    MIDDLE_TIP = 12
    RING_MCP = 13
    RING_PIP = 14
    RING_DIP = 15
    RING_TIP = 16
    PINKY_MCP = 17
    PINKY_PIP = 18
    PINKY_DIP = 19
    PINKY_TIP = 20


class ColorFormat(enum.StrEnum):
    BGR8 = "bgr8"
    JPEG = "jpeg"


class DepthSource(enum.StrEnum):
    """Where a hand's metric coordinates come from."""

    DEPTH = "depth"  # aligned depth image, deprojected with the colour intrinsics
    PALM_SIZE = "palm_size"  # pinhole estimate from the apparent palm size, orientation from world landmarks
    NONE = "none"


class CommandSource(enum.StrEnum):
    ARBITER = "arbiter"
    CONSOLE = "console"
    GROUND_STATION = "ground_station"  # flightlink's own Commands for what a forwarded ground station asked
    RC = "rc"  # a gamepad or RC transmitter in USB joystick mode (omnirace rc)


class Action(enum.StrEnum):
    NONE = "none"  # only the continuous setpoint
    HOVER = "hover"
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"
    SET_MODE = "set_mode"


class LinkState(enum.StrEnum):
    CONNECTING = "connecting"
    CONNECTED = "connected"
    LOST = "lost"


class ServiceState(enum.StrEnum):
    STARTING = "starting"
    RUNNING = "running"
    DEGRADED = "degraded"
    STOPPING = "stopping"


# ---------------------------------------------------------------------------------------------------------
# Building blocks


class Header(msgspec.Struct, kw_only=True):
    """Carried by every payload so that any subscriber can measure end-to-end latency.

    Times are wall-clock seconds (`time.time()`), comparable between processes and, with NTP, machines.
    `stamps` maps a stage (service name) to the time it finished its work on this message's lineage.
    """

    version: int = SCHEMA_VERSION
    seq: Id = 0
    capture_time: Time = 0.0
    stamps: Annotated[dict[Name, Time], msgspec.Meta(max_length=MAX_STAMPS)] = {}

    def __post_init__(self) -> None:
        times = (self.capture_time, *self.stamps.values())
        if not all(math.isfinite(t) and 0.0 <= t < MAX_TIME for t in times):
            raise ValueError("header times must be finite seconds since the epoch")
        if len(self.stamps) > MAX_STAMPS or self.seq < 0:
            raise ValueError("bad header: negative seq or too many stage stamps")

    def stamped(self, stage: str, seq: int, now: float | None = None) -> Header:
        """The header of a message derived from this one, finished by `stage` now."""
        stamps = dict(self.stamps)
        stamps[stage] = time.time() if now is None else now
        return Header(seq=seq, capture_time=self.capture_time, stamps=stamps)


def new_session_id() -> int:
    """A sender's session id: random, non-zero, drawn once per process start."""
    return secrets.randbits(62) | 1


def new_header(stage: str, seq: int, capture_time: float | None = None) -> Header:
    """The header of a message that starts a lineage (a captured frame, a console command)."""
    now = time.time()
    return Header(seq=seq, capture_time=now if capture_time is None else capture_time, stamps={stage: now})


_DTYPES = {"<f4": np.float32, "<f8": np.float64, "<u2": np.uint16, "|u1": np.uint8, "|b1": np.bool_}
MAX_ARRAY_BYTES = 64 * 1024 * 1024


class Array(msgspec.Struct, kw_only=True):
    """An n-d array as raw little-endian bytes."""

    # decoded: a view on the payload (msgspec fills a memoryview without copying, a megabyte saved per 848x480
    # frame); built with `Array.of`: bytes. Both encode alike.
    data: memoryview
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=4)]
    dtype: Annotated[str, msgspec.Meta(max_length=8)]

    def __post_init__(self) -> None:
        if self.dtype not in _DTYPES:
            raise ValueError(f"unsupported dtype {self.dtype!r} (expected one of {sorted(_DTYPES)})")
        if any(d < 0 for d in self.shape) or len(self.shape) > 4:
            raise ValueError(f"bad array shape {self.shape}")
        count = math.prod(self.shape)
        expected = count * np.dtype(_DTYPES[self.dtype]).itemsize
        if expected > MAX_ARRAY_BYTES or len(self.data) != expected:
            raise ValueError(f"array of shape {self.shape} {self.dtype} needs {expected} bytes, got {len(self.data)}")

    @classmethod
    def of(cls, arr: np.ndarray) -> Array:
        dt = np.dtype(arr.dtype).newbyteorder("<") if arr.dtype.byteorder not in "|" else arr.dtype
        a = np.ascontiguousarray(arr, dtype=dt)
        return cls(data=a.tobytes(), shape=list(a.shape), dtype=a.dtype.str)

    def numpy(self) -> np.ndarray:
        """A read-only view on the bytes (no copy)."""
        return np.frombuffer(self.data, dtype=self.dtype).reshape(self.shape)


def _check_shape(name: str, arr: Array | None, shape: tuple[int, ...], dtype: str) -> None:
    if arr is None:
        return
    if tuple(arr.shape) != shape or arr.dtype != dtype:
        raise ValueError(f"{name} must be {dtype} of shape {list(shape)}, got {arr.dtype} {arr.shape}")


class Intrinsics(msgspec.Struct, kw_only=True):
    """Pinhole intrinsics of the colour image, in pixels."""

    width: ImageSide
    height: ImageSide
    fx: Pixels
    fy: Pixels
    cx: Pixels
    cy: Pixels

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if self.width <= 0 or self.height <= 0 or not all(map(math.isfinite, vals)) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"bad intrinsics {self}")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return cls(width=width, height=height, fx=fx, fy=fx, cx=width / 2, cy=height / 2)


class PalmPose(msgspec.Struct, kw_only=True):
    """The palm frame (docs/design.md, Gestures) in the camera frame (x right, y down, z forward).

    Angles in radians. `valid` is false with a `reason` when the points were degenerate; the other fields are
    then zeros and must not be used.
    """

    valid: bool
    reason: Name = ""
    quaternion: Annotated[list[Unit], msgspec.Meta(min_length=4, max_length=4)] = msgspec.field(
        default_factory=lambda: [1.0, 0.0, 0.0, 0.0])  # w, x, y, z
    roll: Radians = 0.0
    pitch: Radians = 0.0
    yaw: Radians = 0.0
    position: Vector3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])  # M, metres

    def __post_init__(self) -> None:
        if len(self.quaternion) != 4 or len(self.position) != 3:
            raise ValueError("quaternion needs 4 values and position 3")
        if self.valid and not all(map(math.isfinite, [*self.quaternion, *self.position, self.roll, self.pitch, self.yaw])):
            raise ValueError("a valid pose must be finite")


class Setpoint(msgspec.Struct, kw_only=True):
    """Continuous demand in the body frame: metres per second and radians per second (FRD: +down)."""

    forward: MetresPerSecond = 0.0
    right: MetresPerSecond = 0.0
    down: MetresPerSecond = 0.0
    yaw_rate: Radians = 0.0

    def __post_init__(self) -> None:
        if not all(map(math.isfinite, (self.forward, self.right, self.down, self.yaw_rate))):
            raise ValueError("setpoint must be finite")

    def is_zero(self) -> bool:
        return self.forward == 0.0 and self.right == 0.0 and self.down == 0.0 and self.yaw_rate == 0.0


class Outcome(msgspec.Struct, kw_only=True):
    """What became of a discrete action, as flightlink saw the autopilot answer it."""

    command_id: Id
    source: CommandSource
    action: Action
    ok: bool
    message: Text
    time: Time


# ---------------------------------------------------------------------------------------------------------
# Payloads


class Message(msgspec.Struct, kw_only=True):
    header: Header = msgspec.field(default_factory=Header)
    SCHEMA: ClassVar[str]
    MAX_BYTES: ClassVar[int] = MAX_PAYLOAD_BYTES  # a longer payload is refused before it is parsed


class Frame(Message):
    """One camera frame: colour (raw BGR or JPEG), optional aligned depth, intrinsics."""

    SCHEMA: ClassVar[str] = "Frame"
    MAX_BYTES: ClassVar[int] = 2 * MAX_ARRAY_BYTES + MAX_PAYLOAD_BYTES  # colour and depth
    source: Annotated[str, msgspec.Meta(max_length=1024)]  # a device, or a file's path
    width: ImageSide
    height: ImageSide
    color_format: ColorFormat
    color: Array | None = None  # uint8 HxWx3 BGR, when color_format is bgr8
    jpeg: memoryview | None = None  # when color_format is jpeg (a view on the payload when decoded, like Array)
    depth: Array | None = None  # uint16 HxW, depth units; 0 = unknown
    depth_scale: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.001  # metres per depth unit
    intrinsics: Intrinsics | None = None

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"bad frame size {self.width}x{self.height}")
        if self.color_format is ColorFormat.BGR8:
            if self.color is None:
                raise ValueError("bgr8 frame without colour")
            _check_shape("color", self.color, (self.height, self.width, 3), "|u1")
        elif not self.jpeg:
            raise ValueError("jpeg frame without jpeg bytes")
        _check_shape("depth", self.depth, (self.height, self.width), "<u2")
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise ValueError(f"depth_scale {self.depth_scale} must be a positive number")


class Hand(Message):
    """The operator's hand in one frame. Landmarks in MediaPipe order (see `HandLandmark`)."""

    SCHEMA: ClassVar[str] = "Hand"
    detected: bool
    handedness: Handedness = Handedness.UNKNOWN
    score: Probability = 0.0
    image_width: ImageSide = 0
    image_height: ImageSide = 0
    landmarks_px: Array | None = None  # float32 21x2: u, v in pixels
    landmarks_m: Array | None = None  # float32 21x3: camera frame, metres
    valid: Array | None = None  # bool 21: metric coordinates known for this landmark
    depth_source: DepthSource = DepthSource.NONE
    pose: PalmPose | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.score <= 1.0:
            raise ValueError(f"score {self.score} outside [0, 1]")
        _check_shape("landmarks_px", self.landmarks_px, (NUM_LANDMARKS, 2), "<f4")
        _check_shape("landmarks_m", self.landmarks_m, (NUM_LANDMARKS, 3), "<f4")
        _check_shape("valid", self.valid, (NUM_LANDMARKS,), "|b1")
        if self.detected and self.landmarks_px is None:
            raise ValueError("a detected hand needs landmarks_px")
        if self.landmarks_px is not None and not np.isfinite(self.landmarks_px.numpy()).all():
            raise ValueError("landmarks_px must be finite")
        if self.landmarks_m is not None:
            known = self.valid.numpy() if self.valid is not None else np.ones(NUM_LANDMARKS, dtype=bool)
            if not np.isfinite(self.landmarks_m.numpy()[known]).all():
                raise ValueError("landmarks_m must be finite where valid")


class Gesture(Message):
    """The gesture classifier's verdict on one `Hand`."""

    SCHEMA: ClassVar[str] = "Gesture"
    label: GestureLabel
    confidence: Probability
    probabilities: dict[GestureLabel, Probability] = {}
    hand_detected: bool = True
    handedness: Handedness = Handedness.UNKNOWN

    def __post_init__(self) -> None:
        if not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"confidence {self.confidence} outside [0, 1]")
        if any(not 0.0 <= p <= 1.0 for p in self.probabilities.values()):
            raise ValueError("probabilities outside [0, 1]")


class Command(Message):
    """What the vehicle should do now. Published at a steady rate: silence means the sender is gone.

    `setpoint` is the continuous demand; `action` a discrete one, identified by `command_id` so that a
    receiver executes it once however often it is repeated. `state` and `note` say why (e.g. "CONTROL",
    "speed 3", "hand lost").
    """

    SCHEMA: ClassVar[str] = "Command"
    source: CommandSource
    # A random id the sending process draws once at start (`new_session_id`); with `header.seq`, which rises
    # with every publication of that session, it lets a receiver refuse a replayed, repeated or reordered
    # Command without trusting the sender's clock.
    session: Id = 0
    # The `Telemetry.control_epoch` the operator last consented to (entered CONTROL, armed, took off). flightlink
    # flies a non-zero set-point or an arm/take-off only under its current epoch, which it changes at every
    # interruption (its own start, a link loss, a mode change or disarm it did not make): nothing resumes by itself.
    control_epoch: Id = 0
    action: Action = Action.NONE
    command_id: Id = 0
    setpoint: Setpoint = msgspec.field(default_factory=Setpoint)
    height: Annotated[float, msgspec.Meta(ge=0.0, le=1e4)] = 0.0  # take-off height, metres
    mode: Name = ""  # set_mode: an ArduCopter mode name
    speed: Annotated[int, msgspec.Meta(ge=1, le=MAX_SPEED_COEFFICIENT)] = 1
    state: Name = ""
    note: Name = ""

    def __post_init__(self) -> None:
        if not math.isfinite(self.height) or self.height < 0:
            raise ValueError(f"bad take-off height {self.height}")


class Telemetry(Message):
    """The vehicle as flightlink last heard it."""

    SCHEMA: ClassVar[str] = "Telemetry"
    link: LinkState
    armed: bool = False
    mode: Name = ""
    mode_number: Annotated[int, msgspec.Meta(ge=-1)] = -1
    airborne: bool = False
    has_position: bool = False
    position_ned: Vector3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity_ned: Annotated[list[MetresPerSecond], msgspec.Meta(min_length=3, max_length=3)] = msgspec.field(
        default_factory=lambda: [0.0, 0.0, 0.0])
    # the autopilot's own time of position_ned (LOCAL_POSITION_NED's time since its boot), -1 unknown: the time
    # to differentiate positions by, where the header's publication times would make speeds of the jitter
    position_time: Seconds = -1.0
    attitude: Annotated[list[Radians], msgspec.Meta(min_length=3, max_length=3)] = msgspec.field(
        default_factory=lambda: [0.0, 0.0, 0.0])  # roll, pitch, yaw in radians
    battery_voltage: Annotated[float, msgspec.Meta(ge=0.0, le=1e3)] = 0.0
    battery_remaining: Annotated[int, msgspec.Meta(ge=-1, le=127)] = -1  # percent, -1 unknown (MAVLink's int8)
    heartbeat_age: Seconds = -1.0  # seconds since the last heartbeat, -1 never
    status_text: Text = ""
    following: Name = ""  # the command source flightlink follows now
    outcomes: Annotated[list[Outcome], msgspec.Meta(max_length=32)] = []  # the latest few, newest last
    control_epoch: Id = 0  # changes at every interruption; see `Command.control_epoch`
    interruption: Name = ""  # why the epoch last changed ("link lost", "mode LOITER set by another", ...)


class ServiceStatus(Message):
    """A service's answer on its status queryable."""

    SCHEMA: ClassVar[str] = "ServiceStatus"
    service: Name
    vehicle: Name
    state: ServiceState
    pid: Id
    uptime: Annotated[float, msgspec.Meta(ge=0.0, lt=MAX_TIME)]
    received: Id = 0
    published: Id = 0
    rejected: Id = 0
    errors: Id = 0  # exceptions in the service's own handlers and loops (bugs, not bad input)
    last_error: Text = ""
    details: Annotated[dict[Name, Any], msgspec.Meta(max_length=256)] = {}


MESSAGE_TYPES: tuple[type[Message], ...] = (Frame, Hand, Gesture, Command, Telemetry, ServiceStatus)
BY_SCHEMA: dict[str, type[Message]] = {t.SCHEMA: t for t in MESSAGE_TYPES}

# ---------------------------------------------------------------------------------------------------------
# Codec

M = TypeVar("M", bound=Message)


class _PeekHeader(msgspec.Struct):
    version: Any = None


class _Peek(msgspec.Struct):
    header: _PeekHeader | None = None


_encoder = msgspec.msgpack.Encoder()
_peek = msgspec.msgpack.Decoder(_Peek)
_decoders: dict[type, msgspec.msgpack.Decoder] = {t: msgspec.msgpack.Decoder(t) for t in MESSAGE_TYPES}


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def decode(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Decode and validate one payload, or raise `MessageError` saying why (and nothing else, whatever the bytes)."""
    if len(data) > cls.MAX_BYTES:
        raise MessageError(f"{cls.SCHEMA} payload of {len(data)} bytes exceeds {cls.MAX_BYTES}")
    try:
        peek = _peek.decode(data)
        version = peek.header.version if peek.header is not None else None
        if version != SCHEMA_VERSION:
            raise SchemaVersionError(f"{cls.SCHEMA} payload has schema version {version!r}, "
                                     f"this build reads {SCHEMA_VERSION}")
        return _decoders[cls].decode(data)
    except MessageError:
        raise
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        raise MessageError(f"invalid {cls.SCHEMA}: {e}") from None
    except RecursionError:
        # msgspec descends one level of Python recursion per nesting level, even to skip an unknown field
        raise MessageError(f"{cls.SCHEMA} payload nested deeper than the decoder's limit") from None
    except Exception as e:  # anything else a hostile payload provokes is still a refusal, never a crash
        raise MessageError(f"undecodable {cls.SCHEMA}: {type(e).__name__}: {e}") from None


def to_builtins(msg: Message, max_array: int = 256) -> Any:
    """A JSON-friendly view: small arrays become nested lists, larger ones and bytes a summary."""

    def enc_hook(obj: Any) -> Any:
        raise TypeError(type(obj))

    def conv(o: Any) -> Any:
        if isinstance(o, Array):
            if math.prod(o.shape) <= max_array:
                return o.numpy().tolist()
            return {"shape": o.shape, "dtype": o.dtype, "bytes": len(o.data)}
        if isinstance(o, bytes | bytearray):
            return f"<{len(o)} bytes>"
        if isinstance(o, msgspec.Struct):
            return {f: conv(getattr(o, f)) for f in o.__struct_fields__}
        if isinstance(o, dict):
            return {str(k): conv(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [conv(v) for v in o]
        if isinstance(o, enum.Enum):
            return o.value
        return o

    return msgspec.to_builtins(conv(msg), enc_hook=enc_hook)


def json_schema(cls: type[Message]) -> dict[str, Any]:
    return msgspec.json.schema(cls)
