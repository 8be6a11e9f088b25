"""The Foxglove relay's core: OmniRace's messages as Foxglove's own message types, so that the Foxglove app's
built-in Image, 3D, Plot, Map, State Transitions and Raw Message panels show a flight without an extension.

Pure: the SDK's message classes (plain data, `foxglove.messages`) and numpy, no zenoh, no OpenCV, no server;
time comes in as an argument (`now`, seconds on any steady clock: the receiver's monotonic clock live, the log
time in an export), so the live relay (`services/foxglove/main.py`) and the exporter of recordings
(`tools/export.py`) give the same channels for the same messages.

Frames of reference (every one right-handed; docs/design.md, Messages, for ours):
- `world`: east, north, up (ENU) from the autopilot's home, Foxglove's 3-D convention (z up), made from
  Telemetry's north-east-down position;
- `base_link`: the vehicle, forward, left, up (FLU), from Telemetry's roll, pitch, yaw of its FRD body;
- `camera`: the optical frame, x right, y down, z forward (Hand's metric landmarks and palm pose);
- `palm`: the palm frame of docs/design.md, Gestures (X wrist to knuckles centre, Z the back of the hand).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from foxglove.messages import (
    CameraCalibration,
    Color,
    CompressedImage,
    FrameTransform,
    FrameTransforms,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    LocationFix,
    LocationFixPositionCovarianceType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextAnnotation,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from common.geometry import matrix_to_quaternion, rpy_to_matrix
from common.imaging import fit_width
from common.keys import Service, Stream
from common.messages import (
    Action,
    Command,
    CommandSource,
    Frame,
    Gesture,
    GestureLabel,
    Hand,
    HandLandmark,
    LinkState,
    Telemetry,
)

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius: the flat-earth offset of a local position from its origin
PATH_POINTS = 10_000  # poses kept of the flown path (the oldest go first): a 10-gate race is about 1,700
PATH_STEP_M = 0.05  # a pose is added when the vehicle has moved this far from the last one
PATH_PERIOD_S = 0.5  # the path is published at most this often (each message carries the whole path)
HEALTH_PERIOD_S = 1.0
TRACK_PERIOD_S = 2.0  # the track is repeated for viewers that join later (a live client gets no history)
RATE_WINDOW_S = 2.0  # a stream's rate is its messages in this window
GESTURE_FONT_PX = 20.0


class Topic(enum.StrEnum):
    """The Foxglove channels (a command source's demand is `command_topic(source)`)."""

    IMAGE = "/camera/image"  # foxglove.CompressedImage
    CALIBRATION = "/camera/calibration"  # foxglove.CameraCalibration, when frames carry intrinsics
    HAND = "/camera/hand"  # foxglove.ImageAnnotations: the landmarks and the bones
    GESTURE = "/camera/gesture"  # foxglove.ImageAnnotations: the gesture's label and confidence
    PALM = "/hand/palm"  # foxglove.FrameTransforms: camera -> palm
    VEHICLE_TF = "/vehicle/tf"  # foxglove.FrameTransforms: world -> base_link
    PATH = "/vehicle/path"  # foxglove.PosesInFrame: the flown path in world
    FIX = "/vehicle/fix"  # foxglove.LocationFix, when the home's geodetic position is known
    VEHICLE = "/vehicle/state"  # JSON: link, mode, armed, velocity, altitude...
    TRACK = "/track"  # foxglove.SceneUpdate: the race gates, numbered
    ARBITER = "/arbiter"  # JSON: the arbiter's state and why
    HEALTH = "/health"  # JSON: each stream's rate and age, each service's liveliness


class FrameId(enum.StrEnum):
    WORLD = "world"
    BASE_LINK = "base_link"
    CAMERA = "camera"
    PALM = "palm"


def command_topic(source: CommandSource) -> str:
    """The channel of one command source's demand (JSON)."""
    return f"/command/{CommandSource(source).value}"


# MediaPipe's hand skeleton: the thumb and each finger from its base, and the palm's outline.
L = HandLandmark
HAND_BONES: tuple[tuple[HandLandmark, HandLandmark], ...] = (
    (L.WRIST, L.THUMB_CMC), (L.THUMB_CMC, L.THUMB_MCP), (L.THUMB_MCP, L.THUMB_IP), (L.THUMB_IP, L.THUMB_TIP),
    *((L(base + j), L(base + j + 1)) for base in (L.INDEX_MCP, L.MIDDLE_MCP, L.RING_MCP, L.PINKY_MCP)
      for j in range(3)),
    (L.WRIST, L.INDEX_MCP), (L.INDEX_MCP, L.MIDDLE_MCP), (L.MIDDLE_MCP, L.RING_MCP), (L.RING_MCP, L.PINKY_MCP),
    (L.WRIST, L.PINKY_MCP),
)
del L

# NED -> ENU swaps north and east and turns down into up; FRD -> FLU turns right and down into left and up.
NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])

