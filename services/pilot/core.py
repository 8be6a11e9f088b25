"""The virtual pilot's pure core: where the next gate is -> a demand -> the hand pose that asks for it -> `Hand`.

No bus here. Three parts:
- `steer`: the drone's position, velocity and yaw and the next gate -> a body-frame demand (a `Setpoint`), by
  flying at an aim point on the gate's axis: in front of the gate while far (so the drone lines up), beyond it
  once close (so it goes straight through).
- `HandSynth`: a demand -> the hand pose the arbiter's CONTROL mapping turns into that demand (the mapping's
  dead zone, clip and expo inverted) -> 21 landmarks from the gesture library's hand model, projected like the
  camera, with the palm pose computed by handpose's own function: exactly what a camera would give.
- `Pilot`: the operator's script. Like a person, it watches the drone (Telemetry) and the arbiter's display
  (the state and speed in Command), shows each gesture of a sequence for longer than the arbiter's hold, retries
  a sequence that did not take, races the gates in order and lands after the last one.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.geometry import matrix_to_rpy, rpy_to_matrix, wrap_angle
from common.keys import Service
from common.messages import (
    Array,
    Command,
    DepthSource,
    Gesture,
    GestureLabel,
    Hand,
    Handedness,
    HandLandmark,
    Intrinsics,
    LinkState,
    Setpoint,
    Telemetry,
    new_header,
)
from common.track import Gate, Track
from services.arbiter.control import ControlMapping
from services.capture.core import DEFAULT_HFOV_DEG, DEFAULT_SIZE
from services.gesture.handmodel import (
    HandPose,
    NoneShape,
    PersonParams,
    Shape,
    articulated_joints,
    pose_joints,
    project,
)
from services.handpose.core import palm_rotation, pose_from_points
from services.pilot.evaluate import GateCounter

log = logging.getLogger("omnirace.pilot.core")

STAGE = Service.PILOT
G = GestureLabel
REST: Shape = NoneShape.FIST  # what the hand shows between sequences: no gesture at all
SPEED_LABELS = {1: G.ONE, 2: G.TWO, 3: G.THREE, 4: G.FOUR, 5: G.FIVE}
# the camera capture assumes when a source has no intrinsics: a RealSense D435's colour stream
DEFAULT_CAMERA = Intrinsics.from_fov(*DEFAULT_SIZE, DEFAULT_HFOV_DEG)


# ---------------------------------------------------------------------------------------------------------
# Steering


@dataclass(frozen=True)
class SteerParams:
    cruise: float = 2.5  # m/s along the path
    lead_gain: float = 0.5  # aim this fraction of the distance in front of the gate, on its axis ...
    lead_max: float = 3.0  # ... but at most this far in front (m)
    close: float = 1.0  # closer than this to the gate's plane (m): aim beyond it
    through: float = 2.0  # aim this far beyond the gate (m)
    yaw_gain: float = 1.5  # rad/s per radian of heading error
    max_yaw_rate: float = 0.9  # rad/s
    climb_gain: float = 1.2  # m/s per metre of height error
    max_climb: float = 0.8  # m/s
    turn_slowdown: float = 0.6  # at 90 degrees of heading error the speed drops to (1 - this) of cruise


def aim_point(gate: Gate, pos: np.ndarray, params: SteerParams) -> np.ndarray:
    """Where to fly now to pass `gate`: on its axis, in front while far, beyond it once close."""
    c, n = gate.centre, gate.normal
    along = float(np.dot(c - pos, n))  # distance still to go to the gate's plane
    if along > params.close:
        return c - n * min(params.lead_max, params.lead_gain * along)
    if along > -0.5:
        return c + n * params.through
    # already past the plane without passing: go round to the approach side, clear of the frame
    side = 1.0 if float(np.dot(pos - c, gate.across)) >= 0 else -1.0
    return c - n * params.lead_max + gate.across * side * gate.width


def steer(gate: Gate, pos: np.ndarray, yaw: float, params: SteerParams) -> Setpoint:
    """The body-frame demand that takes the drone towards `gate`'s aim point, facing where it flies."""
    p = np.asarray(pos, dtype=np.float64)
    aim = aim_point(gate, p, params)
    d = aim - p
    dist = float(np.hypot(d[0], d[1]))
    heading = math.atan2(d[1], d[0]) if dist > 1e-6 else yaw
    err = wrap_angle(heading - yaw)
    speed = params.cruise * (1.0 - params.turn_slowdown * min(1.0, abs(err) / (math.pi / 2)))
    speed *= min(1.0, dist / 1.0)
    vn, ve = (speed * d[0] / dist, speed * d[1] / dist) if dist > 1e-6 else (0.0, 0.0)
    cy, sy = math.cos(yaw), math.sin(yaw)
    climb = max(-params.max_climb, min(params.max_climb, params.climb_gain * float(d[2])))
    return Setpoint(forward=cy * vn + sy * ve, right=-sy * vn + cy * ve, down=climb,
                    yaw_rate=max(-params.max_yaw_rate, min(params.max_yaw_rate, params.yaw_gain * err)))


