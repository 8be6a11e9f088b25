"""The dashboard's pure core: typed messages in, the JSON the page shows out, and what goes to each page when.

No web server and no bus here. `DashboardState` is fed Frame, Hand, Gesture, Command, Telemetry, ServiceStatus
and liveliness events on an injected monotonic clock and builds `view()`, a JSON-ready dict. `ClientFeed` decides,
per connected page, when the next state update and the next camera image may go (a cap on each, and an image only
after the page acknowledged the previous one, so a slow link gets fewer images instead of a queue).
`ConsoleRequests` builds the operator console's HOVER and LAND Commands and matches flightlink's answer.

The arbiter's grammar progress is shown when its status details carry a `grammar` entry of this shape:
`{"sequence": ["okay"], "next": {"two": "land"}, "cooldown_s": 0.4, "window_s": 1.2, "holding": {"label":
"two", "held_s": 0.1, "hold_s": 0.4, "counted": false}, "rules": [["okay → two", "land"]]}` (the gestures counted
so far of a sequence that is half done, what each next gesture would do, the cooldown and the sequence's window
left, the gesture held now, and the rules of the arbiter's state); the times left count down between two
status replies. A race track, when one is loaded, is drawn with its gates numbered in race order.
"""

from __future__ import annotations

import math
import secrets
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.geometry import quaternion_to_matrix
from common.keys import Service
from common.messages import (
    Action,
    Command,
    CommandSource,
    Frame,
    Gesture,
    Hand,
    HandLandmark,
    Header,
    Outcome,
    ServiceState,
    ServiceStatus,
    Telemetry,
)
from common.track import Track

STAGE = Service.DASHBOARD.value
# The console's repeat rate while it waits for an answer, like `omnirace command`: each publication is fresh
# (flightlink drops a Command older than a quarter second) and silence after the answer hands the vehicle back.
COMMAND_RATE_HZ = 20.0
REPEAT_SLACK = 0.8  # a caller ticking at the rate with some jitter still sends at every tick
CONSOLE_ACTIONS = (Action.HOVER, Action.LAND)
NEEDS_CONFIRMATION = frozenset({Action.LAND})
OUTCOMES_KEPT = 8
NOTES_KEPT = 6
ANSWERS_KEPT = 6
RATE_WINDOW_S = 3.0
RATE_BASE_S = 0.9  # a service's rates span at least this long, however often its status is asked for
SILENT_AFTER_S = 1.0  # a stream with nothing newer than this shows 0 Hz, not the rate it last had
REFRESH_S = 1.0  # the longest a page goes without a state update
ACK_TIMEOUT_S = 2.0  # an image the page never acknowledged (lost, a page asleep) stops holding the next back
AXIS_OF_PALM = 0.8  # palm axes drawn this long relative to the palm's size in the image
COMMAND_TIMEOUT_S = 5.0  # defaults of the service's settings
IMAGE_HZ = 10.0
TRAJECTORY_POINTS = 3000
TRAJECTORY_STEP_M = 0.05  # closer points add nothing to a top-down track drawn at metre scale
PALM_POINTS = (HandLandmark.WRIST, HandLandmark.INDEX_MCP, HandLandmark.PINKY_MCP)  # the points the pose uses


def _r(v: float | None, digits: int = 3) -> float | None:
    """A float the page can take: rounded, and None for an unknown or non-finite value."""
    if v is None or not math.isfinite(v):
        return None
    return round(float(v), digits)


def jsonable(v: Any, depth: int = 0) -> Any:
    """Anything from a status reply made fit for JSON: non-finite floats become None, depth and size bounded."""
    if depth > 6:
        return None
    if isinstance(v, bool) or v is None or isinstance(v, int | str):
        return v
    if isinstance(v, float):
        return _r(v, 4)
    if isinstance(v, dict):
        return {str(k): jsonable(x, depth + 1) for k, x in list(v.items())[:64]}
    if isinstance(v, list | tuple):
        return [jsonable(x, depth + 1) for x in list(v)[:64]]
    return str(v)