LANDMARK_COLOUR = Color(r=1.0, g=0.35, b=0.3, a=1.0)
BONE_COLOUR = Color(r=0.24, g=0.86, b=0.52, a=1.0)
TEXT_COLOUR = Color(r=1.0, g=1.0, b=1.0, a=1.0)
TEXT_BACKGROUND = Color(r=0.0, g=0.0, b=0.0, a=0.6)
GATE_COLOUR = Color(r=1.0, g=0.55, b=0.1, a=1.0)

Output = tuple[str, Any]  # (topic, a foxglove message, or a dict for a JSON channel)


class GateShape(Protocol):
    """What the relay needs of a race gate (the track model's `Gate`)."""

    position_ned: tuple[float, float, float]
    height: float

    def corners(self) -> np.ndarray: ...


@dataclass(frozen=True)
class Origin:
    """The geodetic position of the autopilot's home (where its local NED position is zero)."""

    latitude: float
    longitude: float
    altitude: float

    def __post_init__(self) -> None:
        if not (-90.0 <= self.latitude <= 90.0 and -180.0 <= self.longitude <= 180.0
                and math.isfinite(self.altitude) and abs(self.altitude) < 1e5):
            raise ValueError(f"origin {self.latitude}, {self.longitude}, {self.altitude}: latitude -90..90, "
                             "longitude -180..180 and a finite altitude in metres")

    @classmethod
    def parse(cls, text: str) -> Origin:
        """'LAT,LON,ALT' (degrees, degrees, metres above sea level)."""
        parts = text.split(",")
        if len(parts) != 3:
            raise ValueError(f"origin {text!r}: expected LAT,LON,ALT")
        try:
            lat, lon, alt = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"origin {text!r}: expected three numbers LAT,LON,ALT") from None
        return cls(lat, lon, alt)

    def locate(self, position_ned: Sequence[float]) -> tuple[float, float, float]:
        """(latitude, longitude, altitude) of a local position, flat-earth: exact enough within kilometres."""
        n, e, d = position_ned
        lat = self.latitude + math.degrees(n / EARTH_RADIUS_M)
        lon = self.longitude + math.degrees(e / (EARTH_RADIUS_M * max(1e-9, math.cos(math.radians(self.latitude)))))
        return lat, lon, self.altitude - d


# ---------------------------------------------------------------------------------------------------------
# JSON channels: their JSON Schemas (what the app's Plot and State Transitions panels offer as paths)

_NUMBER = {"type": "number"}
_STRING = {"type": "string"}


def _object(title: str | None, properties: dict[str, Any], description: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": properties, "required": sorted(properties),
                           "additionalProperties": False}
    if title:
        out = {"title": title, **out}
    if description:
        out["description"] = description
    return out


def _vector(names: Iterable[str], unit: str) -> dict[str, Any]:
    return _object(None, {n: {"type": "number", "description": unit} for n in names})


DEMAND_SCHEMA = _object("omnirace.Demand", {
    "source": {"type": "string", "enum": [s.value for s in CommandSource]},
    "state": _STRING,
    "note": _STRING,
    "action": {"type": "string", "enum": [a.value for a in Action]},
    "command_id": {"type": "integer", "minimum": 0},
    "speed": {"type": "integer", "minimum": 1},
    "setpoint": _object(None, {"forward": {"type": "number", "description": "m/s"},
                               "right": {"type": "number", "description": "m/s"},
                               "down": {"type": "number", "description": "m/s"},
                               "yaw_rate": {"type": "number", "description": "rad/s"}}),
    # an id of 62 bits does not survive a JavaScript number: the app would round it
    "control_epoch": _STRING,
}, "A command source's demand: the body-frame velocity set-point, the discrete action and why")

