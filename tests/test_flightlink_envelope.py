"""flightlink's flight envelope and attitude output in closed loop around the simulated copter's core.

The loop is flightlink's set-point path on a fake clock: the copter (services.sim.core.Copter) steps at 100 Hz;
every 50 ms (flightlink's 20 Hz set-point rate) the demand goes through `envelope.shape` and the chosen output,
computed from the state flightlink last heard (one period old, its relative altitude at GLOBAL_POSITION_INT's
10 Hz), and is written through the copter's GUIDED velocity or attitude path, or as RC sticks in LOITER. Every
assertion reads the copter's own position and velocity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from common.mavlink import CopterMode, MavResult
from common.messages import LinkState, Setpoint
from services.flightlink import envelope, setpoints
from services.flightlink.envelope import Envelope
from services.flightlink.setpoints import ControlOutput, Limits
from services.flightlink.vehicle import VehicleState
from services.sim.core import Copter, Landed

DT = 0.01  # the simulated copter's step
TICKS_PER_WRITE = 5  # a set-point every 50 ms
TICKS_PER_ALTITUDE = 10  # GLOBAL_POSITION_INT (relative altitude) at 10 Hz


@dataclass
class Sample:
    t: float
    pos: list[float]
    vel: list[float]


@dataclass
class Loop:
    """One copter and flightlink's view of it."""

    output: ControlOutput
    max_altitude: float = 30.0
    max_radius: float = 0.0
    lim: Limits = field(default_factory=Limits)
    copter: Copter = field(default_factory=Copter)
    heard: VehicleState = field(default_factory=VehicleState)
    trace: list[Sample] = field(default_factory=list)
    ticks: int = 0

    def __post_init__(self) -> None:
        self.limit(self.max_altitude, self.max_radius)

    def limit(self, max_altitude: float, max_radius: float) -> None:
        self.env = envelope.for_output(self.output, max_altitude, max_radius)

    def hear(self) -> None:
        c, s = self.copter, self.heard
        s.link, s.armed, s.mode = LinkState.CONNECTED, c.armed, c.mode.value
        s.landed_state = c.landed_state.value
        s.has_position = c.has_position
        s.position_ned, s.velocity_ned = list(c.pos), list(c.vel)
        s.attitude = [c.roll, c.pitch, c.yaw]
        if self.ticks % TICKS_PER_ALTITUDE == 0:
            s.relative_alt = c.altitude
        envelope.track_home(s)

    def write(self, demand: Setpoint) -> None:
        s, c = self.heard, self.copter
        sp = envelope.shape(demand, s, self.env, self.lim)
        if self.output is ControlOutput.VELOCITY:
            assert c.set_velocity(sp.forward, sp.right, sp.down, sp.yaw_rate, body=True)
        elif self.output is ControlOutput.RC:
            c.override_rc([*setpoints.setpoint_to_rc(sp), None, None, None, None])
        else:
            att = setpoints.setpoint_to_attitude(sp, s.attitude[2], self.lim, s.velocity_ned)
            assert c.set_attitude(att.roll, att.pitch, att.yaw, att.thrust)

    def run(self, seconds: float, demand: Setpoint | None) -> list[Sample]:
        """Step for `seconds`, writing `demand` (None: nothing, as during a take-off); the copter's samples."""
        start = len(self.trace)
        for _ in range(round(seconds / DT)):
            if self.ticks % TICKS_PER_WRITE == 0:
                if demand is not None:
                    self.write(demand)  # from what was heard one period ago
                self.hear()
            self.ticks += 1
            self.copter.step(self.ticks * DT)
            self.trace.append(Sample(self.copter.now, list(self.copter.pos), list(self.copter.vel)))
        return self.trace[start:]

    def take_off(self, height: float, at: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> tuple[float, float]:
        """Arm at `at` (north, east) facing `yaw`, climb to `height`; where it armed, from the copter."""
        c = self.copter
        c.pos[0], c.pos[1], c.yaw = at[0], at[1], yaw
        assert c.set_mode(CopterMode.GUIDED.value, 4) is MavResult.ACCEPTED
        assert c.arm() is MavResult.ACCEPTED
        home = (c.pos[0], c.pos[1])
        self.run(0.1, None)
        assert c.takeoff(height) is MavResult.ACCEPTED
        for _ in range(100):
            self.run(0.5, None)
            if c.landed_state is Landed.IN_AIR and abs(c.altitude - height) < 0.05:
                break
        assert c.landed_state is Landed.IN_AIR and abs(c.altitude - height) < 0.05
        if self.output is ControlOutput.RC:  # as flightlink does: centred sticks first, then LOITER
            c.override_rc([1500, 1500, 1500, 1500, None, None, None, None])
            assert c.set_mode(CopterMode.LOITER.value, 5) is MavResult.ACCEPTED
        self.run(0.5, Setpoint())
        return home


def ground_speed(s: Sample) -> float:
    return math.hypot(s.vel[0], s.vel[1])


def distance(s: Sample, home: tuple[float, float]) -> float:
    return math.hypot(s.pos[0] - home[0], s.pos[1] - home[1])


# ---------------------------------------------------------------------------------------------------------
# Attitude output: a speed loop on the measured velocity


@pytest.mark.parametrize(("yaw", "forward", "right"), [(0.0, 1.0, 0.0), (2.0, 0.0, 1.0), (-2.5, 0.6, -0.8)])
def test_attitude_output_holds_the_demanded_speed_and_brakes_to_a_stop(yaw: float, forward: float,
                                                                       right: float) -> None:
    loop = Loop(ControlOutput.ATTITUDE)
    loop.take_off(3.0, yaw=yaw)
    demand = Setpoint(forward=forward, right=right)
    flight = loop.run(5.0, demand)
    assert max(map(ground_speed, flight)) <= 1.2
    end = flight[-1]
    assert ground_speed(end) > 0.8  # it does fly the demand, in its direction
    c, s = math.cos(yaw), math.sin(yaw)
    want_n, want_e = c * forward - s * right, s * forward + c * right
    assert (end.vel[0] * want_n + end.vel[1] * want_e) / ground_speed(end) > 0.98
    assert abs(loop.copter.altitude - 3.0) < 0.1  # thrust 0.5 holds the height

    hover = loop.run(4.0, Setpoint())
    stopped = [x for x in hover if x.t - end.t <= 2.0]
    assert ground_speed(stopped[-1]) < 0.2
    assert all(ground_speed(x) < 0.2 for x in hover if x.t - end.t >= 2.0)
    # ArduCopter's own velocity control stops 0.75 m after a 1 m/s stop (SITL recording)
    assert math.dist(end.pos[:2], hover[-1].pos[:2]) < 1.0


def test_attitude_output_never_outruns_the_speed_limit() -> None:
    loop = Loop(ControlOutput.ATTITUDE, lim=Limits(horizontal=2.0))
    loop.take_off(3.0)
    flight = loop.run(8.0, Setpoint(forward=6.0, right=6.0))
    assert max(map(ground_speed, flight)) <= 2.0 * 1.1
    assert ground_speed(flight[-1]) > 1.6
    hover = loop.run(3.0, Setpoint())
    assert ground_speed(hover[-1]) < 0.2


# ---------------------------------------------------------------------------------------------------------
# The ceiling


@pytest.mark.parametrize("output", list(ControlOutput))
def test_a_long_climb_stops_at_the_ceiling(output: ControlOutput) -> None:
    loop = Loop(output, max_altitude=10.0)
    loop.take_off(2.0)
    flight = loop.run(60.0, Setpoint(down=-1.0))
    altitudes = [-x.pos[2] for x in flight]
    assert max(altitudes) <= 10.0 + 0.3
    assert altitudes[-1] > 9.5  # it climbed all the way to it
    # the climb was not slowed far below the ceiling: 1 m/s until about 8.5 m
    reached = next(x.t for x in flight if -x.pos[2] >= 8.0)
    assert reached - flight[0].t < 8.0


@pytest.mark.parametrize("output", list(ControlOutput))
def test_above_a_lowered_ceiling_it_descends_to_it(output: ControlOutput) -> None:
    loop = Loop(output, max_altitude=12.0)
    loop.take_off(10.0)
    loop.limit(max_altitude=5.0, max_radius=0.0)
    for demand in (Setpoint(down=-1.0), Setpoint()):  # climbing or holding, it comes down
        flight = loop.run(20.0, demand)
        settled = [-x.pos[2] for x in flight if x.t - flight[0].t >= 10.0]
        assert max(settled) <= 5.0 + 0.3 and min(settled) > 4.0


# ---------------------------------------------------------------------------------------------------------
# The radius


@pytest.mark.parametrize("output", list(ControlOutput))
def test_an_outward_run_stops_at_the_radius_and_may_still_fly_along_it(output: ControlOutput) -> None:
    loop = Loop(output, max_radius=10.0)
    home = loop.take_off(3.0, at=(5.0, -3.0), yaw=0.7)
    out = loop.run(20.0, Setpoint(forward=2.0))
    assert max(distance(x, home) for x in out) <= 10.0 + 0.5
    assert distance(out[-1], home) > 9.0
    start = out[-1].pos
    # facing outward, "right" starts along the circle: it slides round it (the outward part of a fixed
    # direction taken away as the circle turns), still within the radius
    along = loop.run(10.0, Setpoint(right=3.0))
    assert max(distance(x, home) for x in along) <= 10.0 + 0.5
    swept = abs(math.atan2(along[-1].pos[1] - home[1], along[-1].pos[0] - home[0])
                - math.atan2(start[1] - home[1], start[0] - home[0]))
    assert swept * 10.0 > 10.0  # metres along the circle in 10 s


@pytest.mark.parametrize("output", list(ControlOutput))
def test_outside_a_shrunk_radius_it_comes_back(output: ControlOutput) -> None:
    loop = Loop(output, max_radius=20.0)
    home = loop.take_off(3.0, at=(-4.0, 2.0))
    loop.run(15.0, Setpoint(right=1.5))
    assert distance(loop.trace[-1], home) > 12.0
    loop.limit(max_altitude=30.0, max_radius=5.0)
    back = loop.run(30.0, Setpoint(right=1.5))
    assert all(distance(x, home) <= 5.5 for x in back if x.t - back[0].t >= 20.0)


# ---------------------------------------------------------------------------------------------------------
# Home, and what the envelope leaves alone


def test_home_is_where_the_vehicle_armed() -> None:
    s = VehicleState(has_position=True, position_ned=[3.0, 4.0, -0.1])
    envelope.track_home(s)
    assert s.home_ned is None  # disarmed: no home yet
    s.armed = True
    envelope.track_home(s)
    assert s.home_ned == (3.0, 4.0, -0.1)
    s.position_ned = [30.0, 40.0, -10.0]
    envelope.track_home(s)
    assert s.home_ned == (3.0, 4.0, -0.1)
    s.armed = False
    envelope.track_home(s)
    s.armed = True
    envelope.track_home(s)
    assert s.home_ned == (30.0, 40.0, -10.0)  # armed again elsewhere: home moved there
    blind = VehicleState(armed=True, has_position=False)
    envelope.track_home(blind)
    assert blind.home_ned is None


def test_inside_the_envelope_or_without_a_radius_the_demand_is_flown_as_given() -> None:
    lim = Limits()
    far = VehicleState(armed=True, has_position=True, position_ned=[100.0, 0.0, -5.0], relative_alt=5.0,
                       home_ned=(0.0, 0.0, 0.0))
    sp = Setpoint(forward=2.0, right=-1.0, down=-0.5, yaw_rate=0.3)
    assert envelope.shape(sp, far, Envelope(max_altitude=30.0, max_radius=0.0), lim) == sp
    near = VehicleState(armed=True, has_position=True, position_ned=[1.0, 1.0, -5.0], relative_alt=5.0,
                        home_ned=(0.0, 0.0, 0.0))
    assert envelope.shape(sp, near, Envelope(max_altitude=30.0, max_radius=50.0), lim) == sp
    # just outside the radius, a demand toward home faster than the return is not slowed
    home_bound = Setpoint(forward=-1.5)  # facing north, 100 m north of home
    assert envelope.shape(home_bound, far, Envelope(max_radius=99.0), lim) == home_bound
    # far outside, the return is faster than the demand
    assert envelope.shape(home_bound, far, Envelope(max_radius=50.0), lim).forward < -1.5
    # a descent is always allowed, above the ceiling too
    high = VehicleState(armed=True, relative_alt=40.0)
    assert envelope.shape(Setpoint(down=1.0), high, Envelope(max_altitude=30.0), lim).down == 1.0