class StreamRate:
    """Messages a second on one stream over the last RATE_WINDOW_S, as this process receives them; 0 once the
    stream falls silent."""

    def __init__(self) -> None:
        self.times: deque[float] = deque(maxlen=1024)

    def tick(self, now: float) -> None:
        self.times.append(now)

    def hz(self, now: float) -> float:
        times = self.times
        while times and now - times[0] > RATE_WINDOW_S:
            times.popleft()
        if len(times) < 2 or now - times[-1] > SILENT_AFTER_S or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])


@dataclass
class ServiceHealth:
    """One service as the dashboard knows it: liveliness (None: never seen) and its last status reply."""

    name: str
    alive: bool | None = None
    changed_at: float = -math.inf
    status: ServiceStatus | None = None
    status_at: float = -math.inf
    rx_hz: float | None = None
    tx_hz: float | None = None
    base: ServiceStatus | None = None  # the reply the rates are counted from, and when it came
    base_at: float = -math.inf

    def on_status(self, status: ServiceStatus, now: float) -> None:
        base, base_at = self.base, self.base_at
        if base is None or base.pid != status.pid:  # first reply, or a restarted process: no rate until later
            self.rx_hz = self.tx_hz = None
            self.base, self.base_at = status, now
        elif now - base_at >= RATE_BASE_S:
            dt = now - base_at
            self.rx_hz = max(0.0, (status.received - base.received) / dt)
            self.tx_hz = max(0.0, (status.published - base.published) / dt)
            self.base, self.base_at = status, now
        self.status, self.status_at = status, now

    @property
    def health(self) -> str:
        """gone (red), absent (never seen), degraded, starting, stopping or ok."""
        if self.alive is False:
            return "gone"
        if self.alive is None and self.status is None:
            return "absent"
        if self.status is None:
            return "ok"
        return {ServiceState.DEGRADED: "degraded", ServiceState.STARTING: "starting",
                ServiceState.STOPPING: "stopping"}.get(self.status.state, "ok")

    def view(self, now: float) -> dict[str, Any]:
        s = self.status
        out: dict[str, Any] = {"name": self.name, "alive": self.alive, "health": self.health,
                               "since_s": _r(now - self.changed_at, 1) if self.changed_at > -math.inf else None}
        if s is not None:
            summary = s.details.get("summary", "")
            out.update(state=s.state.value, pid=s.pid, uptime_s=_r(s.uptime, 1), received=s.received,
                       published=s.published, rejected=s.rejected, errors=s.errors, last_error=s.last_error,
                       rx_hz=_r(self.rx_hz, 1), tx_hz=_r(self.tx_hz, 1), status_age_s=_r(now - self.status_at, 1),
                       summary=summary if isinstance(summary, str) else "")
        return out


def track_view(track: Track) -> dict[str, Any]:
    """A track's gates as the top-down view draws them: number (race order), centre and the two ends of the
    opening (north, east), the direction of flight and the opening's size."""
    gates = []
    for i, g in enumerate(track.gates, start=1):
        n, e, d = g.position_ned
        half = g.across * g.width / 2.0
        gates.append({"number": i, "centre": [_r(n, 2), _r(e, 2)], "down": _r(d, 2), "yaw_deg": _r(g.yaw_deg, 1),
                      "width": _r(g.width, 2), "height": _r(g.height, 2),
                      "ends": [[_r(n - half[0], 2), _r(e - half[1], 2)], [_r(n + half[0], 2), _r(e + half[1], 2)]]})
    return {"name": track.name, "description": track.description, "gates": gates}