VEHICLE_SCHEMA = _object("omnirace.VehicleState", {
    "link": {"type": "string", "enum": [s.value for s in LinkState]},
    "mode": _STRING,
    "armed": {"type": "boolean"},
    "airborne": {"type": "boolean"},
    "has_position": {"type": "boolean"},
    "position": _vector(("north", "east", "down"), "m from home"),
    "altitude_m": _NUMBER,
    "velocity": _vector(("north", "east", "down"), "m/s"),
    "speed_ms": _NUMBER,
    "ground_speed_ms": _NUMBER,
    "climb_ms": _NUMBER,
    "attitude_deg": _vector(("roll", "pitch", "yaw"), "degrees"),
    "battery_v": _NUMBER,
    "battery_pct": {"type": "integer", "description": "-1 unknown"},
    "heartbeat_age_s": {"type": "number", "description": "-1 never heard"},
    "following": _STRING,
    "control_epoch": _STRING,
    "interruption": _STRING,
    "status_text": _STRING,
}, "The vehicle as flightlink last heard it")

ARBITER_SCHEMA = _object("omnirace.ArbiterState", {
    "state": _STRING,
    "note": _STRING,
    "speed": {"type": "integer", "minimum": 1},
    "action": {"type": "string", "enum": [a.value for a in Action]},
    "since_s": {"type": "number", "description": "seconds in this state"},
    "changes": {"type": "integer", "minimum": 0, "description": "state changes seen"},
}, "The arbiter's state (disarmed, armed, taking_off, flying, control, landing) and why")

_STREAM_HEALTH = _object(None, {"hz": {"type": "number", "description": f"messages a second over {RATE_WINDOW_S:g} s"},
                                "age_s": {"type": "number", "description": "since the last one; -1 never"}})
HEALTH_SCHEMA = _object("omnirace.Health", {
    "streams": _object(None, {s.value: _STREAM_HEALTH for s in Stream}),
    "services": {"type": "object", "description": "liveliness: alive, gone, or unknown (a recording has none)",
                 "additionalProperties": {"type": "string", "enum": ["alive", "gone", "unknown"]}},
}, "Every stream's rate and age (live, frames count only while a client shows the image: the relay subscribes "
   "to them only then), every service's liveliness")

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    **{command_topic(s): DEMAND_SCHEMA for s in CommandSource},
    Topic.VEHICLE: VEHICLE_SCHEMA,
    Topic.ARBITER: ARBITER_SCHEMA,
    Topic.HEALTH: HEALTH_SCHEMA,
}
FOXGLOVE_TYPES: dict[str, type] = {
    Topic.IMAGE: CompressedImage,
    Topic.CALIBRATION: CameraCalibration,
    Topic.HAND: ImageAnnotations,
    Topic.GESTURE: ImageAnnotations,
    Topic.PALM: FrameTransforms,
    Topic.VEHICLE_TF: FrameTransforms,
    Topic.PATH: PosesInFrame,
    Topic.FIX: LocationFix,
    Topic.TRACK: SceneUpdate,
}
TOPICS: tuple[str, ...] = (*FOXGLOVE_TYPES, *JSON_SCHEMAS)


# ---------------------------------------------------------------------------------------------------------
# Conversions


def stamp(t: float) -> Timestamp | None:
    """A message time (wall-clock seconds) as Foxglove's; None for an undated one."""
    return Timestamp.from_epoch_secs(t) if t > 0 else None


def quaternion(r: np.ndarray) -> Quaternion:
    w, x, y, z = matrix_to_quaternion(r)
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def enu(position_ned: Sequence[float]) -> np.ndarray:
    return NED_TO_ENU @ np.asarray(position_ned, dtype=np.float64)


def body_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """base_link (FLU) in world (ENU), from the aerospace angles of the FRD body in NED."""
    return NED_TO_ENU @ rpy_to_matrix(roll, pitch, yaw) @ FRD_TO_FLU


def vehicle_pose(tele: Telemetry) -> tuple[np.ndarray, np.ndarray]:
    """(translation, rotation) of base_link in world."""
    return enu(tele.position_ned), body_rotation(*tele.attitude)


def _r(v: float, nd: int = 4) -> float:
    return round(float(v), nd)


def _clip_text(text: str, n: int = 256) -> str:
    return text[:n]


class ImagePacer:
    """Which frames become images, at most `hz` a second on average (0 = every frame): a deadline that advances by
    the period, with a quarter period's slack, so frames at 30 fps give 15 images a second at 15 Hz despite their
    jitter, and an idle spell never lets a burst through."""

    def __init__(self, hz: float):
        self.period = 1.0 / hz if hz > 0 else 0.0
        self.due = -math.inf

    def take(self, now: float) -> bool:
        """Whether the frame received `now` becomes an image (if so, counted as one)."""
        if self.period == 0.0:
            return True
        if now < self.due:
            return False
        self.due = max(self.due + self.period, now + self.period * 0.75)
        return True


