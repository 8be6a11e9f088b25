"""The arbiter's safety envelope, on the core with fake clocks: never a sender's clock as a time base, never a storm
of commands whatever flightlink answers, never back in CONTROL by itself after an interruption.

`Rig` (tests/test_arbiter_core.py) drives the core frame by frame at 30 fps on a monotonic clock `t`, with a wall
clock `t + wall_offset` shared by the senders and the arbiter, and a stand-in vehicle that answers like flightlink.
"""

from __future__ import annotations

import pytest

from common.messages import Action, Command, Hand, Header, LinkState, decode, encode
from common.pacing import Steady
from services.arbiter.core import SafetyRules
from services.arbiter.grammar import Phase
from tests.test_arbiter_core import DT, FPS, PIXELS, G, Rig, actions, pose

DAY = 86_400.0


def _flying_forward(r: Rig) -> None:
    """In CONTROL with the hand tilted 25 degrees forward: the demand is well above the dead zone."""
    r.to_control()
    r.frame(G.FIVE)
    r.pose = pose(pitch_deg=25)
    assert r.hold(G.FIVE, 1.0)[-1].setpoint.forward > 0.3


def _frames_until_neutral(cmds: list[Command]) -> int | None:
    return next((i for i, c in enumerate(cmds) if c.setpoint.forward == 0.0), None)


# ---------------------------------------------------------------------------------------------------------
# time: the filters and timeouts run on the receiver's monotonic clock


@pytest.mark.parametrize("max_age_s", [0.5, 0.0])  # 0: no staleness check, the hand reaches the filter
def test_a_future_dated_hand_does_not_freeze_the_filter(max_age_s):
    r = Rig(safety=SafetyRules(max_age_s=max_age_s))
    _flying_forward(r)
    r.t += DT
    r.core.on_hand(Hand(header=Header(seq=999, capture_time=r.t + DAY, stamps={"test": r.t + DAY}),
                        detected=True, score=0.9, landmarks_px=PIXELS, pose=r.pose))
    r.pose = pose()  # the operator's hand back at neutral
    cmds = r.hold(G.FIVE, 1.0)
    settled = _frames_until_neutral(cmds)
    assert settled is not None and settled < FPS / 2, (
        f"forward demand still {cmds[-1].setpoint.forward:.2f} m/s 1 s after the hand went neutral")
    assert all(c.setpoint.forward == 0.0 for c in cmds[settled:])
    if max_age_s:
        assert r.core.status()["dropped"]["future"] == 1, "a message from the future is counted and dropped"


def _run_with_wall_step(step: float) -> tuple[list[Command], Rig]:
    r = Rig()
    _flying_forward(r)
    cmds = r.hold(G.FIVE, 0.2)
    r.wall_offset += step  # NTP steps this machine's clock: senders and arbiter see it alike
    r.pose = pose()
    cmds += r.hold(G.FIVE, 1.0)
    r.pose = pose(pitch_deg=-25)
    cmds += r.hold(G.FIVE, 1.0)
    return cmds, r


@pytest.mark.parametrize("step", [-30.0, 30.0])
def test_a_wall_clock_step_changes_nothing(step):
    reference, _ = _run_with_wall_step(0.0)
    stepped, r = _run_with_wall_step(step)
    # the same hand on the same monotonic clock: the same demand, frame by frame
    assert [c.setpoint for c in stepped] == [c.setpoint for c in reference]
    assert r.core.phase is Phase.CONTROL
    # and the demand did follow the hand: smoothed forward, neutral, then backward
    after = stepped[round(0.2 * FPS):]
    assert after[0].setpoint.forward > 0.1, "the filter smooths the first frame after the step, it does not jump"
    assert after[round(0.9 * FPS)].setpoint.forward == 0.0
    assert after[-1].setpoint.forward < -0.3


# ---------------------------------------------------------------------------------------------------------
# a refused action: retried at most once per cooldown, the reason in the Command


def test_a_refused_auto_land_is_retried_once_per_cooldown_with_the_reason():
    r = Rig(safety=SafetyRules(lost_land_s=2.0, retry_s=4.0))
    r.to_flying()
    r.refuse[Action.LAND] = "land ignored: following console"
    r.hand_visible = False
    cmds = r.hold(G.NONE, 2.0 + 11.0)
    lands = [i for a, i in actions(cmds) if a is Action.LAND]
    # the first after 2 s, then one try per 4 s: at 2, 6, 10 s
    assert len(lands) == 3, f"{len(lands)} land commands in 13 s"
    last = cmds[-1]
    assert "following console" in last.note and last.state == "FLYING" and last.setpoint.is_zero()
    assert r.airborne, "the stand-in vehicle followed the console"
    # the console lets go: the next try lands
    del r.refuse[Action.LAND]
    r.hold(G.NONE, 4.5)
    assert not r.airborne and r.core.phase is Phase.DISARMED


def test_the_command_schedule_bounds_the_rate_and_releases_a_held_change():
    t = 100.0
    p = Steady(period_s=3600.0, max_hz=50.0, burst=5)  # the shell's schedule; a period out of the way here
    taken = 0
    for _ in range(10_000):  # a flood for one second
        t += 1e-4
        taken += p.change(t)
    assert taken <= 50 + 5
    assert not p.change(t)
    due = p.due(t)
    assert t < due <= t + 1 / 50 + 1e-9
    assert p.poll(due)


