"""The RC service's core: Mode 1/Mode 2 stick mapping, dead band and expo, ArduPilot's arming stick gestures on
a fake clock, consent to the control epoch, and a discrete action that stops riding once flightlink answers."""

from __future__ import annotations

import pytest

from common.config import ConfigError
from common.messages import Action, CommandSource, Header, LinkState, Outcome, Telemetry
from services.rc.core import (
    Button,
    Functions,
    GestureRules,
    Phase,
    Rates,
    RcPilot,
    StickGestures,
    StickMap,
    StickMode,
    Sticks,
    shape,
)
from services.rc.devices import parse_axes, parse_buttons

LINEAR = StickMap(deadband=0.0, expo=0.0)


def test_mode2_left_stick_is_throttle_and_yaw():
    f = LINEAR.apply(Sticks(left_x=0.2, left_y=0.4, right_x=-0.6, right_y=0.8))
    assert (f.yaw, f.throttle, f.roll, f.pitch) == (0.2, 0.4, -0.6, 0.8)


def test_mode1_swaps_throttle_and_pitch():
    f = StickMap(mode=StickMode.MODE1, deadband=0.0, expo=0.0).apply(Sticks(left_x=0.2, left_y=0.4, right_x=-0.6,
                                                                              right_y=0.8))
    assert (f.yaw, f.pitch, f.roll, f.throttle) == (0.2, 0.4, -0.6, 0.8)


def test_deadband_and_expo():
    assert shape(0.04, 0.05, 0.3) == 0.0  # inside the dead band
    assert shape(1.0, 0.05, 0.3) == 1.0  # full stick stays full
    assert shape(-1.0, 0.05, 0.3) == -1.0
    # (0.525 - 0.05) / 0.95 = 0.5; 0.7 * 0.5 + 0.3 * 0.125 = 0.3875
    assert shape(0.525, 0.05, 0.3) == pytest.approx(0.3875)
    assert shape(-0.525, 0.05, 0.3) == pytest.approx(-0.3875)


def test_reverse_and_bad_settings():
    f = StickMap(deadband=0.0, expo=0.0, reverse="pitch").apply(Sticks(right_y=0.5))
    assert f.pitch == -0.5
    with pytest.raises(ConfigError, match="--reverse"):
        StickMap(reverse="elevator").validate()
    with pytest.raises(ConfigError, match="--expo"):
        StickMap(expo=1.5).validate()
    with pytest.raises(ValueError, match="--axes"):
        parse_axes("0,1,2")
    assert parse_buttons("arm=0, land=3") == {0: Button.ARM, 3: Button.LAND}
    with pytest.raises(ValueError, match="--buttons"):
        parse_buttons("fly=2")


def test_full_stick_is_the_configured_rate():
    sp = Rates(speed=3.0, climb=1.0, yaw_rate=1.0).setpoint(Functions(roll=-0.5, pitch=1.0, throttle=1.0, yaw=0.25))
    assert (sp.forward, sp.right, sp.down, sp.yaw_rate) == (3.0, -1.5, -1.0, 0.25)  # throttle up = climb = -down


ARM = Functions(throttle=-1.0, yaw=1.0)
DISARM = Functions(throttle=-1.0, yaw=-1.0)


def test_arming_needs_the_gesture_held_two_seconds():
    g = StickGestures(GestureRules(hold_s=2.0))
    assert g.update(ARM, Phase.DISARMED, 10.0) is Action.NONE
    assert g.update(ARM, Phase.DISARMED, 11.9) is Action.NONE
    assert g.update(ARM, Phase.DISARMED, 12.0) is Action.ARM
    assert g.update(ARM, Phase.DISARMED, 13.0) is Action.NONE  # once per gesture, however long it is held


def test_a_broken_hold_starts_again():
    g = StickGestures(GestureRules(hold_s=2.0))
    g.update(ARM, Phase.DISARMED, 0.0)
    g.update(Functions(throttle=-1.0, yaw=0.5), Phase.DISARMED, 1.5)  # the yaw came off the corner
    assert g.update(ARM, Phase.DISARMED, 2.5) is Action.NONE
    assert g.update(ARM, Phase.DISARMED, 4.5) is Action.ARM


