"""flightlink's pure core: source selection, once-only actions, silence rules, limits, stick mapping, and the
action procedures against the simulated copter's core (in process, no MAVLink)."""

from __future__ import annotations

import dataclasses
import enum
import math

from common.mavlink import CopterMode, MavResult
from common.messages import Action, Command, CommandSource, Header, LinkState, Setpoint
from common.stats import RateMeter
from services.flightlink import procedures, setpoints
from services.flightlink.gate import Gate, Silence
from services.flightlink.procedures import Cmd
from services.flightlink.setpoints import Limits
from services.flightlink.vehicle import VehicleState
from services.sim.core import Copter, CopterParams, stick_fraction

ARB, CON = CommandSource.ARBITER, CommandSource.CONSOLE
WALL0 = 1_800_000_000.0  # the fake wall clock: WALL0 + the fake monotonic clock
EPOCH = 1000  # the first epoch of a gate built by `gate()`
# the gate's timings in these tests (flightlink's configuration gives the real ones)
GATE = {"hover_after_s": 0.3, "land_after_s": 5.0, "console_hold_s": 3.0, "limits": Limits(), "max_age_s": 0.25,
        "future_skew_s": 0.25}


def gate(**kw) -> Gate:
    """A Gate whose epochs are 1000, 1001, ... (predictable, unlike the real random ones)."""
    epochs = iter(range(EPOCH, EPOCH + 1000))
    return Gate(epoch=lambda: next(epochs), **{**GATE, **kw})


class Sender:
    """One sending process: its own session, a rising seq, headers stamped on the fake wall clock when sent."""

    def __init__(self, source: CommandSource, session: int = 0, epoch: int = EPOCH):
        self.source = source
        self.session = session or (7 if source is ARB else 9)
        self.epoch = epoch
        self.seq = 0

    def __call__(self, action: Action = Action.NONE, command_id: int = 0, at: float = 0.0, **kw) -> Command:
        self.seq += 1
        fields = {k: kw.pop(k) for k in ("mode", "height") if k in kw}
        return Command(header=Header(seq=self.seq, capture_time=WALL0 + at, stamps={self.source.value: WALL0 + at}),
                       source=self.source, session=self.session, control_epoch=self.epoch, action=action,
                       command_id=command_id, setpoint=Setpoint(**kw), **fields)


def feed(g: Gate, c: Command, now: float):
    """Deliver `c` at fake time `now` (monotonic `now`, wall `WALL0 + now`)."""
    return g.on_command(c, now, WALL0 + now)


def send(g: Gate, sender: Sender, now: float, action: Action = Action.NONE, command_id: int = 0, **kw):
    """A Command published and delivered at `now`."""
    return feed(g, sender(action, command_id, at=now, **kw), now)


def test_discrete_action_runs_once_per_source_and_id() -> None:
    g, arb, con = gate(), Sender(ARB), Sender(CON)
    assert send(g, arb, 0.0, Action.ARM, 7).execute is not None
    for i in range(1, 40):  # repeated at 20 Hz
        assert send(g, arb, i * 0.05, Action.ARM, 7).execute is None
    assert send(g, arb, 2.0, Action.TAKEOFF, 8).execute is not None
    # the same id from another source is another action
    assert send(g, con, 2.1, Action.LAND, 8).execute is not None


def test_console_wins_over_the_arbiter_while_it_speaks_and_shortly_after() -> None:
    g, arb, con = gate(console_hold_s=3.0), Sender(ARB), Sender(CON)
    send(g, arb, 0.0, forward=1.0)
    assert g.following is ARB and g.setpoint(0.01).forward == 1.0
    send(g, con, 0.05, Action.HOVER, 1)
    assert g.following is CON
    d = send(g, arb, 0.1, Action.TAKEOFF, 9, forward=1.0)
    assert d.execute is None and "following console" in d.ignored
    assert g.setpoint(0.12).is_zero()  # the console's hover, not the arbiter's 1 m/s
    for i in range(60):  # the arbiter keeps streaming; the console went quiet at 0.05
        send(g, arb, 0.15 + i * 0.05, forward=1.0)
    assert g.following is ARB  # 3 s after the console's last message
    assert g.setpoint(3.2).forward == 1.0