# ---------------------------------------------------------------------------------------------------------
# Demand -> hand pose (the arbiter's mapping, inverted)


def invert_shape(u: float, dead: float, clip: float, expo: float) -> float:
    """The change x with `shape(x, dead, clip, expo) == u` for u in [-1, 1]; 0 for 0 (the neutral pose)."""
    mag = min(1.0, abs(u))
    if mag == 0.0:
        return 0.0
    lo, hi = 0.0, 1.0  # (1 - e) n + e n^3 is increasing in n: bisection is exact enough in 40 steps
    for _ in range(40):
        mid = (lo + hi) / 2
        if (1.0 - expo) * mid + expo * mid**3 < mag:
            lo = mid
        else:
            hi = mid
    n = (lo + hi) / 2
    return math.copysign(dead + n * (clip - dead), u)


@dataclass(frozen=True)
class PoseChange:
    """Hand change from the neutral pose in the palm angles handpose reports: radians, and metres of depth."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    depth: float = 0.0


def demand_to_change(sp: Setpoint, mapping: ControlMapping, speed: int) -> PoseChange:
    """The hand change that the arbiter maps to `sp` at speed coefficient `speed` (clipped to full deflection)."""
    lim = mapping.limits(speed)
    dz, clip = math.radians(mapping.dead_zone_deg), math.radians(mapping.clip_deg)
    sign = {a: -1.0 if a in mapping.invert else 1.0 for a in ("roll", "pitch", "yaw", "depth")}
    # a little past the dead zone's edge, so that a small demand is not lost to the arbiter's filter noise
    margin, margin_m = math.radians(0.5), 0.003

    def angle(v: float, full: float, axis: str) -> float:
        x = invert_shape(v / full, dz, clip, mapping.expo) if full > 0 else 0.0
        if x != 0.0:
            x = math.copysign(min(clip, abs(x) + margin), x)
        return x * sign[axis]

    depth = invert_shape(sp.down / lim.down, mapping.dead_zone_depth_m, mapping.clip_depth_m, mapping.expo)
    if depth != 0.0:
        depth = math.copysign(min(mapping.clip_depth_m, abs(depth) + margin_m), depth)
    return PoseChange(roll=angle(sp.right, lim.right, "roll"), pitch=angle(sp.forward, lim.forward, "pitch"),
                      yaw=angle(sp.yaw_rate, lim.yaw_rate, "yaw"), depth=depth * sign["depth"])


# ---------------------------------------------------------------------------------------------------------
# The hand


@dataclass(frozen=True)
class ShownShape:
    """How the pilot shows one shape: a drawn articulation (seed) and the hand's roll in the image."""

    seed: int = 0
    roll_deg: float = 0.0


ScoreFn = Callable[[np.ndarray, Handedness, GestureLabel], float]