def test_disarm_only_on_the_ground_and_takeoff_on_throttle():
    g = StickGestures(GestureRules(hold_s=2.0, takeoff_throttle=0.5))
    g.update(DISARM, Phase.FLYING, 0.0)
    assert g.update(DISARM, Phase.FLYING, 3.0) is Action.LAND  # never a disarm in the air: the throttle lands
    assert g.update(DISARM, Phase.ARMED, 3.0) is Action.NONE
    assert g.update(DISARM, Phase.ARMED, 5.0) is Action.DISARM
    assert g.update(Functions(throttle=0.4), Phase.ARMED, 6.0) is Action.NONE
    assert g.update(Functions(throttle=0.6), Phase.ARMED, 6.1) is Action.TAKEOFF
    assert g.update(ARM, Phase.FLYING, 7.0) is Action.NONE


def test_throttle_held_down_in_the_air_lands():
    g = StickGestures(GestureRules(hold_s=2.0, land_hold_s=3.0))
    assert g.update(Functions(throttle=-1.0), Phase.FLYING, 0.0) is Action.NONE
    assert g.update(Functions(throttle=-1.0), Phase.FLYING, 2.9) is Action.NONE  # a fast descent is no landing
    assert g.update(Functions(throttle=-1.0), Phase.FLYING, 3.0) is Action.LAND


def test_buttons_act_at_once():
    g = StickGestures(GestureRules())
    assert g.update(Functions(buttons=frozenset({Button.ARM})), Phase.DISARMED, 0.0) is Action.ARM
    assert g.update(Functions(buttons=frozenset({Button.LAND})), Phase.FLYING, 1.0) is Action.LAND
    assert g.update(Functions(buttons=frozenset({Button.LAND})), Phase.ARMED, 2.0) is Action.NONE


def tele(epoch: int, armed: bool, airborne: bool, outcomes: list[Outcome] | None = None) -> Telemetry:
    return Telemetry(header=Header(seq=1, capture_time=1.0), link=LinkState.CONNECTED, armed=armed,
                     airborne=airborne, control_epoch=epoch, outcomes=outcomes or [])


def pilot() -> RcPilot:
    return RcPilot(StickMap(deadband=0.0, expo=0.0), Rates(), StickGestures(GestureRules(hold_s=2.0)))


def test_pilot_consents_by_arming_and_after_an_interruption_by_centring():
    p = pilot()
    p.on_telemetry(tele(7, armed=False, airborne=False))
    p.on_sticks(Sticks(left_y=-1.0, left_x=1.0), 0.0)
    p.on_sticks(Sticks(left_y=-1.0, left_x=1.0), 2.0)
    cmd = p.command(Header(seq=1, capture_time=1.0))
    assert (cmd.action, cmd.control_epoch, cmd.source) == (Action.ARM, 7, CommandSource.RC)
    p.on_telemetry(tele(7, armed=True, airborne=True))
    p.on_sticks(Sticks(right_y=0.5), 4.0)  # the action has ridden long enough: the sticks fly
    cmd = p.command(Header(seq=2, capture_time=1.0))
    assert cmd.action is Action.NONE and cmd.setpoint.forward == 1.5 and cmd.control_epoch == 7
    p.on_telemetry(tele(9, armed=True, airborne=True))  # interrupted: flightlink drew a new epoch
    p.on_sticks(Sticks(right_y=0.5), 4.1)
    cmd = p.command(Header(seq=3, capture_time=1.0))
    assert cmd.setpoint.is_zero() and cmd.control_epoch == 7 and "centre" in cmd.note
    p.on_sticks(Sticks(), 4.2)  # centred: the pilot takes the vehicle again
    p.on_sticks(Sticks(right_y=0.5), 4.3)
    cmd = p.command(Header(seq=4, capture_time=1.0))
    assert cmd.control_epoch == 9 and cmd.setpoint.forward == 1.5


def test_an_action_stops_riding_once_flightlink_answers():
    p = pilot()
    p.on_telemetry(tele(7, armed=True, airborne=False))
    p.on_sticks(Sticks(left_y=1.0), 0.0)  # throttle up: take off
    cmd = p.command(Header(seq=1, capture_time=1.0))
    assert cmd.action is Action.TAKEOFF and cmd.height == 2.0
    answer = Outcome(command_id=cmd.command_id, source=CommandSource.RC, action=Action.TAKEOFF, ok=True,
                     message="took off", time=1.0)
    p.on_telemetry(tele(7, armed=True, airborne=True, outcomes=[answer]))
    assert p.command(Header(seq=2, capture_time=1.0)).action is Action.NONE


def test_nothing_flies_on_the_ground():
    p = pilot()
    p.on_telemetry(tele(7, armed=True, airborne=False))
    p.on_sticks(Sticks(right_y=1.0), 0.0)
    assert p.command(Header(seq=1, capture_time=1.0)).setpoint.is_zero()