# ---------------------------------------------------------------------------------------------------------
# The mapper


@dataclass
class _Rate:
    times: deque[float] = field(default_factory=deque)
    last: float = -math.inf

    def tick(self, now: float) -> None:
        self.times.append(now)
        self.last = now
        self.trim(now)

    def trim(self, now: float) -> None:
        while self.times and self.times[0] < now - RATE_WINDOW_S:
            self.times.popleft()

    def view(self, now: float) -> dict[str, float]:
        self.trim(now)
        return {"hz": _r(len(self.times) / RATE_WINDOW_S, 2),
                "age_s": _r(now - self.last, 3) if math.isfinite(self.last) else -1.0}


class Relay:
    """Our messages in, Foxglove messages out. Each `on_*` returns the outputs it made at once; `tick(now)` the
    periodic ones (the path, the health, the track) when they are due. Not thread-safe: the caller serialises.

    `image_width`: images are made no wider than this (0 = as captured); the hand's annotations are scaled to
    the same size (`common.imaging.fit_width`), so they land on the landmarks of the image they go with.
    `services`, `services_state`: the services the health lists from the start, and as what (the live relay: the
    pipeline's, gone until their liveliness says otherwise; a recording has no liveliness).
    """

    def __init__(self, *, image_width: int = 0, gates: Sequence[GateShape] = (), origin: Origin | None = None,
                 path_points: int = PATH_POINTS, path_step_m: float = PATH_STEP_M,
                 path_period_s: float = PATH_PERIOD_S, health_period_s: float = HEALTH_PERIOD_S,
                 track_period_s: float = TRACK_PERIOD_S, services: Iterable[str] = (), services_state: str = "unknown"):
        self.image_width = image_width
        self.gates = tuple(gates)
        self.origin = origin
        self.path: deque[Pose] = deque(maxlen=path_points)
        self.path_step_m = path_step_m
        self.path_period_s = path_period_s
        self.health_period_s = health_period_s
        self.track_period_s = track_period_s
        self._last_path_point: np.ndarray | None = None
        self._path_changed = False
        self._path_at = -math.inf
        self._health_at = -math.inf
        self._track_at = -math.inf
        self._stamp = 0.0  # the newest message time seen: the periodic outputs are dated with it
        self.rates = {s: _Rate() for s in Stream}
        # the services the health lists from the start (`services_state` until their liveliness is heard); any
        # other joins the list when it is
        self.services: dict[str, str] = dict.fromkeys(services, services_state)
        self._arbiter: tuple[str, float] | None = None  # state, since (now)
        self._arbiter_changes = 0

    def _seen(self, stream: Stream, now: float, t: float) -> None:
        self.rates[stream].tick(now)
        self._stamp = max(self._stamp, t)

    # --- the camera
    def frame_seen(self, frame: Frame, now: float) -> None:
        """Every frame received counts for the health, whether or not an image is made of it."""
        self._seen(Stream.FRAME, now, frame.header.capture_time)

    def image_size(self, width: int, height: int) -> tuple[int, int]:
        return fit_width(width, height, self.image_width)

    def image(self, frame: Frame, jpeg: bytes, width: int, height: int) -> list[Output]:
        """A frame's image, made by the shell (`common.imaging.ImageMaker`) at `image_size`."""
        t = stamp(frame.header.capture_time)
        out: list[Output] = [(Topic.IMAGE, CompressedImage(timestamp=t, frame_id=FrameId.CAMERA, data=jpeg,
                                                           format="jpeg"))]
        k = frame.intrinsics
        if k is not None:
            sx, sy = width / k.width, height / k.height
            fx, fy, cx, cy = k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy
            out.append((Topic.CALIBRATION, CameraCalibration(
                timestamp=t, frame_id=FrameId.CAMERA, width=width, height=height, distortion_model="plumb_bob",
                D=[0.0] * 5, K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])))
        return out

    # --- the hand
    def hand(self, hand: Hand, now: float) -> list[Output]:
        self._seen(Stream.HAND, now, hand.header.capture_time)
        t = stamp(hand.header.capture_time)
        out: list[Output] = [(Topic.HAND, self.hand_annotations(hand))]
        if hand.detected and hand.pose is not None and hand.pose.valid:
            w, x, y, z = hand.pose.quaternion
            px, py, pz = hand.pose.position
            out.append((Topic.PALM, FrameTransforms(transforms=[FrameTransform(
                timestamp=t, parent_frame_id=FrameId.CAMERA, child_frame_id=FrameId.PALM,
                translation=Vector3(x=px, y=py, z=pz), rotation=Quaternion(x=x, y=y, z=z, w=w))])))
        return out

    def landmark_points(self, hand: Hand) -> np.ndarray | None:
        """The landmarks in the pixels of the image made of the hand's frame (21, 2), or None."""
        if not hand.detected or hand.landmarks_px is None:
            return None
        px = hand.landmarks_px.numpy().astype(np.float64)
        if hand.image_width > 0 and hand.image_height > 0:
            w, h = self.image_size(hand.image_width, hand.image_height)
            px = px * np.array([w / hand.image_width, h / hand.image_height])
        return px

    def hand_annotations(self, hand: Hand) -> ImageAnnotations:
        """The landmarks and the bones; an empty set for no hand (which clears the last one off the image)."""
        t = stamp(hand.header.capture_time)
        px = self.landmark_points(hand)
        if px is None:
            return ImageAnnotations(timestamp=t)
        points = [Point2(x=float(u), y=float(v)) for u, v in px]
        bones = [points[i] for a, b in HAND_BONES for i in (a, b)]
        return ImageAnnotations(timestamp=t, points=[
            PointsAnnotation(timestamp=t, type=PointsAnnotationType.LineList, points=bones, outline_color=BONE_COLOUR,
                             thickness=2.0),
            PointsAnnotation(timestamp=t, type=PointsAnnotationType.Points, points=points,
                             outline_color=LANDMARK_COLOUR, fill_color=LANDMARK_COLOUR, thickness=5.0),
        ])

    def gesture(self, gesture: Gesture, now: float) -> list[Output]:
        self._seen(Stream.GESTURE, now, gesture.header.capture_time)
        t = stamp(gesture.header.capture_time)
        text = gesture_text(gesture)
        return [(Topic.GESTURE, ImageAnnotations(timestamp=t, texts=[TextAnnotation(
            timestamp=t, position=Point2(x=8.0, y=8.0 + GESTURE_FONT_PX), text=text, font_size=GESTURE_FONT_PX,
            text_color=TEXT_COLOUR, background_color=TEXT_BACKGROUND)]))]

    # --- the vehicle
    def telemetry(self, tele: Telemetry, now: float) -> list[Output]:
        self._seen(Stream.TELEMETRY, now, tele.header.capture_time)
        t = stamp(tele.header.capture_time)
        out: list[Output] = [(Topic.VEHICLE, vehicle_state(tele))]
        if not tele.has_position:
            return out
        translation, rotation = vehicle_pose(tele)
        q = quaternion(rotation)
        out.append((Topic.VEHICLE_TF, FrameTransforms(transforms=[FrameTransform(
            timestamp=t, parent_frame_id=FrameId.WORLD, child_frame_id=FrameId.BASE_LINK,
            translation=Vector3(x=float(translation[0]), y=float(translation[1]), z=float(translation[2])),
            rotation=q)])))
        if self._last_path_point is None or np.linalg.norm(translation - self._last_path_point) >= self.path_step_m:
            self._last_path_point = translation
            self.path.append(Pose(position=Vector3(x=float(translation[0]), y=float(translation[1]),
                                                   z=float(translation[2])), orientation=q))
            self._path_changed = True
        if self.origin is not None:
            lat, lon, alt = self.origin.locate(tele.position_ned)
            out.append((Topic.FIX, LocationFix(
                timestamp=t, frame_id=FrameId.BASE_LINK, latitude=lat, longitude=lon, altitude=alt,
                position_covariance=[0.0] * 9, position_covariance_type=LocationFixPositionCovarianceType.Unknown)))
        return out

    # --- commands
    def command(self, cmd: Command, now: float) -> list[Output]:
        self._seen(Stream.COMMAND, now, cmd.header.capture_time)
        out: list[Output] = [(command_topic(cmd.source), demand(cmd))]
        if cmd.source is CommandSource.ARBITER:
            if self._arbiter is None or self._arbiter[0] != cmd.state:
                if self._arbiter is not None:
                    self._arbiter_changes += 1
                self._arbiter = (cmd.state, now)
            out.append((Topic.ARBITER, {"state": cmd.state, "note": _clip_text(cmd.note), "speed": cmd.speed,
                                        "action": cmd.action.value, "since_s": _r(now - self._arbiter[1], 3),
                                        "changes": self._arbiter_changes}))
        return out

    # --- services
    def alive(self, service: str, alive: bool) -> None:
        self.services[service] = "alive" if alive else "gone"

    def health(self, now: float) -> dict[str, Any]:
        order = {s.value: i for i, s in enumerate(Service)}
        return {"streams": {s.value: r.view(now) for s, r in self.rates.items()},
                "services": {k: self.services[k] for k in sorted(self.services, key=lambda n: (order.get(n, 99), n))}}

    # --- periodic
    def track(self) -> SceneUpdate:
        """The gates, each an outline at its opening with its number above it, in world."""
        t = stamp(self._stamp)
        entities = []
        for i, gate in enumerate(self.gates, start=1):
            corners = [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in (enu(c) for c in gate.corners())]
            top = enu(gate.position_ned) + np.array([0.0, 0.0, gate.height / 2 + 0.4])
            entities.append(SceneEntity(
                timestamp=t, frame_id=FrameId.WORLD, id=f"gate-{i}",
                lines=[LinePrimitive(type=LinePrimitiveLineType.LineLoop, thickness=0.08, points=corners,
                                     color=GATE_COLOUR)],
                texts=[TextPrimitive(pose=Pose(position=Vector3(x=float(top[0]), y=float(top[1]), z=float(top[2])),
                                               orientation=Quaternion(w=1.0)),
                                     billboard=True, font_size=0.6, color=GATE_COLOUR, text=str(i))]))
        return SceneUpdate(entities=entities)

    def path_message(self) -> PosesInFrame:
        return PosesInFrame(timestamp=stamp(self._stamp), frame_id=FrameId.WORLD, poses=list(self.path))

    def tick(self, now: float) -> list[Output]:
        out: list[Output] = []
        if self.gates and now - self._track_at >= self.track_period_s:
            self._track_at = now
            out.append((Topic.TRACK, self.track()))
        if self._path_changed and now - self._path_at >= self.path_period_s:
            self._path_at = now
            self._path_changed = False
            out.append((Topic.PATH, self.path_message()))
        if now - self._health_at >= self.health_period_s:
            self._health_at = now
            out.append((Topic.HEALTH, self.health(now)))
        return out


    def finish(self, now: float) -> list[Output]:
        """What is still held back at the end (an export's last stretch of path, its last health)."""
        self._path_at = self._health_at = -math.inf
        return [(topic, msg) for topic, msg in self.tick(now) if topic is not Topic.TRACK]


