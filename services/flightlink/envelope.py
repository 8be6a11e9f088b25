"""flightlink's flight envelope, pure: an altitude ceiling above home and a radius around it.

Every set-point flightlink writes, whatever the output (velocity, RC sticks or attitude), goes through `shape`
first, so a hand, a console or a spoofed Command cannot fly the vehicle out of the envelope: the climb and the
outward speed shrink to zero at the limit, and beyond it (a lowered ceiling, an overshoot, wind) the vehicle is
brought back. The autopilot's own fence (`common.autopilot.recommended_fence`) sits just outside, as a backstop.

No I/O here: functions of a body-frame `Setpoint` and the `VehicleState` flightlink hears.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.autopilot import DEFAULT_MAX_ALTITUDE, DEFAULT_MAX_RADIUS
from common.messages import Setpoint
from services.flightlink.setpoints import (
    ControlOutput,
    Limits,
    body_to_ned,
    clamp,
    clamp_setpoint,
    ned_to_body,
)
from services.flightlink.vehicle import VehicleState


@dataclass(frozen=True)
class Envelope:
    max_altitude: float = DEFAULT_MAX_ALTITUDE  # m above home (the autopilot's relative altitude)
    max_radius: float = DEFAULT_MAX_RADIUS  # m horizontally from home; 0 = no limit
    # The speed allowed toward a limit is the gain times the distance left to it: the vehicle slows from
    # (speed limit / gain) metres away, stops at the limit, and is driven back in proportion once past it.
    # The climb gain is slow enough for the autopilot's climb lag (about 0.5 s) not to carry it over the
    # ceiling. The radius is kept `radial_lead_s` ahead, where the measured velocity is taking the vehicle:
    # the output's horizontal lag (`for_output`), longer than the climb's.
    climb_gain: float = 0.7  # 1/s
    radial_gain: float = 0.5  # 1/s
    radial_lead_s: float = 0.7


# Horizontal lag behind a set-point, dead time and time constant, on a real ArduCopter 4.7 SITL: GUIDED velocity
# t63 0.73 s; LOITER sticks a 3.3 s lag (2.12 m/s, still rising, 4 s into a 3.1 m/s demand).
HORIZONTAL_LAG_S = {ControlOutput.VELOCITY: 0.7, ControlOutput.ATTITUDE: 0.7, ControlOutput.RC: 3.3}


def for_output(control: ControlOutput, max_altitude: float, max_radius: float) -> Envelope:
    return Envelope(max_altitude=max_altitude, max_radius=max_radius, radial_lead_s=HORIZONTAL_LAG_S[control])


def track_home(s: VehicleState) -> None:
    """Keep `s.home_ned` at the position where the vehicle armed (ArduCopter sets its home there too); call it
    after every update of `s`. A flightlink that first hears the vehicle already armed (restarted in flight)
    takes home where it resumed: the radius then counts from there, and the autopilot's fence still from its
    own home."""
    if not s.armed:
        s.home_ned = None
    elif s.home_ned is None and s.has_position:
        s.home_ned = (s.position_ned[0], s.position_ned[1], s.position_ned[2])


def allowed_climb(s: VehicleState, env: Envelope, lim: Limits) -> float:
    """The fastest climb allowed now, m/s (up positive): negative above the ceiling, a descent."""
    return clamp(env.climb_gain * (env.max_altitude - s.relative_alt), lim.vertical)


def shape(sp: Setpoint, s: VehicleState, env: Envelope, lim: Limits) -> Setpoint:
    """The body-frame set-point within the speed limits and the envelope: no climb beyond what
    `allowed_climb` leaves, no outward speed beyond what the distance to the radius leaves (motion along the
    circle kept), and a return toward the envelope when outside it."""
    sp = clamp_setpoint(sp, lim)
    down = max(sp.down, -allowed_climb(s, env, lim))
    forward, right = sp.forward, sp.right
    if env.max_radius > 0 and s.home_ned is not None and s.has_position:
        # kept where the vehicle will be once the autopilot has followed: else flying round the circle drifts
        # outward by the lag's worth of turn, and LOITER's slow sticks carry it over
        north = s.position_ned[0] + env.radial_lead_s * s.velocity_ned[0] - s.home_ned[0]
        east = s.position_ned[1] + env.radial_lead_s * s.velocity_ned[1] - s.home_ned[1]
        r = math.hypot(north, east)
        if r > 0.0:
            un, ue = north / r, east / r  # outward
            yaw = s.attitude[2]
            vn, ve = body_to_ned(forward, right, yaw)
            outward = vn * un + ve * ue
            allowed = clamp(env.radial_gain * (env.max_radius - r), lim.horizontal)
            if outward > allowed:
                tn, te = vn - outward * un, ve - outward * ue  # along the circle
                room = math.sqrt(max(0.0, lim.horizontal ** 2 - allowed ** 2))
                along = math.hypot(tn, te)
                if along > room:  # a return takes precedence over motion along the circle
                    tn, te = tn * room / along, te * room / along
                forward, right = ned_to_body(tn + allowed * un, te + allowed * ue, yaw)
    return Setpoint(forward=forward, right=right, down=down, yaw_rate=sp.yaw_rate)