def test_silence_hovers_then_lands_once_when_airborne() -> None:
    g, arb = gate(hover_after_s=0.3, land_after_s=5.0), Sender(ARB)
    send(g, arb, 0.0, forward=2.0)
    assert g.setpoint(0.2).forward == 2.0 and g.check_silence(0.2, True) is Silence.NONE
    assert g.setpoint(0.31).is_zero() and g.check_silence(0.31, True) is Silence.HOVER
    assert g.check_silence(5.01, True) is Silence.LAND
    assert g.check_silence(5.1, True) is Silence.HOVER  # LAND is decided once
    send(g, arb, 6.0)
    assert g.check_silence(11.1, False) is Silence.HOVER  # on the ground: nothing to land
    send(g, arb, 12.0)
    assert g.check_silence(17.1, True) is Silence.LAND  # a new command re-arms the rule


def test_limits_clamp_keeping_the_direction() -> None:
    lim = Limits(horizontal=2.0, vertical=0.5, yaw_rate=0.3)
    sp = setpoints.clamp_setpoint(Setpoint(forward=3.0, right=4.0, down=-2.0, yaw_rate=-1.0), lim)
    assert math.isclose(math.hypot(sp.forward, sp.right), 2.0) and math.isclose(sp.forward / sp.right, 0.75)
    assert sp.down == -0.5 and sp.yaw_rate == -0.3
    g = gate(limits=lim)
    send(g, Sender(ARB), 0.0, forward=10.0)
    assert g.setpoint(0.0).forward == 2.0


def test_rc_mapping_is_what_the_copter_reads_back() -> None:
    """setpoint -> PWM must invert ArduCopter's stick -> speed (same deadzones and full-stick figures)."""
    m = setpoints.RcMap()
    sp = Setpoint(forward=1.5, right=-0.8, down=-0.6, yaw_rate=0.7)
    roll, pitch, thr, yaw = setpoints.setpoint_to_rc(sp, m)
    p = CopterParams()
    assert pitch < 1500 and roll < 1500 and thr > 1500 and yaw > 1500
    assert math.isclose(-stick_fraction(pitch, p.stick_dz_us) * m.full_stick_speed, 1.5, abs_tol=0.03)
    assert math.isclose(stick_fraction(roll, p.stick_dz_us) * m.full_stick_speed, -0.8, abs_tol=0.03)
    assert math.isclose(stick_fraction(thr, p.thr_dz_us) * p.pilot_speed_up, 0.6, abs_tol=0.01)
    assert math.isclose(stick_fraction(yaw, p.yaw_dz_us) * p.pilot_yaw_rate_max, 0.7, abs_tol=0.01)
    assert setpoints.setpoint_to_rc(Setpoint()) == (1500, 1500, 1500, 1500)


def test_attitude_demand_quaternion_round_trip() -> None:
    from services.sim.link import quaternion_to_euler

    a = setpoints.setpoint_to_attitude(Setpoint(forward=1.0, right=-0.5, down=0.5, yaw_rate=0.4), 1.0, Limits(),
                                  [0.0, 0.0, 0.0])
    r, p, y = quaternion_to_euler(a.quaternion())
    assert math.isclose(r, a.roll, abs_tol=1e-9) and math.isclose(p, a.pitch, abs_tol=1e-9)
    assert math.isclose(y, a.yaw, abs_tol=1e-9) and a.pitch < 0 and a.roll < 0 and a.thrust < 0.5
    big = setpoints.setpoint_to_attitude(Setpoint(forward=50.0), 0.0, Limits(angle=math.radians(15)), [0.0, 0.0, 0.0])
    assert math.isclose(big.pitch, -math.radians(15))


# ---------------------------------------------------------------------------------------------------------
# Action procedures against the simulated copter's core


