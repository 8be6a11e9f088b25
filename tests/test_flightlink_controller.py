"""flightlink's controller flown on a fake clock against a fake autopilot: which set-point goes out and how,
when it goes out, the silence LAND, the hover and take-off procedures, the arm refusal, the queues, the
Telemetry, and that writers on several threads never interleave."""

from __future__ import annotations

import itertools
import logging
import threading
import time

import pytest

from common.mavlink import CopterMode, MavResult
from common.messages import Action, CommandSource, LinkState, Setpoint
from services.flightlink import envelope
from services.flightlink.controller import CENTRED, Controller, Queue, Write, choose_write, queue_for
from services.flightlink.main import FlightlinkConfig
from services.flightlink.procedures import Cmd
from services.flightlink.setpoints import ControlOutput, setpoint_to_rc
from services.flightlink.vehicle import VehicleState
from tests.test_flightlink_core import ARB, CON, EPOCH, WALL0, Sender

GUIDED, LOITER, LAND, ALT_HOLD = CopterMode.GUIDED, CopterMode.LOITER, CopterMode.LAND, CopterMode.ALT_HOLD
SAFE_PARAMS = {"FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 3.0, "MAV_GCS_SYSID": 255.0}


class Clock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


class FakeLink:
    """An autopilot that does at once what it is asked, and records every set-point written."""

    def __init__(self, clock: Clock):
        self.clock = clock
        self.s = VehicleState(link=LinkState.CONNECTED, armed=True, mode=GUIDED.value, mode_number=GUIDED.number,
                              landed_state="IN_AIR", relative_alt=2.0, has_position=True)
        self.writes: list[tuple[float, str, tuple]] = []
        self.commands: list[tuple[Cmd, tuple[float, ...]]] = []
        self.params: dict[str, float | None] = dict(SAFE_PARAMS)
        self.while_waiting = lambda: None  # called while a procedure waits on the vehicle

    def fly(self, mode: CopterMode = GUIDED, airborne: bool = True, armed: bool = True) -> None:
        self.s.mode, self.s.mode_number, self.s.armed = mode.value, mode.number, armed
        self.s.landed_state = "IN_AIR" if airborne else "ON_GROUND"

    def kinds(self) -> list[str]:
        return [kind for _, kind, _ in self.writes]

    # set-points
    def _write(self, kind: str, *values) -> bool:
        self.writes.append((self.clock.t, kind, values))
        return True

    def send_velocity(self, forward: float, right: float, down: float, yaw_rate: float) -> bool:
        return self._write("velocity", forward, right, down, yaw_rate)

    def send_attitude(self, q: list[float], thrust: float) -> bool:
        return self._write("attitude", *q, thrust)

    def send_rc(self, roll: int, pitch: int, throttle: int, yaw: int) -> bool:
        return self._write("rc", roll, pitch, throttle, yaw)

    def release_rc(self) -> bool:
        return self._write("release")

    # the procedures' commands
    def send_command(self, cmd: Cmd, params: tuple[float, ...]) -> float:
        self.commands.append((cmd, params))
        if cmd is Cmd.SET_MODE:
            self.fly(CopterMode.of_number(int(params[1])), self.s.airborne, self.s.armed)
        elif cmd is Cmd.ARM_DISARM:
            self.s.armed = bool(params[0])
        elif cmd is Cmd.TAKEOFF:
            self.s.landed_state, self.s.relative_alt = "IN_AIR", params[6]
        return self.clock.t

    def mode_number(self, name: str) -> int | None:
        try:
            return CopterMode(name).number
        except ValueError:
            return None

    def wait_ack(self, cmd: Cmd, sent_at: float, timeout: float) -> MavResult | None:
        return MavResult.ACCEPTED

    def wait_until(self, predicate, timeout: float) -> bool:
        self.clock.t += 0.05  # the vehicle takes a moment
        self.while_waiting()
        return predicate(self.s)

    def snapshot(self) -> VehicleState:
        return self.s.copy()

    def wait_params(self, timeout: float) -> bool:
        return True

    def watched_params(self) -> dict[str, float | None]:
        return dict(self.params)


class Rig:
    """A controller with flightlink's default settings (as its configuration gives them) on a fake clock."""

    def __init__(self, link: type[FakeLink] | None = None, **config):
        self.clock = Clock(99.0)
        self.ap = (link or FakeLink)(self.clock)
        self.woken = 0
        epochs = itertools.count(EPOCH)
        self.ctl = Controller(FlightlinkConfig(**config).settings(), self.ap, clock=self.clock,
                              wall=lambda: WALL0 + self.clock.t, log=logging.getLogger("test.flightlink"),
                              next_seq=itertools.count(1).__next__, wake=self._wake, epoch=lambda: next(epochs))
        self.arb, self.con = Sender(ARB), Sender(CON)
        self.ctl.tick()  # the first look at the vehicle: the baseline of who has it
        self.clock.t = 100.0
        self.ap.writes.clear()

    def _wake(self) -> None:
        self.woken += 1

    def at(self, t: float) -> Rig:
        self.clock.t = t
        return self

    def send(self, sender: Sender, action: Action = Action.NONE, command_id: int = 0, **kw) -> Write:
        """A Command published now and delivered at once, as the shell handles it; what was written."""
        cmd = sender(action, command_id, at=self.clock.t, **kw)
        admitted = self.ctl.on_command(cmd)
        return self.ctl.output(published=WALL0 + self.clock.t) if admitted.write else Write.NONE


# ---------------------------------------------------------------------------------------------------------
# Which set-point, and how


@pytest.mark.parametrize(("control", "mode", "airborne", "taking_off", "rc_active", "want"), [
    (ControlOutput.VELOCITY, GUIDED, True, False, False, Write.VELOCITY),
    (ControlOutput.VELOCITY, GUIDED, False, False, False, Write.NONE),  # on the ground: nothing to steer
    (ControlOutput.VELOCITY, GUIDED, True, True, False, Write.NONE),  # the autopilot climbs on its own
    (ControlOutput.VELOCITY, LOITER, True, False, False, Write.NONE),
    (ControlOutput.ATTITUDE, GUIDED, True, False, False, Write.ATTITUDE),
    (ControlOutput.ATTITUDE, ALT_HOLD, True, False, False, Write.NONE),
    (ControlOutput.RC, LOITER, True, False, False, Write.RC),
    (ControlOutput.RC, ALT_HOLD, False, False, False, Write.RC),  # the pilot modes take sticks on the ground too
    (ControlOutput.RC, GUIDED, True, False, False, Write.CENTRED),  # ready for LOITER
    (ControlOutput.RC, GUIDED, True, True, True, Write.RELEASE),
    (ControlOutput.RC, LAND, True, False, True, Write.RELEASE),  # leaving the pilot modes: the sticks back
    (ControlOutput.RC, LAND, True, False, False, Write.NONE),
])
def test_the_output_for_each_mode_and_control(control, mode, airborne, taking_off, rc_active, want) -> None:
    s = VehicleState(armed=True, mode=mode.value, landed_state="IN_AIR" if airborne else "ON_GROUND")
    assert choose_write(control, s, taking_off, rc_active) is want


def test_velocity_demand_is_written_in_guided_and_nothing_elsewhere() -> None:
    r = Rig()
    assert r.at(100.1).send(r.arb, forward=1.0, yaw_rate=0.2) is Write.VELOCITY
    assert r.ap.writes[-1] == (100.1, "velocity", (1.0, 0.0, 0.0, 0.2))
    r.ap.fly(GUIDED, airborne=False)
    assert r.at(100.2).send(r.arb, forward=1.0) is Write.NONE
    r.ap.s.link = LinkState.LOST
    r.ap.fly(GUIDED)
    assert r.at(100.3).send(r.arb, forward=1.0) is Write.NONE
    r.ap.s.link = LinkState.CONNECTED
    r.ap.fly(GUIDED, armed=False)
    assert r.at(100.4).send(r.arb, forward=1.0) is Write.NONE
    assert len(r.ap.writes) == 1


def test_the_demand_is_limited_and_shaped_by_the_envelope() -> None:
    r = Rig(max_altitude=10.0)
    r.ap.s.relative_alt = 10.0  # at the ceiling: no climb
    r.at(100.1).send(r.arb, forward=9.0, down=-1.0)
    _, kind, (forward, right, down, _yaw) = r.ap.writes[-1]
    assert kind == "velocity" and forward == 3.0 and down == 0.0  # the 3 m/s default limit


def test_rc_output_flies_sticks_in_loiter_and_gives_them_back_in_land() -> None:
    r = Rig(control=ControlOutput.RC)
    r.ap.fly(LOITER)
    r.ctl.authority.asked_mode(LOITER.number, r.clock.t)  # flightlink's own LOITER (its take-off hand-over)
    assert r.ctl.tick().write is Write.RC  # a keepalive
    r.ap.writes.clear()
    assert r.at(100.1).send(r.arb, forward=1.5) is Write.RC
    assert r.ap.writes[-1][2] == setpoint_to_rc(Setpoint(forward=1.5)) and r.ctl.rc_active
    r.ctl.authority.asked_mode(LAND.number, r.clock.t)
    r.ap.fly(LAND)
    r.ctl.tick()
    assert r.at(100.2).send(r.arb) is Write.RELEASE and not r.ctl.rc_active
    assert r.at(100.3).send(r.arb) is Write.NONE
    assert r.ap.kinds() == ["rc", "release"]


def test_a_mode_set_by_another_gets_no_setpoint_and_its_sticks_back() -> None:
    r = Rig(control=ControlOutput.RC)
    assert r.at(100.1).send(r.arb, forward=1.0) is Write.CENTRED and r.ctl.rc_active
    r.ap.fly(LOITER)  # the RC pilot's switch, not ours
    tick = r.at(100.2).ctl.tick()
    assert "mode LOITER set by another" in tick.interruption and r.ctl.authority.foreign_mode == "LOITER"
    assert tick.write is Write.RELEASE  # at once, then nothing
    for i in range(10):
        assert r.at(100.4 + i * 0.05).send(r.arb, forward=1.0) is Write.NONE
        r.ctl.tick()
    assert r.ap.kinds() == ["rc", "release"] and not r.ctl.rc_active
    # and nothing switches it back: a hover is refused, the silence rule does not land it
    ok, msg = r.ctl.run(r.arb(Action.HOVER, 5, at=r.clock.t))
    assert not ok and "not switching back from LOITER" in msg and not r.ap.commands
    assert all(r.at(100.9 + i).ctl.tick().land is None for i in range(10))


# ---------------------------------------------------------------------------------------------------------
# When it goes out


def test_keepalive_every_period_without_commands_and_not_doubled_while_they_stream() -> None:
    r = Rig()  # 20 Hz set-points at least, 50 Hz at most
    r.at(100.0).send(r.arb, forward=1.0)
    for i in range(1, 200):  # the loop wakes every 5 ms; no Command after the first
        r.at(100.0 + i * 0.005).ctl.tick()
    times = [t for t, _, _ in r.ap.writes]
    # silent: a keepalive one period after the last write (zero once the hover timeout is past); the first
    # with the slack of a stream that may just be late
    gaps = [round(b - a, 6) for a, b in zip(times, times[1:], strict=False)]
    assert len(gaps) > 10 and 0.0625 <= gaps[0] <= 0.0675 and all(0.05 <= g <= 0.055 for g in gaps[1:]), gaps
    r.ap.writes.clear()
    # streaming at 20 Hz, every other Command 8 ms late: every write is a Command's, none a keepalive's
    commands = [102.0 + i * 0.05 + (0.008 if i % 2 else 0.0) for i in range(40)]
    last = r.clock.t
    for t_cmd in commands:
        while last + 0.005 < t_cmd:
            last += 0.005
            r.at(last).ctl.tick()
        r.at(t_cmd).send(r.arb, forward=1.0)
        last = t_cmd
    assert [t for t, _, _ in r.ap.writes if t >= commands[0]] == commands


def test_a_command_storm_is_written_at_the_cap_and_the_newest_goes_out_at_the_next_slot() -> None:
    r = Rig()  # --max-setpoint-hz 50
    written = []
    for i in range(2000):  # 2,000 Commands in 2 s
        r.clock.t = 100.0 + i * 0.001
        if r.send(r.arb, forward=(i % 7) / 7) is not Write.HELD:
            written.append(r.clock.t)
        r.ctl.tick()
    times = [t for t, _, _ in r.ap.writes]
    assert 95 <= len(times) <= 101, len(times)
    assert all(b - a >= 0.02 - 1e-9 for a, b in zip(times, times[1:], strict=False))
    assert r.woken > 0  # the set-point loop is told a demand waits
    # a held demand goes out at the cap's next slot, with the newest value
    r.at(110.0).send(r.arb, forward=0.5)
    assert r.at(110.005).send(r.arb, forward=0.25) is Write.HELD
    assert r.at(110.01).ctl.tick().write is Write.NONE and r.ap.writes[-1][2][0] == 0.5
    assert r.at(110.02).ctl.tick().write is Write.VELOCITY and r.ap.writes[-1] == (110.02, "velocity",
                                                                                    (0.25, 0.0, 0.0, 0.0))


def test_wait_is_bounded_by_the_period_and_shorter_for_a_held_demand() -> None:
    r = Rig()
    r.at(100.0).send(r.arb, forward=1.0)
    assert r.ctl.wait_s() == pytest.approx(0.05)  # just written: at most a period
    assert r.at(100.005).send(r.arb, forward=1.0) is Write.HELD
    assert r.ctl.wait_s() == pytest.approx(0.015)  # the cap's next slot
    r.at(101.0)
    assert r.ctl.wait_s() == pytest.approx(0.001)  # overdue: at once


# ---------------------------------------------------------------------------------------------------------
# Silence


def test_silence_hovers_then_lands_once_on_the_urgent_queue() -> None:
    r = Rig()  # --hover-after 0.3, --land-after 5
    r.at(100.1).send(r.arb, forward=1.0)
    assert r.at(100.3).ctl.tick().land is None and r.ap.writes[-1][2][0] == 1.0
    r.at(100.45).ctl.tick()
    assert r.ap.writes[-1][2] == (0.0, 0.0, 0.0, 0.0)  # the hover: a zero set-point
    lands = [tick.land for t in range(60) if (tick := r.at(100.5 + t * 0.1).ctl.tick()).land is not None]
    assert len(lands) == 1
    land = lands[0]
    assert land.action is Action.LAND and land.command_id == 0 and land.source is ARB
    assert land.note.startswith("no command for 5.") and land.note.endswith(" s: landing")
    assert queue_for(land) is Queue.URGENT
    assert r.ctl.run(land) == (True, "landing") and r.ap.s.mode == "LAND"


def test_no_silence_land_on_the_ground_or_already_landing() -> None:
    r = Rig()
    r.ap.fly(GUIDED, airborne=False)
    assert all(r.at(100.0 + t * 0.1).ctl.tick().land is None for t in range(80))
    r = Rig()
    r.ctl.authority.asked_mode(LAND.number, r.clock.t)
    r.ap.fly(LAND)
    assert all(r.at(100.0 + t * 0.1).ctl.tick().land is None for t in range(80))


def test_a_gone_arbiter_hovers_at_once() -> None:
    r = Rig()
    r.at(100.1).send(r.arb, forward=1.0)
    r.at(100.12).ctl.source_gone(CommandSource.ARBITER)
    assert r.ap.writes[-1] == (100.12, "velocity", (0.0, 0.0, 0.0, 0.0))


def test_a_gone_rc_service_hovers_at_once_and_its_liveliness_name_is_its_source() -> None:
    """flightlink watches the rc service's liveliness as the arbiter's: the name it hears must be the source it
    follows, or a killed rc service would be flown on until the silence timeout."""
    from common.keys import Service

    assert CommandSource(Service.RC.value) is CommandSource.RC
    assert CommandSource(Service.ARBITER.value) is CommandSource.ARBITER
    r = Rig()
    rc = Sender(CommandSource.RC, session=9)
    r.at(100.1).send(rc, forward=1.0)
    assert r.ap.writes[-1][1:] == ("velocity", (1.0, 0.0, 0.0, 0.0))
    r.at(100.12).ctl.source_gone(CommandSource.RC)
    assert r.ap.writes[-1] == (100.12, "velocity", (0.0, 0.0, 0.0, 0.0))


# ---------------------------------------------------------------------------------------------------------
# Admission and the queues


def test_actions_are_queued_by_urgency_and_impostors_dropped() -> None:
    r = Rig()
    d = r.ctl.on_command(r.con(Action.LAND, 1, at=r.clock.t))
    assert d.run is not None and d.queue is Queue.URGENT and d.write
    d = r.ctl.on_command(r.con(Action.TAKEOFF, 2, at=r.clock.t))
    assert d.run is not None and d.queue is Queue.ACTIONS
    r.at(104.0)  # the console's hold is over: the arbiter is followed again
    d = r.ctl.on_command(r.arb(Action.LAND, 3, at=r.clock.t))
    assert d.run is not None and d.queue is Queue.ACTIONS  # an arbiter's land waits for its take-off
    d = r.ctl.on_command(r.arb(Action.NONE, 0, at=r.clock.t - 1.0))
    assert d.refused is not None and not d.write
    impostor = Sender(CommandSource.GROUND_STATION, session=5)
    d = r.ctl.on_command(impostor(Action.LAND, 4, at=r.clock.t))
    assert d == type(d)() and not d.write
    gcs = r.ctl.ground_station_command(Action.ARM, "", 0.0, "ARM")
    assert gcs.source is CommandSource.GROUND_STATION and gcs.control_epoch == 0
    d = r.ctl.on_command(gcs)
    assert d.run is None and d.outcome  # not the source followed: ignored, and said so in Telemetry
    assert "ignored: following arbiter" in r.ctl.telemetry().outcomes[-1].message


def test_telemetry_reports_the_vehicle_the_epoch_and_the_outcomes() -> None:
    r = Rig()
    r.at(100.1).send(r.arb, forward=1.0)
    r.ctl.add_outcome(r.arb(Action.ARM, 1, at=r.clock.t), True, "armed in GUIDED")
    t = r.ctl.telemetry()
    assert t.link is LinkState.CONNECTED and t.armed and t.mode == "GUIDED" and t.following == "arbiter"
    assert t.control_epoch == EPOCH and t.interruption == "flightlink started"
    assert [(o.action, o.ok, o.message, o.time) for o in t.outcomes] == [(Action.ARM, True, "armed in GUIDED",
                                                                          WALL0 + 100.1)]
    r.ap.s.link = LinkState.LOST
    t = r.at(100.2).ctl.telemetry()
    assert t.control_epoch == EPOCH + 1 and t.interruption.startswith("link lost at ")
    details = r.ctl.details()
    assert details["control_epoch"] == EPOCH + 1 and details["gcs_failsafe"] and details["following"] == "arbiter"


# ---------------------------------------------------------------------------------------------------------
# Procedures


def test_arm_is_refused_without_the_autopilots_gcs_failsafe() -> None:
    r = Rig()
    r.ap.fly(GUIDED, airborne=False, armed=False)
    r.ap.params["FS_GCS_ENABLE"] = 0.0
    ok, msg = r.ctl.run(r.arb(Action.ARM, 1, at=r.clock.t))
    assert not ok and "FS_GCS_ENABLE is 0" in msg and "omnirace autopilot setup --link" in msg
    assert not r.ap.commands and not r.ap.s.armed
    r.ap.params.update(SAFE_PARAMS)
    assert r.ctl.run(r.arb(Action.ARM, 2, at=r.clock.t)) == (True, "armed in GUIDED")
    r = Rig(allow_no_gcs_failsafe=True)
    r.ap.fly(GUIDED, airborne=False, armed=False)
    r.ap.params.clear()
    assert r.ctl.run(r.arb(Action.ARM, 1, at=r.clock.t))[0]


def test_an_action_queued_before_an_interruption_is_refused() -> None:
    r = Rig()
    takeoff = r.arb(Action.TAKEOFF, 1, at=r.clock.t)
    r.ap.s.link = LinkState.LOST
    r.at(100.1).ctl.tick()
    r.ap.s.link = LinkState.CONNECTED
    r.at(100.2).ctl.tick()
    ok, msg = r.ctl.run(takeoff)
    assert not ok and msg.startswith("takeoff refused: interrupted: link back at ") and not r.ap.commands


def test_hover_on_the_ground_holds_nothing_and_in_the_air_takes_a_holding_mode() -> None:
    r = Rig()
    r.ap.fly(GUIDED, airborne=False)
    assert r.ctl.run(r.arb(Action.HOVER, 1, at=r.clock.t)) == (True, "hover: on the ground, nothing to hold")
    r = Rig()
    r.ctl.authority.asked_mode(ALT_HOLD.number, r.clock.t)
    r.ap.fly(ALT_HOLD)
    r.ctl.tick()
    r.ap.writes.clear()
    assert r.ctl.run(r.arb(Action.HOVER, 1, at=r.clock.t)) == (True, "hovering in GUIDED")
    assert [c for c, _ in r.ap.commands] == [Cmd.SET_MODE] and r.ap.kinds() == ["velocity"]
    assert r.ap.writes[-1][2] == (0.0, 0.0, 0.0, 0.0)
    r = Rig(control=ControlOutput.RC)
    r.ctl.authority.asked_mode(ALT_HOLD.number, r.clock.t)
    r.ap.fly(ALT_HOLD)
    r.ctl.tick()
    r.ap.writes.clear()
    assert r.ctl.run(r.arb(Action.HOVER, 1, at=r.clock.t)) == (True, "hovering in LOITER")
    assert r.ap.writes[0][1:] == ("rc", CENTRED)  # centred sticks before LOITER, or it sinks


def test_takeoff_writes_no_setpoint_while_climbing() -> None:
    r = Rig()
    r.ap.fly(GUIDED, airborne=False)
    during: list[Write] = []
    r.ap.while_waiting = lambda: during.append(r.ctl.output())
    ok, msg = r.ctl.run(r.arb(Action.TAKEOFF, 1, at=r.clock.t, height=2.0))
    assert ok and msg == "took off to 2.0 m", msg
    assert during and set(during) == {Write.NONE} and not r.ctl.taking_off
    assert r.at(r.clock.t + 0.05).ctl.output() is Write.VELOCITY  # after the climb, set-points again


def test_takeoff_in_rc_hands_over_to_loiter_on_centred_sticks() -> None:
    r = Rig(control=ControlOutput.RC)
    r.ap.fly(GUIDED, airborne=False)
    ok, msg = r.ctl.run(r.arb(Action.TAKEOFF, 1, at=r.clock.t))
    assert ok and msg == "took off to 1.5 m, mode LOITER", msg  # --takeoff-height's default
    assert r.ap.writes[-1][1:] == ("rc", CENTRED) and r.ctl.rc_active
    assert [c for c, _ in r.ap.commands] == [Cmd.TAKEOFF, Cmd.SET_MODE] and r.ap.s.mode == "LOITER"
    assert r.ctl.tick().interruption == ""  # our own LOITER: nobody else's
    r.at(100.1).send(r.arb, forward=1.0)
    assert r.ap.writes[-1][1] == "rc" and r.ctl.authority.foreign_mode == ""


def test_defaults_come_from_the_configuration() -> None:
    r = Rig(hover_after=0.5, land_after=2.0, console_hold=1.0, max_command_age=0.1, takeoff_height=3.0)
    g = r.ctl.gate
    assert (g.hover_after_s, g.land_after_s, g.console_hold_s, g.max_age_s) == (0.5, 2.0, 1.0, 0.1)
    assert r.ctl.actions.default_height == 3.0
    assert r.ctl.settings.envelope == envelope.for_output(ControlOutput.VELOCITY, 30.0, 0.0)


# ---------------------------------------------------------------------------------------------------------
# Several threads


class SlowLink(FakeLink):
    """Each write takes a while, as on a busy serial link: two writers at once would show."""

    def __init__(self, clock) -> None:
        super().__init__(clock)
        self.inside = 0
        self.overlaps = 0
        self.guard = threading.Lock()

    def _write(self, kind: str, *values) -> bool:
        with self.guard:
            self.inside += 1
            self.overlaps += self.inside > 1
        time.sleep(0.002)
        with self.guard:
            self.inside -= 1
            self.writes.append((self.clock.t, kind, values))
        return True


def test_writers_on_several_threads_never_interleave_and_the_sticks_are_given_back() -> None:
    """The shell calls `output` from the Command, set-point, action and liveliness threads; the mode flips
    between a pilot mode and LAND meanwhile. Writes never overlap, and after the last one `rc_active` says
    whether the sticks are still held: the last write was not a release exactly when it is True."""
    r = Rig(SlowLink, control=ControlOutput.RC, max_setpoint_hz=2000.0)
    ap = r.ap
    assert isinstance(ap, SlowLink)
    ap.fly(LOITER)
    stop = threading.Event()

    def writer() -> None:
        while not stop.is_set():
            r.clock.t = time.monotonic()  # the rate cap lets one through every 0.5 ms
            r.ctl.output()

    def flipper() -> None:
        for i in range(60):
            ap.fly(LOITER if i % 2 else LAND)
            time.sleep(0.003)
        stop.set()

    threads = [threading.Thread(target=writer) for _ in range(4)] + [threading.Thread(target=flipper)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10.0)
    assert not any(t.is_alive() for t in threads)
    assert ap.overlaps == 0 and len(ap.writes) > 10
    assert r.ctl.rc_active == (ap.writes[-1][1] != "release")
    kinds = ap.kinds()
    # a release follows a stick write and is never repeated: the flag and the writes agree
    assert all(not (a == b == "release") for a, b in zip(kinds, kinds[1:], strict=False))
