"""The virtual pilot's pure parts: the hand it shows, the demand -> hand pose inversion, steering, the script.

The script test runs the pilot against the real arbiter core (its grammar file, CONTROL mapping and safety
rules) and a small kinematic vehicle on one fake clock: every gesture it shows is what the arbiter sees.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.keys import Service
from common.messages import (
    Action,
    CommandSource,
    Gesture,
    GestureLabel,
    Hand,
    LinkState,
    Outcome,
    Setpoint,
    Telemetry,
    decode,
    encode,
    new_header,
)
from common.track import Gate, load_track
from services.arbiter.control import ControlMapping, PoseMapper, shape
from services.arbiter.core import Arbiter, SafetyRules
from services.arbiter.grammar import load_grammar
from services.gesture.handmodel import NoneShape
from services.handpose.core import pose_from_points, project
from services.pilot.core import (
    REST,
    HandSynth,
    Pilot,
    PilotParams,
    PoseChange,
    SteerParams,
    Step,
    aim_point,
    demand_to_change,
    invert_shape,
    steer,
)
from services.pilot.evaluate import GateCounter

G = GestureLabel


# --- the mapping inversion


@pytest.mark.parametrize("expo", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("u", [-1.0, -0.5, -0.05, 0.2, 0.7, 1.0])
def test_invert_shape_is_the_inverse_of_the_arbiter_curve(u, expo):
    dead, clip = math.radians(5), math.radians(30)
    x = invert_shape(u, dead, clip, expo)
    assert dead < abs(x) <= clip + 1e-12
    assert shape(x, dead, clip, expo) == pytest.approx(u, abs=1e-9)
    assert invert_shape(0.0, dead, clip, expo) == 0.0


def test_synthetic_hand_is_what_handpose_would_publish():
    synth = HandSynth(noise_px=0.4, noise_m=0.0005)
    hand = synth.hand(7, G.FIVE, PoseChange(roll=0.2, pitch=-0.1, depth=0.05), now=123.0)
    back = decode(encode(hand), Hand)
    assert back.detected and back.header.capture_time == 123.0 and back.depth_source.value == "depth"
    m = back.landmarks_m.numpy().astype(np.float64)
    # the palm pose is handpose's own function of the metric landmarks, nothing else
    assert back.pose == pose_from_points(m, back.valid.numpy(), back.handedness)
    # and the pixels are those landmarks seen through the camera (plus a little jitter)
    err = np.linalg.norm(back.landmarks_px.numpy() - project(m, synth.k), axis=1)
    assert err.max() < 3.0
    assert synth.hand(8, None).detected is False


def test_neutral_hand_has_the_neutral_palm_angles():
    synth = HandSynth(noise_px=0.0, noise_m=0.0)
    pose = synth.hand(1, G.FIVE, PoseChange()).pose
    assert (pose.roll, pose.pitch, pose.yaw) == pytest.approx(synth.neutral_rpy, abs=1e-5)
    assert pose.position == pytest.approx(list(synth.neutral_position), abs=1e-5)


@pytest.mark.parametrize(
    "sp",
    [Setpoint(forward=2.0), Setpoint(forward=0.8, right=-1.2), Setpoint(yaw_rate=0.6, down=-0.6),
     Setpoint(forward=-0.5, right=0.4, down=0.9, yaw_rate=-1.0)],
)
def test_the_arbiter_reads_the_demand_back_from_the_hand(sp):
    """Hand pose from the inverted mapping -> handpose's palm pose -> the arbiter's PoseMapper = the demand."""
    mapping = ControlMapping(filter_min_cutoff_hz=0.0)
    synth = HandSynth(noise_px=0.0, noise_m=0.0)
    mapper = PoseMapper(mapping)
    assert mapper.update(synth.hand(1, G.FIVE, PoseChange()).pose, 0.0, 3).is_zero()
    got = mapper.update(synth.hand(2, G.FIVE, demand_to_change(sp, mapping, 3)).pose, 0.1, 3)
    for axis in ("forward", "right", "down", "yaw_rate"):
        want = getattr(sp, axis)
        assert getattr(got, axis) == pytest.approx(want, abs=0.03 + 0.06 * abs(want)), axis


def test_inverted_axes_are_honoured():
    mapping = ControlMapping(filter_min_cutoff_hz=0.0, invert=("pitch",))
    assert demand_to_change(Setpoint(forward=1.0), mapping, 2).pitch < 0
    assert demand_to_change(Setpoint(forward=1.0), ControlMapping(), 2).pitch > 0


# --- steering

GATE = Gate((10.0, 0.0, -2.0), 0.0, 2.0, 2.0)


def test_far_from_the_gate_it_aims_in_front_of_it_on_its_axis():
    p = SteerParams()
    aim = aim_point(GATE, np.array([0.0, 3.0, -2.0]), p)
    assert aim[1] == pytest.approx(0.0) and aim[0] < 10.0
    close = aim_point(GATE, np.array([9.5, 0.3, -2.0]), p)
    assert close[0] > 10.0  # beyond the gate once close


def test_steer_directions():
    p = SteerParams()
    ahead = steer(GATE, np.array([0.0, 0.0, -2.0]), 0.0, p)
    assert ahead.forward > 1.0 and abs(ahead.right) < 1e-9 and abs(ahead.yaw_rate) < 1e-9
    left_of_axis = steer(GATE, np.array([0.0, -3.0, -2.0]), 0.0, p)
    assert left_of_axis.right > 0 and left_of_axis.yaw_rate > 0
    below = steer(GATE, np.array([0.0, 0.0, -1.0]), 0.0, p)
    assert below.down < 0  # climbs
    facing_away = steer(GATE, np.array([0.0, 0.0, -2.0]), math.pi, p)
    assert facing_away.forward < 0 and abs(facing_away.yaw_rate) == pytest.approx(p.max_yaw_rate)


def test_steering_flies_the_paper_track_on_a_lagging_vehicle():
    """Closed loop on a first-order velocity lag (ArduCopter's t63 ~ 0.7 s): all gates, in order, in time."""
    track = load_track("paper")
    p = SteerParams()
    counter = GateCounter(track)
    pos, vel, yaw = np.array([0.0, 0.0, -2.0]), np.zeros(3), 0.0
    dt, tau = 0.05, 0.7
    t = 0.0
    while not counter.complete and t < 120.0:
        sp = steer(track.gates[counter.next], pos, yaw, p)
        cy, sy = math.cos(yaw), math.sin(yaw)
        want = np.array([cy * sp.forward - sy * sp.right, sy * sp.forward + cy * sp.right, sp.down])
        vel += (want - vel) * (dt / tau)
        pos = pos + vel * dt
        yaw += sp.yaw_rate * dt
        t += dt
        counter.add(t, pos)
    assert counter.complete, f"{counter.next}/10 gates after {t:.0f} s"
    assert t < 60.0
    assert all(abs(x.lateral) < 0.8 and abs(x.vertical) < 0.8 for x in counter.passed)


# --- the script, against the real arbiter core


class Vehicle:
    """A kinematic copter that does what the arbiter's commands ask, and reports like flightlink."""

    def __init__(self) -> None:
        self.armed = False
        self.airborne = False
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.yaw = 0.0
        self.done: set[int] = set()
        self.outcomes: list[Outcome] = []
        self.climb_to: float | None = None
        self.landing = False
        self.want = np.zeros(3)
        self.yaw_rate = 0.0

    def command(self, cmd, now: float) -> None:
        if cmd.action is not Action.NONE and cmd.command_id not in self.done:
            self.done.add(cmd.command_id)
            ok = True
            if cmd.action is Action.ARM:
                self.armed = True
            elif cmd.action is Action.TAKEOFF:
                ok = self.armed and not self.airborne
                self.climb_to = cmd.height if ok else None
            elif cmd.action is Action.LAND:
                self.landing = True
            self.outcomes = [*self.outcomes[-4:], Outcome(command_id=cmd.command_id, source=CommandSource.ARBITER,
                                                          action=cmd.action, ok=ok, message="", time=now)]
        sp = cmd.setpoint
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        self.want = np.array([cy * sp.forward - sy * sp.right, sy * sp.forward + cy * sp.right, sp.down])
        self.yaw_rate = sp.yaw_rate

    def step(self, dt: float) -> None:
        want = self.want
        if self.climb_to is not None:
            want = np.array([0.0, 0.0, -1.0])
            if -self.pos[2] >= self.climb_to:
                self.climb_to = None
        if self.landing:
            want = np.array([0.0, 0.0, 0.5])
        if self.climb_to is not None or self.airborne:
            self.vel += (want - self.vel) * min(1.0, dt / 0.5)
            self.pos = self.pos + self.vel * dt
            self.yaw += self.yaw_rate * dt
        self.airborne = self.pos[2] < -0.05
        if self.landing and not self.airborne:
            self.pos[2], self.vel[:] = 0.0, 0.0
            self.armed = False
            self.landing = False

    def telemetry(self, now: float) -> Telemetry:
        return Telemetry(header=new_header("flightlink", 0, now), link=LinkState.CONNECTED, armed=self.armed,
                         mode="GUIDED", airborne=self.airborne, has_position=True,
                         position_ned=[float(v) for v in self.pos], velocity_ned=[float(v) for v in self.vel],
                         attitude=[0.0, 0.0, self.yaw], outcomes=list(self.outcomes))


def label_of(shown) -> GestureLabel:
    return shown if isinstance(shown, GestureLabel) else G.NONE


def fly(pilot: Pilot, seconds: float, vehicle: Vehicle, arbiter: Arbiter, clock: list[float],
        gesture_from=label_of) -> list[tuple[float, object, str]]:
    """Run everything at 30 Hz on the fake clock; returns (time, shown shape, arbiter state) per frame."""
    trace = []
    dt = 1 / 30
    t_end = clock[0] + seconds
    seq = 0
    while clock[0] < t_end and pilot.step_name not in (Step.DONE, Step.FAILED):
        now = clock[0]
        seq += 1
        hand = pilot.step(now, seq)
        arbiter.on_hand(hand)
        g = Gesture(header=hand.header.stamped("gesture", seq, now), label=gesture_from(pilot.shape),
                    confidence=0.95, hand_detected=hand.detected)
        arbiter.on_gesture(g)
        pilot.on_gesture(g, now)
        cmd = arbiter.command(seq)
        pilot.on_command(cmd)
        vehicle.command(cmd, now)
        vehicle.step(dt)
        tele = vehicle.telemetry(now)
        arbiter.on_telemetry(tele)
        pilot.on_telemetry(tele, now)
        trace.append((now, pilot.shape, cmd.state))
        clock[0] += dt
    return trace


def setup_run(track: str = "short") -> tuple[Pilot, Vehicle, Arbiter, list[float]]:
    clock = [1000.0]
    arbiter = Arbiter(load_grammar(None), ControlMapping(), SafetyRules(max_age_s=0.0),
                      clock=lambda: clock[0], wall=lambda: clock[0])
    arbiter.service_alive(Service.FLIGHTLINK, True)
    pilot = Pilot(load_track(track), HandSynth(), PilotParams(speed=3))
    return pilot, Vehicle(), arbiter, clock


def holds(trace) -> list[tuple[object, float]]:
    """Consecutive runs of one shown shape and how long each lasted."""
    runs: list[list] = []
    for t, s, _ in trace:
        if runs and runs[-1][0] == s:
            runs[-1][2] = t
        else:
            runs.append([s, t, t])
    return [(s, b - a + 1 / 30) for s, a, b in runs]


def test_the_pilot_arms_takes_off_races_and_lands_through_the_real_arbiter():
    pilot, vehicle, arbiter, clock = setup_run("short")
    trace = fly(pilot, 120.0, vehicle, arbiter, clock)
    assert pilot.step_name is Step.DONE, (pilot.step_name, pilot.failure, pilot.events[-5:])
    assert pilot.gates.complete
    states = [s for _, _, s in trace]
    for a, b in (("DISARMED", "ARMED"), ("ARMED", "TAKING_OFF"), ("FLYING", "CONTROL"), ("CONTROL", "FLYING"),
                 ("FLYING", "LANDING")):
        assert any(x == a and y == b for x, y in zip(states, states[1:], strict=False)), (a, b)
    # every gesture of a sequence is held longer than the arbiter's hold, and rests are longer than its cooldown
    timing = load_grammar(None).timing
    for s, dur in holds(trace):
        if s in (G.OKAY, G.THUMBS_UP, G.ONE, G.TWO, G.ROCK, G.THREE):
            assert dur >= timing.hold_s + 0.1, (s, dur)
    first = holds(trace)
    seq = [s for s, _ in first if s is not REST][:2]
    assert seq == [G.OKAY, G.THUMBS_UP]
    assert not vehicle.armed and not vehicle.airborne
    assert arbiter.speed == 3


def test_a_sequence_without_effect_is_retried_then_the_pilot_gives_up():
    pilot, vehicle, arbiter, clock = setup_run("short")
    # a recogniser that never sees a thumbs-up: arming can never work
    trace = fly(pilot, 60.0, vehicle, arbiter, clock,
                gesture_from=lambda s: G.NONE if s is G.THUMBS_UP else label_of(s))
    assert pilot.step_name is Step.FAILED and "arming" in pilot.failure
    okays = [s for s, _ in holds(trace) if s is G.OKAY]
    assert len(okays) == PilotParams().retries
    assert not vehicle.armed


def test_the_pilot_waits_for_a_working_pipeline():
    pilot = Pilot(load_track("short"), HandSynth())
    for i in range(60):
        pilot.step(float(i) / 30, i)
    assert pilot.step_name is Step.WAITING and pilot.shape is NoneShape.FIST


def test_past_a_missed_gate_it_goes_round_to_the_approach_side():
    p = SteerParams()
    # flew past the plane, 2 m to the right of the opening
    pos = np.array([11.0, 3.0, -2.0])
    aim = aim_point(GATE, pos, p)
    assert float(np.dot(GATE.centre - aim, GATE.normal)) > 0  # in front of the gate again
    assert float(np.dot(aim - GATE.centre, GATE.across)) >= GATE.width  # clear of the frame, on its side


def test_practice_keeps_the_articulation_the_recogniser_likes_best():
    from services.gesture.handmodel import HandPose

    synth = HandSynth(noise_px=0.0, noise_m=0.0)
    rolled = synth.landmarks(G.OKAY, HandPose(roll=math.radians(20.0)).matrix(), synth.neutral_position, seed=5,
                             noise=False)[0]

    def score(px, _hand, label):
        # a recogniser that only trusts okay hands looking like articulation 5 at roll 20 degrees
        return 0.9 if label is G.OKAY and np.abs(px - rolled).max() < 1e-3 else 0.1

    conf = synth.calibrate(score, [G.OKAY], seeds=8)
    assert conf[G.OKAY] == pytest.approx(0.9)
    assert synth.shown[G.OKAY].seed == 5 and synth.shown[G.OKAY].roll_deg == 20.0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [(["--cruise", "5", "--speed", "3"], "raise --speed"), (["--track", "nowhere.toml"], "--track"),
     (["--hand-hz", "5"], "--hand-hz"), (["--speed", "7"], "--speed")],
)
def test_pilot_config_errors_name_the_flag(argv, needle, capsys):
    from common.config import load
    from services.pilot.main import PilotConfig

    with pytest.raises(SystemExit) as e:
        load(PilotConfig, argv, "omnirace pilot", "")
    assert e.value.code == 2 and needle in capsys.readouterr().err


def test_pilot_config_validates_its_nested_settings_once_and_takes_the_cores_defaults(monkeypatch):
    from common.bus import BusConfig
    from common.config import from_namespace
    from services.pilot.main import PilotConfig

    checked = []
    for cls in (BusConfig, ControlMapping):
        original = cls.validate
        monkeypatch.setattr(cls, "validate", lambda self, original=original: (checked.append(type(self)),
                                                                            original(self))[1])
    cfg = from_namespace(PilotConfig, environ={})
    assert sorted(c.__name__ for c in checked) == ["BusConfig", "ControlMapping"]
    assert (cfg.speed, cfg.cruise) == (PilotParams().speed, SteerParams().cruise)