def gesture_text(g: Gesture) -> str:
    if not g.hand_detected:
        return "no hand"
    label = "no gesture" if g.label is GestureLabel.NONE else g.label.value
    return f"{label} {g.confidence:.2f} ({g.handedness.value})"


def demand(cmd: Command) -> dict[str, Any]:
    sp = cmd.setpoint
    return {"source": cmd.source.value, "state": cmd.state, "note": _clip_text(cmd.note), "action": cmd.action.value,
            "command_id": cmd.command_id, "speed": cmd.speed,
            "setpoint": {"forward": sp.forward, "right": sp.right, "down": sp.down, "yaw_rate": sp.yaw_rate},
            "control_epoch": str(cmd.control_epoch)}


def vehicle_state(t: Telemetry) -> dict[str, Any]:
    n, e, d = t.position_ned
    vn, ve, vd = t.velocity_ned
    roll, pitch, yaw = t.attitude
    return {
        "link": t.link.value, "mode": t.mode, "armed": t.armed, "airborne": t.airborne,
        "has_position": t.has_position,
        "position": {"north": n, "east": e, "down": d}, "altitude_m": -d,
        "velocity": {"north": vn, "east": ve, "down": vd},
        "speed_ms": _r(math.sqrt(vn * vn + ve * ve + vd * vd)), "ground_speed_ms": _r(math.hypot(vn, ve)),
        "climb_ms": -vd,
        "attitude_deg": {"roll": _r(math.degrees(roll), 3), "pitch": _r(math.degrees(pitch), 3),
                         "yaw": _r(math.degrees(yaw), 3)},
        "battery_v": t.battery_voltage, "battery_pct": t.battery_remaining, "heartbeat_age_s": t.heartbeat_age,
        "following": t.following, "control_epoch": str(t.control_epoch), "interruption": t.interruption,
        "status_text": _clip_text(t.status_text),
    }