def palm_overlay(hand: Hand) -> dict[str, Any] | None:
    """Where to draw the palm's axes: the centre of the palm points in the image and each axis's end there.

    The axes are the palm frame's X, Y, Z (the columns of its rotation, camera frame: x right, y down), drawn as
    their image-plane components from the palm's centre, scaled to the palm's size in the image; no intrinsics
    are needed, so it works for hands without a camera frame too.
    """
    if hand.landmarks_px is None or hand.pose is None or not hand.pose.valid:
        return None
    px = hand.landmarks_px.numpy().astype(np.float64)
    a, b, c = (px[i] for i in PALM_POINTS)
    centre = (a + b + c) / 3.0
    size = (np.linalg.norm(b - a) + np.linalg.norm(c - a)) / 2.0
    if not (np.isfinite(centre).all() and math.isfinite(size)) or size <= 0:
        return None
    rot = quaternion_to_matrix(np.asarray(hand.pose.quaternion, dtype=np.float64))
    length = AXIS_OF_PALM * size
    axes = [[_r(centre[0] + rot[0, k] * length, 1), _r(centre[1] + rot[1, k] * length, 1)] for k in range(3)]
    return {"centre": [_r(centre[0], 1), _r(centre[1], 1)], "axes": axes}


class Trajectory:
    """The vehicle's top-down track (north, east), bounded; points get a running index so a page can take only
    the ones it has not had yet."""

    def __init__(self, max_points: int, min_step_m: float):
        self.points: deque[tuple[float, float]] = deque(maxlen=max_points)
        self.min_step_m = min_step_m
        self.total = 0  # points ever added: the index after the newest

    def add(self, north: float, east: float) -> bool:
        if self.points:
            n0, e0 = self.points[-1]
            if math.hypot(north - n0, east - e0) < self.min_step_m:
                return False
        self.points.append((north, east))
        self.total += 1
        return True

    @property
    def first(self) -> int:
        return self.total - len(self.points)

    def since(self, cursor: int) -> tuple[list[list[float | None]], int, bool]:
        """(points after `cursor`, the new cursor, whether the page must drop what it has: its cursor is older
        than the oldest point kept, or from before a restart of this process)."""
        reset = cursor < self.first or cursor > self.total
        start = self.first if reset else cursor
        pts = list(self.points)[start - self.first:]
        return [[_r(n, 2), _r(e, 2)] for n, e in pts], self.total, reset


@dataclass
class ConsoleAnswer:
    action: Action
    command_id: int
    ok: bool
    message: str
    at: float  # wall clock

    def view(self) -> dict[str, Any]:
        return {"action": self.action.value, "command_id": self.command_id, "ok": self.ok, "message": self.message,
                "at": _r(self.at, 3)}


@dataclass
class _Request:
    action: Action
    command_id: int
    since: float  # monotonic
    epoch: int
    last_sent: float = -math.inf