class CoreAutopilot:
    """An `Autopilot` whose vehicle is the sim core, stepped on a fake clock while the procedure waits."""

    MODES = {m.value: m.number for m in (CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.GUIDED, CopterMode.LOITER,
                                         CopterMode.RTL, CopterMode.LAND, CopterMode.POSHOLD)}

    def __init__(self, copter: Copter, drop_acks: int = 0):
        self.c = copter
        self.t = copter.now
        self.drop_acks = drop_acks
        self.acks: dict[Cmd, tuple[float, MavResult]] = {}
        self.sent: list[Cmd] = []
        self.texts: list[tuple[float, str]] = []

    def _advance(self, dt: float) -> None:
        end = self.t + dt
        while self.t < end - 1e-9:
            self.t = min(end, self.t + 0.02)
            self.c.step(self.t)
        self.texts += [(self.t, s.text) for s in self.c.drain_texts()]

    def send_command(self, cmd_: Cmd, params: tuple[float, ...]) -> float:
        self.sent.append(cmd_)
        if cmd_ is Cmd.ARM_DISARM:
            r = self.c.arm() if params[0] else self.c.disarm()
        elif cmd_ is Cmd.TAKEOFF:
            r = self.c.takeoff(params[6])
        else:
            number = int(params[1])
            r = self.c.set_mode({v: k for k, v in self.MODES.items()}.get(number), number)
        self.texts += [(self.t, s.text) for s in self.c.drain_texts()]
        if self.drop_acks > 0:
            self.drop_acks -= 1
        else:
            self.acks[cmd_] = (self.t, MavResult(r))
        return self.t

    def mode_number(self, name: str) -> int | None:
        return self.MODES.get(name)

    def wait_ack(self, cmd_: Cmd, sent_at: float, timeout: float) -> MavResult | None:
        self._advance(0.01)
        got = self.acks.get(cmd_)
        if got and got[0] >= sent_at:
            return got[1]
        self._advance(timeout)
        return None

    def wait_until(self, predicate, timeout: float) -> bool:
        end = self.t + timeout
        while self.t < end:
            if predicate(self.snapshot()):
                return True
            self._advance(0.05)
        return predicate(self.snapshot())

    def snapshot(self) -> VehicleState:
        c = self.c
        s = VehicleState(armed=c.armed, mode=c.mode.value, landed_state=c.landed_state.value,
                         relative_alt=c.altitude, last_heartbeat=self.t)
        s.texts.extend(self.texts)
        return s


def test_arm_refused_with_the_autopilots_reason_then_takeoff() -> None:
    copter = Copter(position_estimate_after_s=2.0)
    ap = CoreAutopilot(copter)
    cfg = procedures.ActionConfig()
    ok, msg = procedures.arm(ap, cfg)
    assert not ok and msg == "arm refused: Need Position Estimate"
    assert copter.mode.value == "GUIDED"  # it switched to GUIDED first
    ok, msg = procedures.takeoff(ap, cfg, 1.0, Limits())
    assert not ok and "not armed" in msg and Cmd.TAKEOFF not in ap.sent  # never arms by itself
    ap._advance(2.0)
    assert procedures.arm(ap, cfg) == (True, "armed in GUIDED")
    ok, msg = procedures.takeoff(ap, cfg, 1.0, Limits())
    assert ok and copter.altitude >= 0.9, msg
    ok, msg = procedures.disarm(ap, cfg)
    assert not ok and "flying" in msg and copter.armed
    assert procedures.takeoff(ap, cfg, 1.0, Limits())[1] == "takeoff refused: already flying"
    assert procedures.land(ap, cfg) == (True, "landing")
    assert ap.wait_until(lambda s: not s.armed, 10.0)


def test_lost_acks_are_retried_where_harmless_and_reported() -> None:
    ap = CoreAutopilot(Copter(), drop_acks=1)
    ok, msg = procedures.set_mode(ap, procedures.ActionConfig(), "LOITER")
    assert ok and ap.sent.count(Cmd.SET_MODE) == 2
    ap = CoreAutopilot(Copter(), drop_acks=99)
    ok, msg = procedures.set_mode(ap, procedures.ActionConfig(retries=2), "ALT_HOLD")
    assert not ok and "no COMMAND_ACK" in msg and ap.sent.count(Cmd.SET_MODE) == 3
    ok, msg = procedures.set_mode(CoreAutopilot(Copter()), procedures.ActionConfig(), "WARP")
    assert not ok and "no such ArduCopter mode" in msg


