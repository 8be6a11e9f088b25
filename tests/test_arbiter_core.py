"""Scenario tests of the arbiter's pure core with a fake clock.

A small stand-in vehicle answers the discrete actions the way flightlink reports them (an Outcome in the next
telemetry, armed/airborne flags following), so that whole flights can be scripted frame by frame at 30 fps.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from common.config import ConfigError
from common.messages import (
    Action,
    Array,
    Command,
    CommandSource,
    Gesture,
    GestureLabel,
    Hand,
    Header,
    LinkState,
    Outcome,
    PalmPose,
    Telemetry,
)
from services.arbiter.control import ControlMapping, OneEuro, shape
from services.arbiter.core import Arbiter, SafetyRules
from services.arbiter.grammar import DEFAULT_GRAMMAR, Phase, RuleAction, load_grammar, parse_grammar

G = GestureLabel
FPS = 30.0
DT = 1.0 / FPS
PIXELS = Array.of(np.zeros((21, 2), np.float32))  # the core reads only the pose; a detected hand needs pixels


def pose(roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0, depth: float = 0.5) -> PalmPose:
    return PalmPose(valid=True, roll=math.radians(roll_deg), pitch=math.radians(pitch_deg),
                    yaw=math.radians(yaw_deg), position=[0.0, 0.0, depth])


class Rig:
    """A core on a fake clock, fed like the bus would, with a stand-in vehicle answering its actions."""

    def __init__(self, grammar=None, mapping: ControlMapping | None = None, safety: SafetyRules | None = None,
                 flightlink: bool = True, vehicle_answers: bool = True, **kw):
        self.t = 10_000.0
        # the wall clock this machine's senders and the arbiter share: it may step (NTP), the monotonic never does
        self.wall_offset = 0.0
        self.core = Arbiter(grammar or load_grammar(), mapping, safety, clock=lambda: self.t,
                            wall=lambda: self.t + self.wall_offset, first_command_id=500, **kw)
        self.armed = False
        self.airborne = False
        self.link = LinkState.CONNECTED
        self.answers = vehicle_answers
        self.refuse: dict[Action, str] = {}
        self.outcomes: list[Outcome] = []
        self.executed: list[tuple[Action, int]] = []
        self.seq = 0
        self.telemetry_on = True
        self.pose = pose()
        self.hand_visible = True
        self.epoch = 7  # flightlink's control epoch and why it last changed
        self.interruption = "flightlink started"
        if flightlink:
            self.core.service_alive("flightlink", True)

    def header(self, age: float = 0.0) -> Header:
        self.seq += 1
        wall = self.t + self.wall_offset
        return Header(seq=self.seq, capture_time=wall - age, stamps={"test": wall})

    def hand(self, visible: bool | None = None, p: PalmPose | None = None, age: float = 0.0) -> bool:
        visible = self.hand_visible if visible is None else visible
        return self.core.on_hand(Hand(header=self.header(age), detected=visible, score=0.9 if visible else 0.0,
                                      landmarks_px=PIXELS if visible else None,
                                      pose=(p or self.pose) if visible else None))

    def gesture(self, label: GestureLabel, conf: float = 0.95, visible: bool = True, age: float = 0.0) -> bool:
        return self.core.on_gesture(Gesture(header=self.header(age), label=label if visible else G.NONE,
                                            confidence=conf if visible else 0.0, hand_detected=visible))

    def telemetry(self) -> None:
        self.core.on_telemetry(Telemetry(header=self.header(), link=self.link, armed=self.armed,
                                         airborne=self.airborne, outcomes=list(self.outcomes[-5:]),
                                         control_epoch=self.epoch, interruption=self.interruption))

    def vehicle(self, cmd: Command) -> None:
        """Execute each (source, id) once, like flightlink, and report its outcome."""
        if cmd.action is Action.NONE or (cmd.action, cmd.command_id) in self.executed or not self.answers:
            return
        self.executed.append((cmd.action, cmd.command_id))
        why = self.refuse.get(cmd.action, "")
        if not why and cmd.action in (Action.ARM, Action.TAKEOFF) and cmd.control_epoch != self.epoch:
            why = "stale control epoch"  # flightlink's rule: consent given before an interruption is void
        if not why:
            if cmd.action is Action.ARM:
                self.armed = True
            elif cmd.action is Action.DISARM:
                self.armed = False
            elif cmd.action is Action.TAKEOFF:
                self.airborne = True
            elif cmd.action is Action.LAND:
                self.airborne = False
                self.armed = False
        self.outcomes.append(Outcome(command_id=cmd.command_id, source=CommandSource.ARBITER, action=cmd.action,
                                     ok=not why, message=why or "done", time=self.t))

    def frame(self, label: GestureLabel | None = G.NONE, conf: float = 0.95, dt: float = DT,
              hand: bool = True, gesture: bool = True) -> Command:
        """One camera frame: hand then gesture messages, telemetry, one published command."""
        self.t += dt
        visible = self.hand_visible if label is not None else False
        if hand:
            self.hand(visible)
        if gesture:
            self.gesture(label or G.NONE, conf, visible=visible)
        if self.telemetry_on:
            self.telemetry()
        cmd = self.core.command(self.seq)
        self.vehicle(cmd)
        return cmd

    def hold(self, label: GestureLabel | None, seconds: float, **kw) -> list[Command]:
        return [self.frame(label, **kw) for _ in range(round(seconds * FPS))]

    def sequence(self, *labels: GestureLabel, hold: float = 0.6, gap: float = 0.2) -> list[Command]:
        out: list[Command] = []
        for label in labels:
            out += self.hold(label, hold)
            out += self.hold(G.NONE, gap)
        return out

    def settle(self, seconds: float = 1.2) -> list[Command]:
        """Rest the hand (no gesture) past the cooldown."""
        return self.hold(G.NONE, seconds)

    # whole manoeuvres
    def to_armed(self) -> None:
        self.settle(0.3)
        self.sequence(G.OKAY, G.THUMBS_UP)
        self.settle()
        assert self.core.phase is Phase.ARMED, self.core.note

    def to_flying(self) -> None:
        self.to_armed()
        self.sequence(G.OKAY, G.ONE)
        self.settle()
        assert self.core.phase is Phase.FLYING, self.core.note

    def to_control(self) -> None:
        self.to_flying()
        self.sequence(G.ROCK, G.THUMBS_UP)
        self.settle(1.1)
        assert self.core.phase is Phase.CONTROL, self.core.note


def actions(cmds: list[Command]) -> list[tuple[Action, int]]:
    """Distinct (action, id) pairs in order."""
    out: list[tuple[Action, int]] = []
    for c in cmds:
        if c.action is not Action.NONE and (c.action, c.command_id) not in out:
            out.append((c.action, c.command_id))
    return out


# ---------------------------------------------------------------------------------------------------------
# the grammar rows (docs/design.md, Grammar)


def test_arm_then_disarm_on_the_ground():
    r = Rig()
    r.settle(0.3)
    cmds = r.sequence(G.OKAY, G.THUMBS_UP)
    assert [a for a, _ in actions(cmds)] == [Action.ARM]
    r.settle()
    assert r.core.phase is Phase.ARMED and r.armed
    cmds = r.sequence(G.OKAY, G.THUMBS_UP)
    assert [a for a, _ in actions(cmds)] == [Action.DISARM]
    r.settle()
    assert r.core.phase is Phase.DISARMED and not r.armed
    ids = [i for _, i in r.executed]
    assert len(set(ids)) == len(ids), "every discrete action needs a new command id"


def test_takeoff_to_default_height_and_land():
    r = Rig(takeoff_height=3.5)
    r.to_armed()
    cmds = r.sequence(G.OKAY, G.ONE)
    takeoffs = [c for c in cmds if c.action is Action.TAKEOFF]
    assert takeoffs and all(c.height == 3.5 for c in takeoffs)
    r.settle()
    assert r.core.phase is Phase.FLYING
    cmds = r.sequence(G.OKAY, G.TWO)
    assert [a for a, _ in actions(cmds)] == [Action.LAND]
    r.settle()
    assert r.core.phase is Phase.DISARMED


@pytest.mark.parametrize("level", [1, 2, 3, 4, 5])
def test_rock_then_a_count_sets_the_speed(level):
    r = Rig(speed=3 if level != 3 else 1)
    r.to_flying()
    count = [G.ONE, G.TWO, G.THREE, G.FOUR, G.FIVE][level - 1]
    cmds = r.sequence(G.ROCK, count)
    assert cmds[-1].speed == level and r.core.speed == level
    assert r.core.status()["summary"] == f"FLYING, speed {level}"
    assert not actions(cmds), "a speed change sends no discrete action"


def test_rock_thumbs_up_enters_control_and_state_is_published():
    r = Rig(speed=3)
    r.to_control()
    cmd = r.frame(G.FIVE)
    assert cmd.state == "CONTROL" and cmd.speed == 3
    st = r.core.status()
    assert st["mode"] == "CONTROL" and st["speed"] == 3 and st["summary"] == "CONTROL, speed 3"
    assert st["last_action"] == "control" and "rock" in st["last_action_why"]


def test_every_rule_of_the_shipped_grammar_fires_in_its_state():
    grammar = load_grammar()
    expected_action = {RuleAction.ARM: Action.ARM, RuleAction.DISARM: Action.DISARM,
                       RuleAction.TAKEOFF: Action.TAKEOFF, RuleAction.LAND: Action.LAND}
    tried = set()
    for rule, state in [(ru, st) for ru in grammar.rules for st in sorted(ru.states)]:
        tried.add(state)
        r = Rig(grammar)
        if state is Phase.ARMED:
            r.to_armed()
        elif state is Phase.FLYING:
            r.to_flying()
        elif state is Phase.TAKING_OFF:
            r.to_armed()
            r.answers = False  # the take-off is accepted but not airborne yet
            r.sequence(G.OKAY, G.ONE)
            r.settle()
            assert r.core.phase is Phase.TAKING_OFF
        else:
            r.settle(0.3)
        cmds = r.sequence(*rule.sequence)
        if rule.action in expected_action:
            assert expected_action[rule.action] in [a for a, _ in actions(cmds)], rule
        elif rule.action is RuleAction.SPEED:
            assert r.core.speed == rule.value, rule
        elif rule.action is RuleAction.CONTROL:
            assert r.core.phase is Phase.CONTROL, rule
    assert tried == {Phase.DISARMED, Phase.ARMED, Phase.TAKING_OFF, Phase.FLYING}


def test_okay_leaves_control_and_starts_the_landing_sequence():
    r = Rig()
    r.to_control()
    cmds = r.sequence(G.OKAY, G.TWO)
    assert [a for a, _ in actions(cmds)] == [Action.LAND]


def test_a_users_grammar_changes_the_behaviour(tmp_path: Path):
    text = DEFAULT_GRAMMAR.read_text().replace('sequence = ["okay", "thumbs_up"]\naction = "arm"',
                                               'sequence = ["rock", "three"]\naction = "arm"')
    f = tmp_path / "mine.toml"
    f.write_text(text)
    r = Rig(load_grammar(f))
    r.settle(0.3)
    assert not actions(r.sequence(G.OKAY, G.THUMBS_UP))
    assert [a for a, _ in actions(r.sequence(G.ROCK, G.THREE))] == [Action.ARM]


def test_the_status_shows_the_half_done_sequence_what_each_next_gesture_would_do_and_the_cooldown():
    r = Rig()
    r.settle(0.3)
    g = r.core.status()["grammar"]
    assert (g["sequence"], g["next"], g["cooldown_s"], g["window_s"], g["holding"]) == ([], {}, 0.0, None, None)
    assert g["rules"] == [["okay → thumbs_up", "arm"]]
    r.hold(G.OKAY, 0.2)  # six frames: held for five frame intervals, short of the 0.4 s hold
    h = r.core.status()["grammar"]["holding"]
    assert h["label"] == "okay" and not h["counted"] and h["hold_s"] == 0.4
    assert h["held_s"] == pytest.approx(5 * DT, abs=1e-3)
    r.hold(G.OKAY, 0.4)
    r.hold(G.NONE, 0.3)
    g = r.core.status()["grammar"]
    assert g["sequence"] == ["okay"] and g["next"] == {"thumbs_up": "arm"} and g["holding"] is None
    assert 1.3 < g["window_s"] < 1.8  # okay counted 0.3 s of rest and some of its hold ago, of the 2 s window
    cmds = r.hold(G.THUMBS_UP, 0.5)  # what the status said it would do, it does
    assert [a for a, _ in actions(cmds)] == [Action.ARM]
    g = r.core.status()["grammar"]
    assert g["sequence"] == [] and 0.8 < g["cooldown_s"] <= 1.0
    r.settle()
    assert r.core.phase is Phase.ARMED
    g = r.core.status()["grammar"]
    assert g["cooldown_s"] == 0.0
    assert g["rules"] == [["okay → thumbs_up", "disarm"], ["okay → one", "takeoff to 2 m"]]
    r.sequence(G.OKAY)
    assert r.core.status()["grammar"]["next"] == {"thumbs_up": "disarm", "one": "takeoff to 2 m"}
    r.hold(G.NONE, 2.5)  # longer than the window: the sequence is forgotten
    g = r.core.status()["grammar"]
    assert g["sequence"] == [] and g["next"] == {}


def test_the_status_shows_the_flying_rules_after_rock_and_the_exits_in_control():
    r = Rig()
    r.to_flying()
    r.sequence(G.ROCK)
    g = r.core.status()["grammar"]
    assert g["sequence"] == ["rock"]
    assert g["next"] == {"one": "speed 1", "two": "speed 2", "three": "speed 3", "four": "speed 4",
                         "five": "speed 5", "thumbs_up": "control"}
    r.hold(G.THUMBS_UP, 0.6)
    r.settle(1.1)
    assert r.core.phase is Phase.CONTROL
    g = r.core.status()["grammar"]
    assert g["sequence"] == [] and g["next"] == {"okay": "leave CONTROL", "rock": "leave CONTROL"}
    r.hold(G.FIVE, 0.6)  # flying: five is no gesture of the grammar here
    assert r.core.status()["grammar"]["holding"] is None
    r.hold(G.ROCK, 0.2)
    assert r.core.status()["grammar"]["holding"]["label"] == "rock"
    r.hold(G.NONE, 0.2)
    r.sequence(G.OKAY)  # leaves CONTROL and counts as the start of okay -> two
    assert r.core.phase is Phase.FLYING
    g = r.core.status()["grammar"]
    assert g["sequence"] == ["okay"] and g["next"] == {"two": "land"}


# ---------------------------------------------------------------------------------------------------------
# what must not fire


def test_a_one_frame_flicker_never_fires():
    r = Rig()
    r.settle(0.3)
    r.hold(G.OKAY, 0.6)
    cmds = [r.frame(G.THUMBS_UP)] + r.hold(G.NONE, 0.3)
    # alternating frames: neither label is ever held
    for _ in range(30):
        cmds += [r.frame(G.OKAY), r.frame(G.THUMBS_UP)]
    cmds += r.hold(G.THUMBS_UP, 0.3)  # held, but shorter than hold_s (0.4)
    assert not actions(cmds) and not r.armed


def test_a_low_confidence_sequence_does_not_arm():
    r = Rig()
    r.settle(0.3)
    r.hold(G.OKAY, 0.6, conf=0.7)
    cmds = r.hold(G.THUMBS_UP, 0.6, conf=0.7)
    assert not actions(cmds) and not r.armed
    # one low-confidence frame in the middle of a hold restarts it
    cmds = r.hold(G.OKAY, 0.3) + [r.frame(G.OKAY, conf=0.5)] + r.hold(G.OKAY, 0.3) + r.hold(G.THUMBS_UP, 0.3)
    assert not actions(cmds)


def test_stale_gestures_do_not_arm():
    r = Rig()
    r.settle(0.3)
    # old messages (captured 1 s ago, e.g. replayed after a network stall)
    cmds = []
    for label in (G.OKAY, G.THUMBS_UP):
        for _ in range(20):
            r.t += DT
            r.hand()
            r.gesture(label, age=1.0)
            r.telemetry()
            cmds.append(r.core.command(r.seq))
    assert not actions(cmds)
    # a stream with gaps longer than stale_s never builds a hold
    cmds = r.hold(G.OKAY, 1.0, dt=0.2) + r.hold(G.THUMBS_UP, 1.0, dt=0.2)
    assert not actions(cmds)


def test_a_sequence_slower_than_the_window_does_not_fire():
    r = Rig()
    r.settle(0.3)
    cmds = r.hold(G.OKAY, 0.6) + r.hold(G.NONE, 2.5) + r.hold(G.THUMBS_UP, 0.6)
    assert not actions(cmds)


def test_cooldown_after_an_action():
    r = Rig()
    r.settle(0.3)
    cmds = r.hold(G.OKAY, 0.5) + r.hold(G.THUMBS_UP, 0.5)
    assert [a for a, _ in actions(cmds)] == [Action.ARM]
    # the same sequence straight away (inside the 1 s cooldown) must not disarm
    cmds = r.hold(G.OKAY, 0.45) + r.hold(G.THUMBS_UP, 0.45)
    assert not actions(cmds)
    assert r.armed


@pytest.mark.parametrize("absent", ["flightlink", "telemetry", "link"])
def test_arm_and_takeoff_refused_without_flightlink(absent):
    r = Rig(flightlink=absent != "flightlink")
    if absent == "telemetry":
        r.telemetry_on = False
    if absent == "link":
        r.link = LinkState.LOST
    r.settle(0.3)
    cmds = r.sequence(G.OKAY, G.THUMBS_UP)
    assert not actions(cmds)
    assert "arm refused" in cmds[-1].note


def test_flightlink_gone_refuses_takeoff():
    r = Rig()
    r.to_armed()
    r.core.service_alive("flightlink", False)
    cmds = r.sequence(G.OKAY, G.ONE)
    assert not actions(cmds) and "take" in r.core.last_action and "flightlink absent" in r.core.note


def test_an_action_repeats_with_one_id_until_its_outcome():
    r = Rig(vehicle_answers=False)
    r.settle(0.3)
    cmds = r.sequence(G.OKAY, G.THUMBS_UP)
    arms = [c for c in cmds if c.action is Action.ARM]
    assert len(arms) >= 5 and len({c.command_id for c in arms}) == 1
    r.settle(1.2)
    assert r.frame(G.NONE).action is Action.NONE, "repetition stops after action_repeat_s"
    # with an answer, it stops as soon as the outcome is in telemetry
    r2 = Rig()
    r2.settle(0.3)
    cmds = r2.sequence(G.OKAY, G.THUMBS_UP)
    arms = [c for c in cmds if c.action is Action.ARM]
    assert 1 <= len(arms) <= 2


def test_a_refused_takeoff_is_reported_and_returns_to_armed():
    r = Rig()
    r.to_armed()
    r.refuse[Action.TAKEOFF] = "Need Position Estimate"
    r.sequence(G.OKAY, G.ONE)
    cmd = r.frame(G.NONE)
    assert r.core.phase is Phase.ARMED
    assert "Need Position Estimate" in cmd.note


# ---------------------------------------------------------------------------------------------------------
# CONTROL and the safety rules


def test_control_flies_relative_to_the_neutral_pose_without_a_jump():
    r = Rig()
    r.to_control()
    r.pose = pose(roll_deg=20, pitch_deg=-15, yaw_deg=40, depth=0.6)  # an arbitrary resting hand
    first = r.frame(G.FIVE)
    assert first.setpoint.is_zero(), "the pose when CONTROL began is neutral: no jump"
    r.pose = pose(roll_deg=20, pitch_deg=-15 + 25, yaw_deg=40, depth=0.6)
    cmds = r.hold(G.FIVE, 1.0)
    sp = cmds[-1].setpoint
    assert sp.forward > 0.3 and abs(sp.right) < 1e-9 and abs(sp.down) < 1e-9 and abs(sp.yaw_rate) < 1e-9


def test_each_hand_axis_drives_its_own_demand():
    mapping = ControlMapping(filter_min_cutoff_hz=0)  # no filter: one frame shows the mapping
    for change, field, sign in [
        ({"pitch_deg": 20}, "forward", 1), ({"pitch_deg": -20}, "forward", -1),
        ({"roll_deg": 20}, "right", 1), ({"yaw_deg": -20}, "yaw_rate", -1),
        ({"depth": 0.5 - 0.1}, "down", -1),  # hand towards the camera climbs
        ({"depth": 0.5 + 0.1}, "down", 1),
    ]:
        r = Rig(mapping=mapping)
        r.to_control()
        r.frame(G.FIVE)
        r.pose = pose(**change)
        sp = r.frame(G.FIVE).setpoint
        values = {"forward": sp.forward, "right": sp.right, "down": sp.down, "yaw_rate": sp.yaw_rate}
        assert values[field] * sign > 0, (change, sp)
        assert all(v == 0 for k, v in values.items() if k != field), (change, sp)


def test_invert_flips_an_axis():
    r = Rig(mapping=ControlMapping(filter_min_cutoff_hz=0, invert=("pitch",)))
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=20)
    assert r.frame(G.FIVE).setpoint.forward < 0


def test_limits_dead_zones_and_speed_scaling():
    m = ControlMapping(filter_min_cutoff_hz=0)
    for speed in range(1, 6):
        r = Rig(mapping=m, speed=speed)
        r.to_control()
        r.frame(G.FIVE)
        r.pose = pose(roll_deg=4, pitch_deg=-4.9, yaw_deg=4, depth=0.5 + 0.029)
        assert r.frame(G.FIVE).setpoint.is_zero(), "inside the dead zones"
        for extreme in (pose(roll_deg=89, pitch_deg=89, yaw_deg=89, depth=1.5),
                        pose(roll_deg=-89, pitch_deg=-89, yaw_deg=-89, depth=0.05),
                        pose(roll_deg=31, pitch_deg=-30.5, yaw_deg=30, depth=0.5 + 0.16)):
            r.pose = extreme
            sp = r.frame(G.FIVE).setpoint
            # full deflection is exactly the configured speed times the coefficient, never more
            assert abs(sp.forward) == pytest.approx(m.horizontal_ms * speed)
            assert abs(sp.right) == pytest.approx(m.horizontal_ms * speed)
            assert abs(sp.down) == pytest.approx(m.vertical_ms * speed)
            assert abs(sp.yaw_rate) == pytest.approx(math.radians(m.yaw_rate_dps) * speed)


def test_shape_is_continuous_monotonic_and_bounded():
    dz, clip = math.radians(5), math.radians(30)
    xs = [i * 0.001 for i in range(-700, 701)]
    ys = [shape(x, dz, clip, 0.3) for x in xs]
    assert all(b >= a for a, b in zip(ys, ys[1:], strict=False))
    assert max(abs(y) for y in ys) == 1.0
    assert shape(dz + 1e-6, dz, clip, 0.3) < 1e-4  # no step at the dead-zone edge
    half = shape((dz + clip) / 2, dz, clip, 0.3)
    assert half < 0.5, "expo gives finer control near neutral"


def test_hover_on_the_first_frame_without_a_hand():
    r = Rig()
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    assert not r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero()
    r.t += DT
    assert r.hand(visible=False), "the shell must publish at once"
    cmd = r.core.command(r.seq)
    assert cmd.setpoint.is_zero() and "hand lost" in cmd.note and cmd.state == "CONTROL"


@pytest.mark.parametrize("other", [G.FOUR, G.NONE, G.OKAY, G.THUMBS_UP])
def test_hover_on_the_first_frame_of_another_gesture(other):
    r = Rig()
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(roll_deg=-25)
    assert not r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero()
    r.t += DT
    r.hand()
    assert r.gesture(other)
    assert r.core.command(r.seq).setpoint.is_zero()
    # and a low-confidence five is not a five
    r2 = Rig()
    r2.to_control()
    r2.frame(G.FIVE)
    r2.pose = pose(roll_deg=-25)
    r2.hold(G.FIVE, 0.5)
    assert r2.frame(G.FIVE, conf=0.5).setpoint.is_zero()


def test_stale_hand_stream_hovers_then_lands():
    r = Rig(safety=SafetyRules(stale_land_s=3.0))
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    assert not r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero()
    # the hand stream stops; gestures and telemetry keep coming
    cmds = r.hold(G.FIVE, 0.1, hand=False)
    assert not cmds[-1].setpoint.is_zero(), "100 ms is not stale yet"
    cmds = r.hold(G.FIVE, 0.1, hand=False)
    assert cmds[-1].setpoint.is_zero() and "stale" in cmds[-1].note
    cmds = r.hold(G.FIVE, 2.5, hand=False)
    assert not actions(cmds) and all(c.setpoint.is_zero() for c in cmds)
    cmds = r.hold(G.FIVE, 0.5, hand=False)
    assert [a for a, _ in actions(cmds)] == [Action.LAND]


def test_a_short_stale_gap_resumes_but_a_long_one_leaves_control():
    r = Rig()
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    r.hold(G.FIVE, 0.5)
    r.hold(G.FIVE, 0.3, hand=False)
    assert r.core.phase is Phase.CONTROL and not r.hold(G.FIVE, 0.3)[-1].setpoint.is_zero()
    r.hold(G.FIVE, 1.5, hand=False)
    assert r.core.phase is Phase.FLYING
    assert r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero(), "only the operator re-enters CONTROL"


@pytest.mark.parametrize("service", ["capture", "handpose", "gesture"])
def test_liveliness_loss_hovers_then_lands_and_never_resumes_control(service):
    r = Rig(safety=SafetyRules(stale_land_s=2.0))
    for s in ("capture", "handpose", "gesture"):
        r.core.service_alive(s, True)
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    assert not r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero()
    assert r.core.service_alive(service, False), "the shell must publish at once"
    cmd = r.core.command(r.seq)
    assert cmd.setpoint.is_zero() and service in cmd.note and r.core.phase is Phase.FLYING
    # hand/gesture messages may still be in flight: still no setpoint
    cmds = r.hold(G.FIVE, 1.5)
    assert all(c.setpoint.is_zero() for c in cmds) and not actions(cmds)
    cmds = r.hold(G.FIVE, 1.0)
    assert [a for a, _ in actions(cmds)] == [Action.LAND]


def test_a_service_back_in_time_prevents_the_landing():
    r = Rig(safety=SafetyRules(stale_land_s=2.0))
    r.core.service_alive("handpose", True)
    r.to_control()
    r.core.service_alive("handpose", False)
    r.hold(G.FIVE, 1.0)
    r.core.service_alive("handpose", True)
    cmds = r.hold(G.FIVE, 3.0)
    assert not actions(cmds) and r.core.phase is Phase.FLYING
    assert all(c.setpoint.is_zero() for c in cmds)


def test_land_when_the_hand_stays_lost_while_flying():
    r = Rig(safety=SafetyRules(lost_land_s=4.0))
    r.to_flying()
    r.hand_visible = False
    cmds = r.hold(G.NONE, 3.8)
    assert not actions(cmds)
    cmds = r.hold(G.NONE, 0.4)
    assert [a for a, _ in actions(cmds)] == [Action.LAND] and "hand lost" in r.core.last_action_why
    # a hand that comes back in time resets the timer
    r2 = Rig(safety=SafetyRules(lost_land_s=4.0))
    r2.to_flying()
    r2.hand_visible = False
    r2.hold(G.NONE, 3.0)
    r2.hand_visible = True
    r2.hold(G.NONE, 0.1)
    r2.hand_visible = False
    assert not actions(r2.hold(G.NONE, 3.0))


def test_re_entering_control_resets_the_neutral_pose():
    m = ControlMapping(filter_min_cutoff_hz=0)
    r = Rig(mapping=m)
    r.to_control()
    r.pose = pose(pitch_deg=0)
    r.frame(G.FIVE)
    first_neutral = r.core.mapper.neutral
    # leave CONTROL (rock), then re-enter with the hand held differently
    r.sequence(G.ROCK, G.THUMBS_UP)
    r.settle(1.1)
    assert r.core.phase is Phase.CONTROL
    r.pose = pose(pitch_deg=20)
    assert r.frame(G.FIVE).setpoint.is_zero(), "the new resting pose is the new neutral"
    assert r.core.mapper.neutral != first_neutral
    r.pose = pose(pitch_deg=0)  # the old neutral is now a backwards tilt
    assert r.frame(G.FIVE).setpoint.forward < 0


def test_no_setpoints_when_telemetry_says_not_airborne():
    r = Rig()
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    assert not r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero()
    r.airborne = False  # e.g. landed by the autopilot's own failsafe
    cmd = r.frame(G.FIVE)
    assert cmd.setpoint.is_zero() and "not airborne" in cmd.note  # at once
    r.hold(G.FIVE, r.core.safety.landed_settle_s + 0.1)
    assert r.core.phase is Phase.ARMED  # and after the settle time, on the ground for good


def test_stale_telemetry_in_control_hovers():
    r = Rig()
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    assert not r.hold(G.FIVE, 0.5)[-1].setpoint.is_zero()
    r.telemetry_on = False
    cmds = r.hold(G.FIVE, 1.2)
    assert cmds[-1].setpoint.is_zero() and "vehicle state unknown" in cmds[-1].note


def test_a_takeoff_that_never_leaves_the_ground_times_out():
    r = Rig(safety=SafetyRules(takeoff_timeout_s=5.0))
    r.to_armed()
    r.answers = False
    r.sequence(G.OKAY, G.ONE)
    assert r.core.phase is Phase.TAKING_OFF
    r.settle(5.0)
    assert r.core.phase is Phase.ARMED and "not airborne" in r.core.note


def test_after_touchdown_still_armed_returns_to_armed():
    r = Rig(safety=SafetyRules(landed_settle_s=2.0))
    r.to_flying()
    r.answers = False
    r.sequence(G.OKAY, G.TWO)
    assert r.core.phase is Phase.LANDING
    r.airborne = False  # touched down; the autopilot has not disarmed yet
    r.settle(1.5)
    assert r.core.phase is Phase.LANDING
    r.settle(1.0)
    assert r.core.phase is Phase.ARMED


def test_control_cannot_start_on_the_ground():
    r = Rig()
    r.to_armed()
    r.sequence(G.OKAY, G.ONE)  # take-off sent...
    r.airborne = False  # ...but the vehicle is not airborne yet (grammar has no control rule in taking_off)
    r.sequence(G.ROCK, G.THUMBS_UP)
    assert r.core.phase is not Phase.CONTROL


def test_command_carries_the_lineage_of_the_input():
    r = Rig()
    r.settle(0.3)
    r.t += DT
    r.hand()
    hand_seq = r.seq
    cmd = r.core.command(77)
    assert cmd.header.seq == 77 and cmd.header.capture_time == r.t and "arbiter" in cmd.header.stamps
    assert cmd.header.stamps["test"] == r.t and hand_seq == r.seq
    assert cmd.source is CommandSource.ARBITER


def test_restarted_arbiter_never_reuses_an_id():
    t = [1_000.0]
    a = Arbiter(load_grammar(), clock=lambda: t[0], wall=lambda: t[0])
    b = Arbiter(load_grammar(), clock=lambda: t[0] + 5, wall=lambda: t[0] + 5)
    assert b._next_id > a._next_id + 1000


# ---------------------------------------------------------------------------------------------------------
# the filter


def test_one_euro_smooths_a_still_hand_and_follows_a_fast_move():
    import random

    rng = random.Random(4)
    f = OneEuro(min_cutoff=1.0, beta=0.5)
    noisy, out = [], []
    for i in range(300):
        x = rng.gauss(0.0, 0.02)
        noisy.append(x)
        out.append(f(x, i * DT))
    spread = lambda v: (sum(a * a for a in v[50:]) / len(v[50:])) ** 0.5  # noqa: E731
    assert spread(out) < spread(noisy) / 3
    # a fast 0.5 rad step: within 5 frames the estimate covers most of it
    f.reset()
    for i in range(30):
        f(0.0, i * DT)
    ys = [f(0.5, (30 + i) * DT) for i in range(1, 6)]
    assert ys[-1] > 0.4
    # a plain low-pass with the still-hand cut-off would lag far behind
    a = 1.0 / (1.0 + 1.0 / (2 * math.pi * 1.0) / DT)
    lp = 0.0
    for _ in range(5):
        lp += a * (0.5 - lp)
    assert lp < ys[-1] - 0.1


# ---------------------------------------------------------------------------------------------------------
# a user's grammar file is checked


@pytest.mark.parametrize("mutation, words", [
    (lambda t: t.replace('sequence = ["okay", "two"]', 'sequence = ["okay", "tow"]'), ["rule #4", "tow"]),
    (lambda t: t.replace('state = "armed"', 'state = "grounded"', 1), ["rule #2", "grounded"]),
    (lambda t: t.replace("value = 3\n", ""), ["rule #7", "speed"]),
    (lambda t: t.replace("value = 3", "value = 9"), ["rule #7", "1..5"]),
    (lambda t: t.replace('action = "land"', 'action = "loop"'), ["rule #4", "loop"]),
    (lambda t: t.replace("hold_s = 0.4", "hold_s = -1"), ["timing", "hold_s"]),
    (lambda t: t.replace("hold_s = 0.4", "hold = 0.4"), ["timing", "hold"]),
    (lambda t: t.replace('sequence = ["rock", "two"]', 'sequence = ["rock", "one"]'), ["rule #6", "repeats rule #5"]),
    (lambda t: t.replace('state = "disarmed"', 'state = "flying"'), ["rule #1", "ground"]),
    (lambda t: t.replace("[[rule]]", "[[rule]", 1), ["not valid TOML"]),
])
def test_a_malformed_grammar_names_file_and_entry(tmp_path: Path, mutation, words):
    f = tmp_path / "bad.toml"
    text = DEFAULT_GRAMMAR.read_text()
    bad = mutation(text)
    assert bad != text
    f.write_text(bad)
    with pytest.raises(ConfigError) as e:
        load_grammar(f)
    msg = str(e.value)
    assert str(f) in msg
    for w in words:
        assert w in msg, msg


def test_missing_grammar_file(tmp_path: Path):
    with pytest.raises(ConfigError, match="nope.toml"):
        load_grammar(tmp_path / "nope.toml")


def test_shipped_grammar_is_the_documented_table():
    g = parse_grammar(DEFAULT_GRAMMAR.read_text())
    table = {(s.value, r.sequence, r.action.value, r.value) for r in g.rules for s in r.states}
    documented = {
        ("disarmed", (G.OKAY, G.THUMBS_UP), "arm", None),
        ("armed", (G.OKAY, G.THUMBS_UP), "disarm", None),
        ("armed", (G.OKAY, G.ONE), "takeoff", None),
        ("flying", (G.OKAY, G.TWO), "land", None),
        ("flying", (G.ROCK, G.THUMBS_UP), "control", None),
        *{("flying", (G.ROCK, c), "speed", i + 1) for i, c in enumerate([G.ONE, G.TWO, G.THREE, G.FOUR, G.FIVE])},
    }
    assert documented <= table
    assert g.timing.hold_s == 0.4 and g.timing.window_s == 2.0
    assert g.control.fly is G.FIVE and set(g.control.exit) == {G.OKAY, G.ROCK}


def test_one_on_the_ground_report_while_flying_does_not_drop_control():
    # a restarted flightlink once reported a flying vehicle as "armed, on the ground" for a frame or two
    r = Rig(safety=SafetyRules(landed_settle_s=2.0))
    r.to_control()
    r.airborne = False
    r.hold(G.FIVE, 0.2)
    r.airborne = True
    r.hold(G.FIVE, 0.5)
    assert r.core.phase is Phase.CONTROL, r.core.note


def test_a_vehicle_really_on_the_ground_while_flying_returns_to_armed():
    r = Rig(safety=SafetyRules(landed_settle_s=2.0))
    r.to_flying()
    r.airborne = False  # e.g. landed by the autopilot itself, still armed
    r.settle(1.5)
    assert r.core.phase is Phase.FLYING
    r.settle(1.0)
    assert r.core.phase is Phase.ARMED and "on the ground" in r.core.note