class ConsoleRequests:
    """The page's HOVER and LAND: a console Command source of its own (CONSOLE, one session per process, a rising
    seq and a fresh header on every publication), repeated with the same command_id until flightlink's Outcome
    for it arrives in Telemetry, or `timeout_s` passes. One request at a time; LAND needs the operator's
    confirmation. Each request is an explicit act of the operator, so it adopts flightlink's current control
    epoch, as `omnirace command` does."""

    def __init__(self, timeout_s: float = COMMAND_TIMEOUT_S, *, clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time, session: int | None = None, first_command_id: int | None = None):
        self.timeout_s = timeout_s
        self.clock = clock
        self.wall = wall
        self.session = session if session is not None else secrets.randbits(62) | 1
        self._next_id = first_command_id if first_command_id is not None else secrets.randbelow(2**30) + 1
        self.seq = 0
        self.epoch = 0
        self.pending: _Request | None = None
        self.answers: deque[ConsoleAnswer] = deque(maxlen=ANSWERS_KEPT)
        self.sent = 0

    def request(self, action: Action, confirmed: bool = False) -> tuple[bool, str]:
        """Start a request; (False, why) when it cannot be."""
        if action not in CONSOLE_ACTIONS:
            return False, f"{action.value}: the dashboard sends only {', '.join(a.value for a in CONSOLE_ACTIONS)}"
        if action in NEEDS_CONFIRMATION and not confirmed:
            return False, f"{action.value} needs the operator's confirmation"
        if self.pending is not None:
            return False, f"{self.pending.action.value} #{self.pending.command_id} is still waiting for its answer"
        command_id = self._next_id
        self._next_id += 1
        self.pending = _Request(action, command_id, self.clock(), self.epoch)
        return True, f"{action.value} #{command_id} sent"

    def due(self) -> Command | None:
        """The Command to publish now while a request waits (at COMMAND_RATE_HZ), else None. A request past its
        timeout ends here with an answer saying so."""
        req = self.pending
        if req is None:
            return None
        now = self.clock()
        if now - req.since > self.timeout_s:
            self._answer(req, False, f"no answer from flightlink within {self.timeout_s:g} s")
            return None
        if now - req.last_sent < REPEAT_SLACK / COMMAND_RATE_HZ:
            return None
        req.last_sent = now
        self.seq += 1
        self.sent += 1
        wall = self.wall()
        return Command(header=Header(seq=self.seq, capture_time=wall, stamps={STAGE: wall}),
                       source=CommandSource.CONSOLE, session=self.session, control_epoch=req.epoch,
                       action=req.action, command_id=req.command_id, note="dashboard")

    def on_telemetry(self, tele: Telemetry) -> bool:
        """Adopt the epoch for the next request; True when this Telemetry answered the pending one."""
        if self.pending is None:
            self.epoch = tele.control_epoch
            return False
        req = self.pending
        for o in reversed(tele.outcomes):
            if o.source is CommandSource.CONSOLE and o.command_id == req.command_id and o.action is req.action:
                self._answer(req, o.ok, o.message)
                self.epoch = tele.control_epoch
                return True
        return False

    def _answer(self, req: _Request, ok: bool, message: str) -> None:
        self.answers.append(ConsoleAnswer(req.action, req.command_id, ok, message, self.wall()))
        self.pending = None

    def view(self) -> dict[str, Any]:
        p = self.pending
        return {"pending": None if p is None else {"action": p.action.value, "command_id": p.command_id,
                                                   "waiting_s": _r(self.clock() - p.since, 1)},
                "answers": [a.view() for a in reversed(self.answers)]}


