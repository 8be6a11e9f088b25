"""What flightlink writes as a set-point: the speed limits, and a body-frame velocity demand turned into each of
the three outputs (GUIDED velocity, RC sticks in LOITER, GUIDED attitude). Pure functions on plain values."""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

from common.autopilot import DEFAULT_MAX_ALTITUDE
from common.messages import Setpoint

GRAVITY = 9.80665  # m/s/s: a lean angle a accelerates the vehicle at GRAVITY * tan(a)
# The speed limits' defaults, here once: flightlink's configuration takes them from here
MAX_SPEED = 3.0  # m/s, norm of forward/right
MAX_CLIMB = 1.0  # m/s, up or down
MAX_YAW_RATE = 1.0  # rad/s
MAX_ANGLE_DEG = 20.0  # the attitude output's lean limit


class ControlOutput(enum.StrEnum):
    VELOCITY = "velocity"  # GUIDED, SET_POSITION_TARGET_LOCAL_NED body-frame velocity + yaw rate
    RC = "rc"  # LOITER, RC_CHANNELS_OVERRIDE sticks (the paper's position-hold flying)
    ATTITUDE = "attitude"  # GUIDED, SET_ATTITUDE_TARGET lean angles + climb thrust


@dataclass(frozen=True)
class Limits:
    horizontal: float = MAX_SPEED
    vertical: float = MAX_CLIMB
    yaw_rate: float = MAX_YAW_RATE
    angle: float = math.radians(MAX_ANGLE_DEG)  # attitude output: max lean
    max_height: float = DEFAULT_MAX_ALTITUDE  # take-off height, m: the ceiling


def clamp(v: float, lim: float) -> float:
    return max(-lim, min(lim, v))


def clamp_setpoint(sp: Setpoint, lim: Limits) -> Setpoint:
    """The set-point within the configured limits; the horizontal direction is kept."""
    f, r = sp.forward, sp.right
    norm = math.hypot(f, r)
    if norm > lim.horizontal:
        f, r = f * lim.horizontal / norm, r * lim.horizontal / norm
    return Setpoint(forward=f, right=r, down=clamp(sp.down, lim.vertical), yaw_rate=clamp(sp.yaw_rate, lim.yaw_rate))


@dataclass(frozen=True)
class RcMap:
    """How LOITER turns sticks into motion (ArduCopter defaults), inverted to turn a set-point into PWM."""

    full_stick_speed: float = 12.5  # LOIT_SPEED, m/s
    full_stick_climb: float = 2.5  # PILOT_SPEED_UP, m/s
    full_stick_yaw_rate: float = math.radians(202.5)  # PILOT_Y_RATE
    dz_rp: int = 20  # RC1_DZ / RC2_DZ
    dz_throttle: int = 100  # THR_DZ
    dz_yaw: int = 10  # RC4_DZ


def _pwm(fraction: float, dz: int) -> int:
    if fraction == 0.0:
        return 1500
    fraction = clamp(fraction, 1.0)
    return round(1500 + math.copysign(dz, fraction) + fraction * (500 - dz))


def setpoint_to_rc(sp: Setpoint, m: RcMap = RcMap()) -> tuple[int, int, int, int]:
    """(roll, pitch, throttle, yaw) PWM for a body-frame set-point; zero gives centred sticks (1500)."""
    roll = _pwm(sp.right / m.full_stick_speed, m.dz_rp)
    pitch = _pwm(-sp.forward / m.full_stick_speed, m.dz_rp)  # stick forward = low PWM
    throttle = _pwm(-sp.down / m.full_stick_climb, m.dz_throttle)
    yaw = _pwm(sp.yaw_rate / m.full_stick_yaw_rate, m.dz_yaw)
    return roll, pitch, throttle, yaw


def ned_to_body(north: float, east: float, yaw: float) -> tuple[float, float]:
    """A horizontal NED vector as (forward, right) for a vehicle heading `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * north + s * east, -s * north + c * east


def body_to_ned(forward: float, right: float, yaw: float) -> tuple[float, float]:
    """(north, east) of a body-frame horizontal vector for a vehicle heading `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * forward - s * right, s * forward + c * right


@dataclass(frozen=True)
class AttitudeDemand:
    roll: float
    pitch: float
    yaw: float
    thrust: float  # 0..1, 0.5 holds altitude

    def quaternion(self) -> list[float]:
        cr, sr = math.cos(self.roll / 2), math.sin(self.roll / 2)
        cp, sp = math.cos(self.pitch / 2), math.sin(self.pitch / 2)
        cy, sy = math.cos(self.yaw / 2), math.sin(self.yaw / 2)
        return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy]


@dataclass(frozen=True)
class AttitudeGains:
    """The attitude output's speed loop. A lean angle only sets an acceleration, so an open-loop lean keeps
    accelerating until drag balances it (2.65 m/s on a 1 m/s demand on a real SITL): the lean is made from the
    measured speed's error instead, which also brakes to a standstill on a zero demand."""

    speed_gain: float = 1.5  # 1/s: acceleration demanded per m/s of speed error (critically damped here)
    # 1/s: acceleration per m/s demanded, against drag. Small on purpose: on a vehicle with less drag than
    # this, the speed settles at (1 + drag_ff / speed_gain) times the demand
    drag_ff: float = 0.15
    climb_full: float = 2.5  # m/s at thrust 1: ArduCopter reads thrust as a climb demand (PILOT_SPEED_UP)
    yaw_lead_s: float = 0.5


def setpoint_to_attitude(sp: Setpoint, yaw_now: float, lim: Limits, velocity_ned: Sequence[float],
                         gains: AttitudeGains = AttitudeGains()) -> AttitudeDemand:
    """Lean toward the demanded body-frame velocity from the measured one (`velocity_ned` and the heading
    `yaw_now`): the demand within the speed limit, the lean within the lean limit, its direction kept. Thrust
    is the climb demand (0.5 holds; ArduCopter closes that loop on its own climb rate), the yaw target is led
    by the demanded rate."""
    sp = clamp_setpoint(sp, lim)
    v_f, v_r = ned_to_body(velocity_ned[0], velocity_ned[1], yaw_now)
    a_f = gains.speed_gain * (sp.forward - v_f) + gains.drag_ff * sp.forward
    a_r = gains.speed_gain * (sp.right - v_r) + gains.drag_ff * sp.right
    a, a_max = math.hypot(a_f, a_r), GRAVITY * math.tan(lim.angle)
    if a > a_max:
        a_f, a_r = a_f * a_max / a, a_r * a_max / a
    return AttitudeDemand(
        roll=math.atan2(a_r, GRAVITY),
        pitch=-math.atan2(a_f, GRAVITY),  # nose down accelerates forward
        yaw=yaw_now + sp.yaw_rate * gains.yaw_lead_s,
        thrust=max(0.0, min(1.0, 0.5 - sp.down / (2 * gains.climb_full))),
    )