def test_unknown_mode_number_is_refused_with_the_autopilots_text() -> None:
    ap = CoreAutopilot(Copter())
    ap.MODES = {**CoreAutopilot.MODES, "POSITION": 8}  # a name pymavlink knows but ArduCopter 4.7 does not fly
    ok, msg = procedures.set_mode(ap, procedures.ActionConfig(), "POSITION")
    assert not ok and msg == "mode POSITION refused: No such mode 8"


def test_stats_summary_and_rate() -> None:
    r = RateMeter()
    for i in range(101):
        r.tick(i * 0.05)
    s = r.summary(now=5.0)
    assert s["n"] == 100 and math.isclose(s["rate_hz"], 20.0) and s["std"] < 1e-6
    assert r.summary(now=14.02)["n"] == 20  # only the last 10 s count
    assert isinstance(Copter().disarm(), MavResult)  # the simulated copter answers in flightlink's vocabulary


def test_link_strings_as_pymavlink_takes_them() -> None:
    from services.flightlink.mavlink_io import split_link

    assert split_link("/dev/ttyACM0,921600") == ("/dev/ttyACM0", {"baud": 921600})
    assert split_link("/dev/serial/by-id/usb-ArduPilot") == ("/dev/serial/by-id/usb-ArduPilot", {})
    assert split_link("udpin:0.0.0.0:14550") == ("udpin:0.0.0.0:14550", {})
    device, opts = split_link("tcp:127.0.0.1:5760")
    assert device == "tcp:127.0.0.1:5760" and opts["retries"] == 0


def test_a_gone_source_hovers_at_once_but_lands_on_the_usual_timer() -> None:
    g, arb = gate(hover_after_s=0.3, land_after_s=4.0), Sender(ARB)
    send(g, arb, 0.0, forward=1.0)
    assert g.source_gone(ARB)
    assert g.setpoint(0.01).is_zero()  # not 0.3 s later
    assert g.check_silence(3.9, True) is Silence.HOVER and g.check_silence(4.01, True) is Silence.LAND
    send(g, Sender(ARB, session=8), 5.0, forward=1.0)  # restarted (a new session): its commands count again
    assert g.setpoint(5.01).forward == 1.0
    assert not g.source_gone(CON)


def test_link_is_connecting_until_the_vehicle_state_is_known_after_a_connection():
    from services.flightlink.vehicle import STATE_GRACE_S, VehicleState, link_state

    s = VehicleState(last_heartbeat=100.0, connected_at=100.0, armed=True)
    assert link_state(s, 100.1, timeout_s=3.0) is LinkState.CONNECTING  # armed, but landed state not yet heard
    s.last_landed_state = 100.2
    assert link_state(s, 100.3, timeout_s=3.0) is LinkState.CONNECTED
    quiet = VehicleState(last_heartbeat=100.0 + STATE_GRACE_S, connected_at=100.0)  # never sends the state
    assert link_state(quiet, 100.0 + STATE_GRACE_S + 0.1, timeout_s=3.0) is LinkState.CONNECTED
    assert link_state(s, 104.0, timeout_s=3.0) is LinkState.LOST
    assert link_state(VehicleState(), 1.0, timeout_s=3.0) is LinkState.CONNECTING


def test_a_vehicle_state_copy_does_not_change_with_the_original():
    s = VehicleState(armed=True, mode="GUIDED", position_ned=[1.0, 2.0, -3.0])
    s.texts.append((1.0, "PreArm: hello"))
    c = s.copy()
    assert c == s and c.texts.maxlen == s.texts.maxlen
    s.position_ned[0] = 9.0
    s.attitude.append(0.0)
    s.texts.append((2.0, "later"))
    s.armed = False
    assert c.position_ned == [1.0, 2.0, -3.0] and len(c.attitude) == 3
    assert c.texts_since(0.0) == ["PreArm: hello"] and c.armed
    # a mutable field added later must be copied too, not shared with the reader thread's live state
    for f in dataclasses.fields(VehicleState):
        v = getattr(s, f.name)
        if not isinstance(v, int | float | str | bool | enum.Enum | tuple | None):  # tuples are immutable
            assert getattr(c, f.name) is not v, f"VehicleState.copy() shares {f.name}"