class DashboardState:
    """Everything the page shows, fed message by message. Not thread-safe: the shell serialises calls."""

    def __init__(self, vehicle: str = "drone1", *, services: Iterable[str] = (),
                 trajectory_points: int = TRAJECTORY_POINTS, trajectory_step_m: float = TRAJECTORY_STEP_M,
                 image_hz: float = IMAGE_HZ, console: ConsoleRequests | None = None, track: Track | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.vehicle = vehicle
        self.track = None if track is None else track_view(track)
        self.clock = clock
        self.started = clock()
        self.version = 0  # rises with every change a page could see
        self.viewers = 0  # pages connected now (set by the shell): no image is made for nobody
        self.image_period = 1.0 / image_hz
        self.rates = {name: StreamRate() for name in ("frame", "hand", "gesture", "command", "telemetry")}
        self.frame: dict[str, Any] | None = None
        self.frame_at = -math.inf
        self.image: bytes | None = None
        self.image_meta: dict[str, Any] | None = None
        self.image_id = 0
        self.image_at = -math.inf
        self.hand: Hand | None = None
        self.hand_at = -math.inf
        self.gesture: Gesture | None = None
        self.gesture_at = -math.inf
        self.commands: dict[CommandSource, tuple[Command, float]] = {}
        self.notes: deque[dict[str, Any]] = deque(maxlen=NOTES_KEPT)
        self.telemetry: Telemetry | None = None
        self.telemetry_at = -math.inf
        self.outcomes: deque[Outcome] = deque(maxlen=OUTCOMES_KEPT)
        self.last_refusal: Outcome | None = None
        self.trajectory = Trajectory(trajectory_points, trajectory_step_m)
        self.services: dict[str, ServiceHealth] = {s: ServiceHealth(s) for s in services}
        self.console = console if console is not None else ConsoleRequests(clock=clock)

    def _changed(self) -> None:
        self.version += 1

    # --- inputs
    def on_frame(self, frame: Frame) -> None:
        now = self.clock()
        self.rates["frame"].tick(now)
        self.frame = {"seq": frame.header.seq, "width": frame.width, "height": frame.height,
                      "format": frame.color_format.value, "source": frame.source[:128]}
        self.frame_at = now
        self._changed()

    def want_image(self) -> bool:
        """Whether the frame just received is worth encoding for the pages (someone watches, and it is time)."""
        return self.viewers > 0 and self.clock() - self.image_at >= self.image_period - 1e-9

    def on_image(self, jpeg: bytes, width: int, height: int, frame_seq: int) -> None:
        """A camera image made for the pages from a frame (downscaled JPEG)."""
        now = self.clock()
        self.image_id += 1
        self.image, self.image_at = jpeg, now
        self.image_meta = {"id": self.image_id, "frame_seq": frame_seq, "width": width, "height": height,
                           "bytes": len(jpeg)}
        self._changed()

    def on_hand(self, hand: Hand) -> None:
        now = self.clock()
        self.rates["hand"].tick(now)
        self.hand, self.hand_at = hand, now
        self._changed()

    def on_gesture(self, gesture: Gesture) -> None:
        now = self.clock()
        self.rates["gesture"].tick(now)
        self.gesture, self.gesture_at = gesture, now
        self._changed()

    def on_command(self, cmd: Command) -> None:
        now = self.clock()
        self.rates["command"].tick(now)
        prev = self.commands.get(cmd.source)
        self.commands[cmd.source] = (cmd, now)
        if cmd.source is CommandSource.ARBITER and (prev is None or (prev[0].state, prev[0].note) != (cmd.state, cmd.note)):
            self.notes.append({"state": cmd.state, "note": cmd.note, "at": _r(cmd.header.capture_time, 3)})
        self._changed()

    def on_telemetry(self, tele: Telemetry) -> None:
        now = self.clock()
        self.rates["telemetry"].tick(now)
        self.telemetry, self.telemetry_at = tele, now
        known = {(o.source, o.command_id, o.action, o.time) for o in self.outcomes}
        for o in tele.outcomes:
            if (o.source, o.command_id, o.action, o.time) in known:
                continue
            self.outcomes.append(o)
            if not o.ok and o.source is CommandSource.ARBITER:
                self.last_refusal = o
        if tele.has_position:
            self.trajectory.add(tele.position_ned[0], tele.position_ned[1])
        self.console.on_telemetry(tele)
        self._changed()

    def on_status(self, status: ServiceStatus) -> None:
        if status.service == STAGE:
            return
        health = self.services.setdefault(status.service, ServiceHealth(status.service))
        health.on_status(status, self.clock())
        self._changed()

    def service_alive(self, service: str, alive: bool) -> None:
        if service == STAGE:
            return
        health = self.services.setdefault(service, ServiceHealth(service))
        if health.alive != alive:
            health.alive, health.changed_at = alive, self.clock()
            self._changed()

    def console_request(self, action: Action, confirmed: bool = False) -> tuple[bool, str]:
        result = self.console.request(action, confirmed)
        self._changed()
        return result

    def console_due(self) -> Command | None:
        had = self.console.pending is not None
        cmd = self.console.due()
        if had and self.console.pending is None:  # timed out: the answer changed
            self._changed()
        return cmd

    # --- output
    def view(self) -> dict[str, Any]:
        now = self.clock()
        return {
            "vehicle_id": self.vehicle,
            "version": self.version,
            "uptime_s": _r(now - self.started, 1),
            "rates": {k: _r(r.hz(now), 1) for k, r in self.rates.items()},
            "frame": None if self.frame is None else {**self.frame, "age_s": _r(now - self.frame_at, 2)},
            "image": None if self.image_meta is None else {**self.image_meta, "age_s": _r(now - self.image_at, 2)},
            "hand": self._hand_view(now),
            "gesture": self._gesture_view(now),
            "arbiter": self._arbiter_view(now),
            "commands": {src.value: {"state": c.state, "note": c.note, "action": c.action.value,
                                     "command_id": c.command_id, "age_s": _r(now - at, 2)}
                         for src, (c, at) in self.commands.items()},
            "vehicle": self._vehicle_view(now),
            "track": self.track,
            "services": [h.view(now) for h in self._services_in_order()],
            "console": self.console.view(),
        }

    def _services_in_order(self) -> list[ServiceHealth]:
        order = {s.value: i for i, s in enumerate(Service)}
        return sorted(self.services.values(), key=lambda h: (order.get(h.name, len(order)), h.name))

    def _hand_view(self, now: float) -> dict[str, Any] | None:
        h = self.hand
        if h is None:
            return None
        out: dict[str, Any] = {"seq": h.header.seq, "age_s": _r(now - self.hand_at, 2), "detected": h.detected,
                               "score": _r(h.score, 2), "handedness": h.handedness.value, "width": h.image_width,
                               "height": h.image_height, "depth_source": h.depth_source.value,
                               "landmarks": None, "palm": None, "distance_m": None, "pose": None}
        if h.detected and h.landmarks_px is not None:
            out["landmarks"] = [[_r(u, 1), _r(v, 1)] for u, v in h.landmarks_px.numpy().tolist()]
            out["palm"] = palm_overlay(h)
        if h.pose is not None:
            if h.pose.valid:
                x, y, z = h.pose.position
                out["distance_m"] = _r(z, 3)  # along the camera's axis, what CONTROL maps to forward and back
                out["pose"] = {"roll": _r(math.degrees(h.pose.roll), 1), "pitch": _r(math.degrees(h.pose.pitch), 1),
                               "yaw": _r(math.degrees(h.pose.yaw), 1), "position_m": [_r(x), _r(y), _r(z)]}
            else:
                out["pose_reason"] = h.pose.reason
        return out

    def _gesture_view(self, now: float) -> dict[str, Any] | None:
        g = self.gesture
        if g is None:
            return None
        probs = sorted(([k.value, _r(v, 3)] for k, v in g.probabilities.items()), key=lambda kv: -(kv[1] or 0))
        return {"seq": g.header.seq, "age_s": _r(now - self.gesture_at, 2), "label": g.label.value,
                "confidence": _r(g.confidence, 3), "hand_detected": g.hand_detected,
                "handedness": g.handedness.value, "probabilities": probs}

    def _arbiter_view(self, now: float) -> dict[str, Any] | None:
        entry = self.commands.get(CommandSource.ARBITER)
        health = self.services.get(Service.ARBITER.value)
        details = health.status.details if health is not None and health.status is not None else {}
        if entry is None and not details:
            return None
        out: dict[str, Any] = {"notes": list(reversed(self.notes)),
                               "last_refusal": None if self.last_refusal is None else {
                                   "action": self.last_refusal.action.value, "message": self.last_refusal.message,
                                   "at": _r(self.last_refusal.time, 3)}}
        if entry is not None:
            cmd, at = entry
            sp = cmd.setpoint
            out.update(seq=cmd.header.seq, age_s=_r(now - at, 2), state=cmd.state, note=cmd.note, speed=cmd.speed,
                       action=cmd.action.value, command_id=cmd.command_id,
                       demand={"vx": _r(sp.forward), "vy": _r(sp.right), "vz": _r(sp.down),
                               "yaw_rate": _r(sp.yaw_rate)})
        for key in ("last_action", "last_action_why", "pending_action"):
            v = details.get(key)
            if isinstance(v, str):
                out[key] = v
        grammar = details.get("grammar")
        out["grammar"] = None
        if isinstance(grammar, dict):
            assert health is not None  # details come from its status
            g = jsonable(grammar)
            age = now - health.status_at
            for key in ("cooldown_s", "window_s"):  # what is left now, not when the arbiter answered
                left = g.get(key)
                if isinstance(left, int | float) and not isinstance(left, bool):
                    g[key] = _r(max(0.0, left - age), 2)
            g["age_s"] = _r(age, 2)
            out["grammar"] = g
        return out

    def _vehicle_view(self, now: float) -> dict[str, Any] | None:
        t = self.telemetry
        if t is None:
            return None
        n, e, d = t.position_ned
        vn, ve, vd = t.velocity_ned
        return {
            "seq": t.header.seq, "age_s": _r(now - self.telemetry_at, 2), "link": t.link.value, "mode": t.mode,
            "armed": t.armed, "airborne": t.airborne, "has_position": t.has_position,
            "altitude_m": _r(-d, 2) if t.has_position else None,
            "position_ned": [_r(n, 2), _r(e, 2), _r(d, 2)] if t.has_position else None,
            "speed_ms": _r(math.sqrt(vn * vn + ve * ve + vd * vd), 2),
            "ground_speed_ms": _r(math.hypot(vn, ve), 2), "climb_ms": _r(-vd, 2),
            "heading_deg": _r(math.degrees(t.attitude[2]) % 360.0, 1),
            "battery_v": _r(t.battery_voltage, 2) if t.battery_voltage > 0 else None,
            "battery_pct": t.battery_remaining if t.battery_remaining >= 0 else None,
            "heartbeat_age_s": _r(t.heartbeat_age, 2) if t.heartbeat_age >= 0 else None,
            "following": t.following, "status_text": t.status_text, "interruption": t.interruption,
            "outcomes": [{"source": o.source.value, "action": o.action.value, "command_id": o.command_id,
                          "ok": o.ok, "message": o.message, "at": _r(o.time, 3)} for o in reversed(self.outcomes)],
        }


@dataclass
class ClientFeed:
    """What one page gets and when: a state update at most `update_hz` and only when something changed, the
    trajectory points it has not had, and a camera image at most `image_hz` and only once the page acknowledged
    the previous one (or `ACK_TIMEOUT_S` passed)."""

    update_hz: float
    image_hz: float
    sent_version: int = -1
    state_at: float = -math.inf
    image_id: int = 0
    image_at: float = -math.inf
    awaiting_ack: float | None = None  # when the unacknowledged image went
    cursor: int = 0  # trajectory points the page has
    track_sent: bool = False  # the track, which never changes, goes with the first state only
    states_sent: int = 0
    images_sent: int = 0

    def state_due(self, now: float, version: int) -> bool:
        # unchanged state is still sent once a REFRESH_S, so ages and rates on the page go on and a page can
        # tell a dashboard that stopped from a quiet bus
        since = now - self.state_at
        return since >= REFRESH_S or (version != self.sent_version and since >= 1.0 / self.update_hz - 1e-9)

    def sent_state(self, now: float, version: int, cursor: int) -> None:
        self.sent_version, self.state_at, self.cursor = version, now, cursor
        self.states_sent += 1

    def image_due(self, now: float, image_id: int) -> bool:
        if image_id == 0 or image_id == self.image_id:
            return False
        if self.awaiting_ack is not None and now - self.awaiting_ack < ACK_TIMEOUT_S:
            return False
        return now - self.image_at >= 1.0 / self.image_hz - 1e-9

    def sent_image(self, now: float, image_id: int) -> None:
        self.image_id, self.image_at, self.awaiting_ack = image_id, now, now
        self.images_sent += 1

    def ack(self) -> None:
        self.awaiting_ack = None

    def wait_s(self, now: float, version: int, image_id: int) -> float:
        """How long until something may become due (the caller also wakes on every change)."""
        waits = [self.state_at + REFRESH_S - now]
        if version != self.sent_version:
            waits.append(self.state_at + 1.0 / self.update_hz - now)
        if image_id not in (0, self.image_id):
            waits.append(self.image_at + 1.0 / self.image_hz - now)
            if self.awaiting_ack is not None:
                waits.append(self.awaiting_ack + ACK_TIMEOUT_S - now)
        return max(0.0, min(waits))