# ---------------------------------------------------------------------------------------------------------
# consent: the epoch adopted only on the operator's act, CONTROL left at any interruption


def test_the_epoch_is_adopted_only_on_the_operators_sequence():
    r = Rig()
    r.settle(0.3)
    first = r.frame(G.NONE)
    assert first.session != 0 and first.control_epoch == 0, "nothing consented to yet"
    r.to_armed()
    assert r.frame(G.NONE).control_epoch == 7
    r.epoch, r.interruption = 8, "link back"
    cmds = r.settle(1.0)
    assert all(c.control_epoch == 7 for c in cmds), "a new epoch is never adopted by itself"
    assert "link back" in cmds[-1].note
    r.sequence(G.OKAY, G.ONE)  # take-off: the operator's act
    r.settle()
    assert r.core.phase is Phase.FLYING and r.airborne and r.frame(G.NONE).control_epoch == 8
    r.epoch, r.interruption = 9, "mode GUIDED set by another"
    r.settle(0.5)
    assert r.frame(G.NONE).control_epoch == 8
    r.sequence(G.ROCK, G.THUMBS_UP)  # CONTROL: the operator's act
    r.settle(1.1)
    cmds = r.hold(G.FIVE, 0.3)
    assert r.core.phase is Phase.CONTROL and all(c.control_epoch == 9 for c in cmds)
    assert len({c.session for c in cmds + [first]}) == 1, "one session per process"


@pytest.mark.parametrize("interruption, armed", [
    ("flightlink started", True), ("link lost", True), ("link back", True),
    ("mode LOITER set by another", True), ("disarmed by another", False),
])
def test_an_epoch_change_leaves_control_with_its_reason_and_never_resumes(interruption, armed):
    r = Rig()
    _flying_forward(r)
    r.epoch, r.interruption = r.epoch + 1, interruption
    r.armed = r.airborne = armed
    cmd = r.frame(G.FIVE)
    assert cmd.setpoint.is_zero() and interruption in cmd.note
    assert cmd.state == ("FLYING" if armed else "DISARMED")
    cmds = r.hold(G.FIVE, 3.0)  # the hand goes on flying forward
    assert all(c.setpoint.is_zero() for c in cmds) and r.core.phase is not Phase.CONTROL
    if armed:
        r.pose = pose()
        r.sequence(G.ROCK, G.THUMBS_UP)  # only the operator re-enters CONTROL
        r.settle(1.1)
        r.frame(G.FIVE)
        r.pose = pose(pitch_deg=25)
        cmds = r.hold(G.FIVE, 1.0)
        assert cmds[-1].setpoint.forward > 0.3 and cmds[-1].control_epoch == r.epoch


@pytest.mark.parametrize("cut", ["link", "flightlink", "telemetry"])
def test_a_link_that_comes_back_does_not_resume_control(cut):
    # this flightlink keeps its epoch: the arbiter's own rule must hold
    r = Rig()
    _flying_forward(r)
    if cut == "link":
        r.link = LinkState.LOST
    elif cut == "flightlink":
        r.core.service_alive("flightlink", False)
    else:
        r.telemetry_on = False
    cmds = r.hold(G.FIVE, 1.2)
    assert cmds[-1].setpoint.is_zero() and r.core.phase is Phase.FLYING
    assert "left CONTROL" in cmds[-1].note
    r.link = LinkState.CONNECTED
    r.core.service_alive("flightlink", True)
    r.telemetry_on = True
    cmds = r.hold(G.FIVE, 2.0)
    assert all(c.setpoint.is_zero() for c in cmds) and r.core.phase is Phase.FLYING


def test_an_interrupted_take_off_drops_its_consent():
    r = Rig()
    r.to_armed()
    r.answers = False  # the take-off is on its way, not airborne yet
    r.sequence(G.OKAY, G.ONE)
    assert r.core.phase is Phase.TAKING_OFF
    r.epoch, r.interruption = r.epoch + 1, "flightlink started"
    cmd = r.frame(G.NONE)
    assert cmd.action is not Action.TAKEOFF and "flightlink started" in cmd.note
    assert r.core.phase is Phase.ARMED


def test_control_refused_without_flightlink():
    r = Rig()
    r.to_flying()
    r.core.service_alive("flightlink", False)
    r.sequence(G.ROCK, G.THUMBS_UP)
    assert r.core.phase is Phase.FLYING and "control refused: flightlink absent" in r.core.note


def test_flightlinks_longest_words_never_make_a_command_undecodable():
    r = Rig(safety=SafetyRules(lost_land_s=1.0))
    r.to_flying()
    r.refuse[Action.LAND] = "x" * 4000  # an outcome's message may be this long
    r.hand_visible = False
    cmds = r.hold(G.NONE, 1.5)
    assert r.core.phase is Phase.FLYING and "x" * 100 in cmds[-1].note
    r.epoch, r.interruption = r.epoch + 1, "y" * 256  # and an interruption as long as it may be
    cmds += r.hold(G.NONE, 0.2)
    for c in cmds:
        assert decode(encode(c), Command) == c