class HandSynth:
    """The operator's right hand in front of the camera, as handpose would report it."""

    def __init__(self, intrinsics: Intrinsics = DEFAULT_CAMERA, person: PersonParams | None = None,
                 neutral_position: tuple[float, float, float] = (0.0, 0.02, 0.45), noise_px: float = 0.4,
                 noise_m: float = 0.0005, seed: int = 1):
        self.k = intrinsics
        self.person = person or PersonParams()
        self.neutral_position = np.asarray(neutral_position, dtype=np.float64)
        self.noise_px = noise_px
        self.noise_m = noise_m
        self.rng = np.random.default_rng(seed)
        # how each shape is shown; `calibrate` chooses, else the first drawn articulation, upright
        self.shown: dict[Shape, ShownShape] = {}
        self._joints: dict[tuple[Shape, int], np.ndarray] = {}
        jh = self.joints(G.FIVE)
        # the palm frame in the hand model's frame; wrist and knuckles do not move with the fingers
        p, reason = palm_rotation(jh[HandLandmark.WRIST], jh[HandLandmark.INDEX_MCP], jh[HandLandmark.PINKY_MCP],
                                  Handedness.RIGHT)
        if p is None:
            raise ValueError(f"the hand model has no palm frame: {reason}")
        self.palm_in_hand = p
        self.neutral_rpy = matrix_to_rpy(HandPose().matrix() @ p)

    def joints(self, shape: Shape, seed: int | None = None) -> np.ndarray:
        s = self.shown.get(shape, ShownShape()).seed if seed is None else seed
        key = (shape, s)
        if key not in self._joints:
            self._joints[key] = articulated_joints(shape, [self.person], np.random.default_rng(s))[0]
        return self._joints[key]

    def rotation_for(self, change: PoseChange) -> np.ndarray:
        """The hand's rotation (hand frame -> camera) whose palm angles are the neutral ones plus `change`."""
        r, p, y = self.neutral_rpy
        return rpy_to_matrix(r + change.roll, p + change.pitch, y + change.yaw) @ self.palm_in_hand.T

    def display_rotation(self, shape: Shape) -> np.ndarray:
        return HandPose(roll=math.radians(self.shown.get(shape, ShownShape()).roll_deg)).matrix()

    def landmarks(self, shape: Shape, rotation: np.ndarray, position: np.ndarray,
                  seed: int | None = None, noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (21, 2), metres (21, 3)) of the hand showing `shape` with palm centre at `position`."""
        jc = pose_joints(self.joints(shape, seed)[None], rotation[None], np.asarray(position)[None])[0]
        m = jc + (self.rng.normal(0.0, self.noise_m, jc.shape) if noise and self.noise_m > 0 else 0.0)
        px = project(jc, self.k)
        if noise and self.noise_px > 0:
            px = px + self.rng.normal(0.0, self.noise_px, px.shape)
        return px.astype(np.float32), m.astype(np.float32)

    def hand(self, seq: int, shape: Shape | None, change: PoseChange | None = None, now: float | None = None) -> Hand:
        """The Hand message: `shape` None is no hand in view; `change` None shows the shape in its display pose.

        `now` is the capture time (default: the wall clock).
        """
        k = self.k
        header = new_header(STAGE, seq, now)
        if shape is None:
            return Hand(header=header, detected=False, image_width=k.width, image_height=k.height)
        if change is None:
            rot, pos = self.display_rotation(shape), self.neutral_position
        else:
            rot = self.rotation_for(change)
            pos = self.neutral_position + np.array([0.0, 0.0, change.depth])
        px, m = self.landmarks(shape, rot, pos)
        valid = np.ones(len(m), dtype=np.bool_)
        pose = pose_from_points(m.astype(np.float64), valid, Handedness.RIGHT)
        return Hand(header=header, detected=True, handedness=Handedness.RIGHT, score=0.97,
                    image_width=k.width, image_height=k.height, landmarks_px=Array.of(px),
                    landmarks_m=Array.of(m), valid=Array.of(valid), depth_source=DepthSource.DEPTH, pose=pose)

    def calibrate(self, score: ScoreFn, shapes: list[Shape], seeds: int = 16, mapping: ControlMapping | None = None
                  ) -> dict[Shape, float]:
        """Pick, per shape, the articulation and roll the classifier recognises best, like an operator practising.

        For the flying gesture the worst confidence over the CONTROL range counts, since it is held while the
        hand turns. Returns each shape's confidence.
        """
        mapping = mapping or ControlMapping()
        clip = math.radians(mapping.clip_deg)
        flight = [PoseChange(r, p, y, d) for r in (-clip, 0, clip) for p in (-clip, 0, clip)
                  for y in (-clip, clip) for d in (-mapping.clip_depth_m, mapping.clip_depth_m)]
        result: dict[Shape, float] = {}
        for shape in shapes:
            label = shape if isinstance(shape, GestureLabel) else G.NONE
            best, best_score = ShownShape(), -1.0
            for s in range(seeds):
                for roll in (0.0, -20.0, 20.0):
                    if shape is G.FIVE:
                        if roll != 0.0:
                            continue
                        cands = [(self.rotation_for(c), self.neutral_position + [0, 0, c.depth]) for c in flight]
                    else:
                        cands = [(HandPose(roll=math.radians(roll)).matrix(), self.neutral_position)]
                    worst = min(score(self.landmarks(shape, r, p, seed=s, noise=False)[0], Handedness.RIGHT, label)
                                for r, p in cands)
                    if worst > best_score:
                        best, best_score = ShownShape(s, roll), worst
            self.shown[shape] = best
            result[shape] = best_score
        return result


# ---------------------------------------------------------------------------------------------------------
# The operator's script


class Step(enum.StrEnum):
    WAITING = "waiting"  # for the link, a position estimate and the arbiter
    ARMING = "arming"
    TAKING_OFF = "taking_off"
    SPEED = "speed"
    ENTERING_CONTROL = "entering_control"
    NEUTRAL = "neutral"  # five held still: the arbiter takes this as the neutral pose
    RACING = "racing"
    BRAKING = "braking"
    LANDING = "landing"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class PilotParams:
    hold_s: float = 0.8  # each gesture of a sequence (the arbiter counts one after 0.4 s)
    rest_s: float = 1.3  # rest between sequences (longer than the arbiter's cooldown, 1 s)
    settle_s: float = 1.0  # hand in view before the first sequence, so the gesture stream is fresh
    retry_after_s: float = 2.5  # a sequence that had no effect after this long is performed again
    retries: int = 5
    speed: int = 3  # speed coefficient to ask for before racing
    neutral_s: float = 0.7
    brake_s: float = 2.0
    steer: SteerParams = field(default_factory=SteerParams)


class Pilot:
    """The script, driven by `step(now)` at the camera's rate; not thread-safe (the shell serialises calls)."""

    def __init__(self, track: Track, synth: HandSynth, params: PilotParams | None = None,
                 mapping: ControlMapping | None = None):
        self.track = track
        self.synth = synth
        self.p = params or PilotParams()
        self.mapping = mapping or ControlMapping()
        self.gates = GateCounter(track)
        self.step_name = Step.WAITING
        self.tele: Telemetry | None = None
        self.arbiter_state = ""
        self.arbiter_speed = 0
        self.arbiter_note = ""
        self.demand = Setpoint()
        self.shape: Shape | None = REST
        self.change = PoseChange()
        self.events: list[str] = []  # progress lines, taken by the shell
        self.failure = ""
        self._since = 0.0
        self._plan: list[tuple[Shape, float]] = []
        self._plan_start = 0.0
        self._attempts = 0
        self._ready_since: float | None = None
        self._gesture_seen = -math.inf

    # --- inputs
    def on_telemetry(self, tele: Telemetry, now: float) -> None:
        """`now` (wall-clock seconds) times the sample when its header carries no capture time."""
        self.tele = tele
        if tele.has_position and self.step_name in (Step.RACING, Step.NEUTRAL, Step.ENTERING_CONTROL):
            x = self.gates.add(tele.header.capture_time or now, tele.position_ned)
            if x is not None:
                self._event(f"gate {x.gate + 1}/{len(self.track.gates)} passed "
                            f"({x.lateral:+.2f} m right, {x.vertical:+.2f} m low)")

    def on_command(self, cmd: Command) -> None:
        self.arbiter_state, self.arbiter_speed, self.arbiter_note = cmd.state, cmd.speed, cmd.note

    def on_gesture(self, gesture: Gesture, now: float) -> None:
        """The recogniser's verdicts (an operator sees them on the display): a fresh one means it is up."""
        self._gesture_seen = now

    # --- helpers
    def _event(self, text: str) -> None:
        log.info("%s", text)
        self.events.append(text)

    def _go(self, step: Step, now: float, why: str = "") -> None:
        if step is not self.step_name:
            self._event(f"{self.step_name.value} -> {step.value}{': ' + why if why else ''}")
        self.step_name = step
        self._since = now
        self._plan = []
        self._attempts = 0

    def _perform(self, now: float, *labels: Shape) -> None:
        """Start a sequence: rest first (the arbiter's cooldown), then each label held for `hold_s`."""
        self._plan = [(REST, self.p.rest_s), *((lab, self.p.hold_s) for lab in labels)]
        self._plan_start = now
        self._attempts += 1

    def _planned(self, now: float) -> Shape | None:
        """The shape of the running sequence now, or None once it is over."""
        t = now - self._plan_start
        for shape, dur in self._plan:
            if t < dur:
                return shape
            t -= dur
        return None

    def _sequence(self, now: float, done: bool, *labels: Shape) -> Shape:
        """Perform `labels` until `done`; again after `retry_after_s` without effect; FAILED after `retries`."""
        if not self._plan:
            self._perform(now, *labels)
        shape = self._planned(now)
        if shape is not None:
            return shape
        end = self._plan_start + sum(d for _, d in self._plan)
        if not done and now - end > self.p.retry_after_s:
            if self._attempts >= self.p.retries:
                self.failure = (f"{self.step_name.value}: no effect after {self._attempts} attempts "
                                f"(arbiter: {self.arbiter_state or 'silent'}, {self.arbiter_note})")
                self._go(Step.FAILED, now, self.failure)
                return REST
            self._event(f"{self.step_name.value}: no effect yet (arbiter: {self.arbiter_note}); again")
            self._perform(now, *labels)
        return REST

    def _airborne_steady(self) -> bool:
        t = self.tele
        return t is not None and t.airborne and -t.position_ned[2] > 1.0 and abs(t.velocity_ned[2]) < 0.25

    # --- the script
    def step(self, now: float, seq: int) -> Hand:
        """The hand for the frame captured at `now` (wall-clock seconds)."""
        shape, change = self._decide(now)
        self.shape, self.change = shape, change if change is not None else PoseChange()
        return self.synth.hand(seq, shape, change, now)

    def _decide(self, now: float) -> tuple[Shape | None, PoseChange | None]:
        t, state = self.tele, self.arbiter_state
        s = self.step_name
        if s is Step.WAITING:
            ready = (t is not None and t.link is LinkState.CONNECTED and t.has_position and state != ""
                     and now - self._gesture_seen < 0.5)
            if not ready:
                self._ready_since = None
                return REST, None
            if self._ready_since is None:
                self._ready_since = now
            if now - self._ready_since < self.p.settle_s:
                return REST, None
            if t is not None and t.airborne:
                self._go(Step.ENTERING_CONTROL if self.arbiter_speed == self.p.speed else Step.SPEED, now,
                         "already airborne")
            elif t is not None and t.armed:
                self._go(Step.TAKING_OFF, now, "already armed")
            else:
                self._go(Step.ARMING, now, "link up, position known")
            return REST, None
        if s is Step.ARMING:
            armed = t is not None and t.armed
            if armed and not self._planned(now):
                self._go(Step.TAKING_OFF, now, "armed")
                return REST, None
            return self._sequence(now, armed, G.OKAY, G.THUMBS_UP), None
        if s is Step.TAKING_OFF:
            if self._airborne_steady() and state in ("FLYING", "CONTROL") and not self._planned(now):
                self._go(Step.SPEED, now, f"airborne at {-t.position_ned[2]:.1f} m")  # type: ignore[union-attr]
                return REST, None
            done = t is not None and (t.airborne or state == "TAKING_OFF")
            return self._sequence(now, done, G.OKAY, G.ONE), None
        if s is Step.SPEED:
            if self.arbiter_speed == self.p.speed and not self._planned(now):
                self._go(Step.ENTERING_CONTROL, now, f"speed {self.p.speed}")
                return REST, None
            return self._sequence(now, self.arbiter_speed == self.p.speed, G.ROCK, SPEED_LABELS[self.p.speed]), None
        if s is Step.ENTERING_CONTROL:
            if state == "CONTROL" and not self._planned(now):
                self._go(Step.NEUTRAL, now, "CONTROL")
                return G.FIVE, PoseChange()
            return self._sequence(now, state == "CONTROL", G.ROCK, G.THUMBS_UP), None
        if s is Step.NEUTRAL:
            if now - self._since >= self.p.neutral_s:
                self._go(Step.RACING, now, f"racing {len(self.track.gates)} gates")
            return G.FIVE, PoseChange()
        if s is Step.RACING:
            if self.gates.complete:
                self._go(Step.BRAKING, now, "all gates passed")
                return G.FIVE, PoseChange()
            if state != "CONTROL":
                # the arbiter left CONTROL (a safety rule): hover, enter it again, carry on
                self._go(Step.ENTERING_CONTROL, now, f"arbiter in {state}: {self.arbiter_note}")
                return REST, None
            assert t is not None
            gate = self.track.gates[self.gates.next]
            self.demand = steer(gate, np.asarray(t.position_ned), t.attitude[2], self.p.steer)
            speed = self.arbiter_speed or 1
            return G.FIVE, demand_to_change(self.demand, self.mapping, speed)
        if s is Step.BRAKING:
            slow = t is not None and math.hypot(t.velocity_ned[0], t.velocity_ned[1]) < 0.3
            if now - self._since >= self.p.brake_s or (slow and now - self._since >= 0.5):
                self._go(Step.LANDING, now, "stopped after the last gate")
                return G.FIVE, PoseChange()
            self.demand = Setpoint()
            return G.FIVE, PoseChange()
        if s is Step.LANDING:
            landed = t is not None and not t.airborne and not t.armed
            if landed:
                self._go(Step.DONE, now, "landed and disarmed")
                return REST, None
            done = state == "LANDING" or (t is not None and not t.airborne)
            return self._sequence(now, done, G.OKAY, G.TWO), None
        # DONE or FAILED: the hand rests in view
        return REST, None
