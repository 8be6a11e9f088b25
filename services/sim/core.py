"""The simulated ArduCopter, pure: a point-mass quadrotor and ArduCopter's mode logic, on an injected clock.

No I/O here. `services.sim.link` turns MAVLink packets into calls on `Copter` and its state into packets. Times are
seconds on the caller's clock (`step(now)`); nothing reads the wall clock, so unit tests run scenarios in
microseconds.

The figures in `CopterParams` come from the real ArduCopter 4.7 SITL recordings in shared/data/ardupilot
(`characteristics.json`) and its parameter list. The model is deliberately simple: every controlled axis
(horizontal velocity, climb rate, yaw rate) is a first-order lag behind a dead time, fitted to the measured t63
and t95, with an acceleration limit. It reproduces the measured step times to within about 20 %, the stick
gains, timeouts, landing speed and disarm timing to within about 10 % (`tests/test_sim_core.py` checks this
against the recordings). It does not reproduce the jerk-limited S-shape, overshoot or ringing, and there is
no wind, so a zero velocity demand holds position exactly.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

G = 9.80665


class Mode(enum.StrEnum):
    """The ArduCopter flight modes this simulator flies (names as ArduCopter reports them)."""

    STABILIZE = "STABILIZE"
    ALT_HOLD = "ALT_HOLD"
    GUIDED = "GUIDED"
    LOITER = "LOITER"
    RTL = "RTL"
    LAND = "LAND"
    POSHOLD = "POSHOLD"


# Modes whose arming needs a position estimate (ArduCopter's "Need Position Estimate" pre-arm failure).
NEEDS_POSITION = frozenset({Mode.GUIDED, Mode.LOITER, Mode.POSHOLD, Mode.RTL})
# Modes that fly the pilot's sticks (RC input or RC_CHANNELS_OVERRIDE).
PILOT_MODES = frozenset({Mode.STABILIZE, Mode.ALT_HOLD, Mode.LOITER, Mode.POSHOLD})
NOT_ARMABLE = frozenset({Mode.LAND, Mode.RTL})


class Result(enum.StrEnum):
    """A command's answer, named like MAV_RESULT_* (the link maps the names onto the MAVLink enum)."""

    ACCEPTED = "ACCEPTED"
    TEMPORARILY_REJECTED = "TEMPORARILY_REJECTED"
    DENIED = "DENIED"
    UNSUPPORTED = "UNSUPPORTED"
    FAILED = "FAILED"


class Landed(enum.StrEnum):
    """Named like MAV_LANDED_STATE_*."""

    ON_GROUND = "ON_GROUND"
    IN_AIR = "IN_AIR"
    TAKEOFF = "TAKEOFF"
    LANDING = "LANDING"


class Severity(enum.StrEnum):
    """Named like MAV_SEVERITY_*."""

    CRITICAL = "CRITICAL"
    WARNING = "WARNING"
    INFO = "INFO"


@dataclass(frozen=True)
class CopterParams:
    """Measured behaviour of ArduCopter 4.7 SITL (characteristics.json) and its parameters (params.csv)."""

    # GUIDED velocity: north/east steps t63 ~0.73 s, t95 1.4-1.8 s; first-order fit 0.25 s dead + 0.45 s lag
    h_dead_s: float = 0.25
    h_tau_s: float = 0.45
    h_accel_max: float = 2.5  # WPNAV_ACCEL 250 cm/s/s
    # GUIDED climb step t63 0.50 s, t95 0.76 s
    v_dead_s: float = 0.38
    v_tau_s: float = 0.13
    # GUIDED yaw-rate step t63 0.29 s, t95 0.39 s
    yaw_dead_s: float = 0.23
    yaw_tau_s: float = 0.055
    auto_yaw_rate_max: float = 1.3  # nose turns toward the travel direction (WP_YAW_BEHAVIOR 2), ~71 deg/s seen
    guid_timeout_s: float = 3.0  # GUID_TIMEOUT
    # take-off: climb starts 3.8 s after arming (spool-up) or 1.45 s after the ACK when armed long before
    spool_up_s: float = 3.3
    takeoff_delay_s: float = 1.0
    takeoff_climb_max: float = 1.25
    takeoff_kp: float = 1.1
    # LOITER sticks: pitch 1350 -> 0.68/1.31/1.78/2.12 m/s after 1/2/3/4 s: a 3.1 m/s target behind a 3.3 s lag
    stick_dz_us: int = 20  # RC1_DZ / RC2_DZ
    loiter_speed_full_stick: float = 11.45  # m/s at full deflection, fitted (LOIT_SPEED 12.5 less the deadzone)
    loiter_dead_s: float = 0.18
    loiter_tau_s: float = 3.3
    loiter_brake_delay_s: float = 1.0  # LOIT_BRK_DELAY: coasting before the brake
    loiter_coast_tau_s: float = 5.0
    loiter_brake_tau_s: float = 0.05
    # the brake (LOIT_BRK_ACCEL 2.5, reached through LOIT_BRK_JERK) averages ~1 m/s/s: 1.7 m/s to 0 in ~1.8 s
    loiter_brake_accel: float = 0.95
    # pilot climb: throttle 1700 -> 0.63 m/s, t63 0.66 s, t95 1.14 s; 1000 -> 2.5 m/s down
    thr_dz_us: int = 100  # THR_DZ
    pilot_speed_up: float = 2.5  # PILOT_SPEED_UP (PILOT_SPEED_DN 0 = the same)
    pilot_v_dead_s: float = 0.415
    pilot_v_tau_s: float = 0.243
    # pilot yaw: 1700 -> 1.375 rad/s
    yaw_dz_us: int = 10
    pilot_yaw_rate_max: float = math.radians(202.5)  # PILOT_Y_RATE
    pilot_yaw_dead_s: float = 0.32
    pilot_yaw_tau_s: float = 0.07
    # STABILIZE / ALT_HOLD: the sticks lean the copter; without position hold it drifts
    angle_max: float = math.radians(30.0)  # ANGLE_MAX 3000 cdeg
    drag_per_s: float = 0.35
    angle_tau_s: float = 0.15  # ATC_INPUT_TC
    # LAND: 0.49 m/s (LAND_SPEED 50 cm/s), descent starts 0.21 s after the command,
    # ON_GROUND 1.6 s after touchdown, disarmed 2.1 s after touchdown
    land_speed: float = 0.5
    land_detect_s: float = 1.6
    land_disarm_s: float = 2.1
    disarm_delay_s: float = 10.0  # DISARM_DELAY: armed on the ground with the throttle low
    rc_override_time_s: float = 3.0  # RC_OVERRIDE_TIME
    rtl_speed: float = 5.0
    # what SITL's own RC receiver gives when nothing overrides it (ch1..ch8)
    receiver: tuple[int, ...] = (1500, 1500, 1000, 1500, 1800, 1000, 1000, 1800)
    battery_full_v: float = 12.6
    battery_empty_v: float = 10.5
    battery_capacity_s: float = 1200.0  # flight seconds from full to empty


class Lag:
    """A first-order lag behind a dead time, optionally acceleration-limited: one controlled axis."""

    def __init__(self, value: float = 0.0):
        self.value = value
        self._targets: deque[tuple[float, float]] = deque()  # (time, target), oldest first
        self._effective = value

    def set(self, now: float, target: float) -> None:
        if not self._targets or self._targets[-1][1] != target:
            self._targets.append((now, target))

    def reset(self, value: float = 0.0) -> None:
        self.value = value
        self._effective = value
        self._targets.clear()

    def update(self, now: float, dt: float, dead: float, tau: float, accel_max: float | None = None) -> float:
        while self._targets and self._targets[0][0] <= now - dead:
            self._effective = self._targets.popleft()[1]
        rate = (self._effective - self.value) / max(tau, dt)
        if accel_max is not None:
            rate = max(-accel_max, min(accel_max, rate))
        self.value += rate * dt
        return self.value


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def stick_fraction(pwm: int, dz_us: int) -> float:
    """A stick's deflection in [-1, 1] from its PWM, with ArduPilot's deadzone around 1500."""
    d = pwm - 1500
    if abs(d) <= dz_us:
        return 0.0
    return max(-1.0, min(1.0, (d - math.copysign(dz_us, d)) / (500 - dz_us)))


def pilot_climb_rate(throttle_pwm: int, p: CopterParams) -> float:
    """Climb (m/s, up positive) demanded by the throttle stick in ALT_HOLD/LOITER/POSHOLD."""
    return stick_fraction(throttle_pwm, p.thr_dz_us) * p.pilot_speed_up


@dataclass
class StatusText:
    severity: Severity
    text: str


@dataclass
class VelocityTarget:
    north: float
    east: float
    down: float
    yaw_rate: float | None  # None: the nose follows the travel direction
    time: float


@dataclass
class AttitudeTarget:
    roll: float
    pitch: float
    yaw: float
    thrust: float
    time: float


@dataclass
class Copter:
    """One simulated ArduCopter. Call `step(now)` regularly; command methods answer like ArduCopter does."""

    params: CopterParams = field(default_factory=CopterParams)
    position_estimate_after_s: float = 0.0  # "Need Position Estimate" until then (40 s on a real SITL)
    start: float = 0.0

    def __post_init__(self) -> None:
        self.now = self.start
        self.mode = Mode.STABILIZE
        self.armed = False
        self.armed_at = -math.inf
        self.landed = True
        self.landed_state = Landed.ON_GROUND
        self.pos = [0.0, 0.0, 0.0]  # NED metres from the origin; the ground is down = 0
        self.vel = [0.0, 0.0, 0.0]
        self.acc = [0.0, 0.0, 0.0]
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.roll = 0.0
        self.pitch = 0.0
        self._vn, self._ve, self._vd, self._yr = Lag(), Lag(), Lag(), Lag()
        self._angle_roll, self._angle_pitch = Lag(), Lag()
        self.texts: deque[StatusText] = deque(maxlen=64)
        self.velocity_target: VelocityTarget | None = None
        self.attitude_target: AttitudeTarget | None = None
        self.takeoff_height: float | None = None
        self._takeoff_at = math.inf
        self.rc_override: list[int | None] = [None] * 8
        self.rc_override_time = -math.inf
        self._centred_since: float | None = None
        self._touchdown_at: float | None = None
        self._on_ground_since: float | None = self.now
        self._flight_s = 0.0

    # ---------------------------------------------------------------------------------------------------
    # state

    @property
    def has_position(self) -> bool:
        return self.now - self.start >= self.position_estimate_after_s

    @property
    def altitude(self) -> float:
        return -self.pos[2]

    def rc_channels(self) -> list[int]:
        """The RC input ArduCopter uses now: overrides while fresh, else the receiver."""
        fresh = self.now - self.rc_override_time <= self.params.rc_override_time_s
        out = []
        for i, rx in enumerate(self.params.receiver):
            ov = self.rc_override[i] if fresh else None
            out.append(ov if ov is not None else rx)
        return out

    def battery(self) -> tuple[float, int]:
        p = self.params
        frac = max(0.0, 1.0 - self._flight_s / p.battery_capacity_s)
        return p.battery_empty_v + frac * (p.battery_full_v - p.battery_empty_v), round(frac * 100)

    def _say(self, text: str, severity: Severity = Severity.INFO) -> None:
        self.texts.append(StatusText(severity, text))

    def drain_texts(self) -> list[StatusText]:
        out = list(self.texts)
        self.texts.clear()
        return out

    # ---------------------------------------------------------------------------------------------------
    # commands

    def arm(self, force: bool = False) -> Result:
        if self.armed:
            return Result.ACCEPTED  # ArduCopter accepts arming an armed vehicle, silently
        if not force:
            if self.mode in NOT_ARMABLE:
                self._say("Arm: Mode not armable", Severity.CRITICAL)
                return Result.FAILED
            if self.mode in NEEDS_POSITION and not self.has_position:
                self._say("Arm: Need Position Estimate", Severity.CRITICAL)
                return Result.FAILED
            thr = self.rc_channels()[2]
            manual = self.mode is Mode.STABILIZE
            if (manual and thr > self.params.receiver[2] + 30) or (
                    self.mode in PILOT_MODES and not manual and pilot_climb_rate(thr, self.params) > 0):
                self._say("Arm: Throttle too high", Severity.CRITICAL)
                return Result.FAILED
        self.armed = True
        self.armed_at = self.now
        self._on_ground_since = self.now
        self._say("Arming motors")
        return Result.ACCEPTED

    def disarm(self, force: bool = False) -> Result:
        if not self.armed:
            return Result.ACCEPTED
        if not self.landed and not force:
            return Result.FAILED  # in flight without the force magic number: refused, keeps flying
        self._disarm()
        return Result.ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.takeoff_height = None
        self._takeoff_at = math.inf
        self._say("Disarming motors")

    def takeoff(self, height: float) -> Result:
        if self.mode is not Mode.GUIDED or not self.armed or not self.landed or height <= 0:
            return Result.FAILED
        self.takeoff_height = height
        self._takeoff_at = max(self.now + self.params.takeoff_delay_s, self.armed_at + self.params.spool_up_s)
        self.velocity_target = None
        self.attitude_target = None
        self.landed_state = Landed.TAKEOFF
        return Result.ACCEPTED

    def set_mode(self, name: str | None, number: int) -> Result:
        """`name` is ArduCopter's name for `number`, if any. A mode this simulator does not fly answers like a
        number ArduCopter does not know: FAILED and "No such mode N"."""
        try:
            mode = Mode(name) if name is not None else None
        except ValueError:
            mode = None
        if mode is None:
            self._say(f"No such mode {number}", Severity.WARNING)
            return Result.FAILED
        if mode is self.mode:
            return Result.ACCEPTED
        if mode in NEEDS_POSITION and self.armed and not self.has_position:
            self._say("Mode change failed: Need Position Estimate", Severity.WARNING)
            return Result.FAILED
        self._enter(mode)
        return Result.ACCEPTED

    def _enter(self, mode: Mode) -> None:
        self.mode = mode
        self.velocity_target = None
        self.attitude_target = None
        if mode is not Mode.GUIDED:
            self.takeoff_height = None
            self._takeoff_at = math.inf
        if mode is Mode.LAND and not self.landed:
            self.landed_state = Landed.LANDING
        self._centred_since = None

    def set_velocity(self, north: float, east: float, down: float, yaw_rate: float | None,
                     body: bool = False) -> bool:
        """A GUIDED velocity set-point (body: forward/right rotated by the heading). False if not in GUIDED."""
        if self.mode is not Mode.GUIDED or not self.armed or self.landed:
            return False
        if body:
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            north, east = c * north - s * east, s * north + c * east
        self.velocity_target = VelocityTarget(north, east, down, yaw_rate, self.now)
        self.attitude_target = None
        self.takeoff_height = None
        return True

    def set_attitude(self, roll: float, pitch: float, yaw: float, thrust: float) -> bool:
        if self.mode is not Mode.GUIDED or not self.armed or self.landed:
            return False
        lim = self.params.angle_max
        self.attitude_target = AttitudeTarget(max(-lim, min(lim, roll)), max(-lim, min(lim, pitch)), yaw,
                                              max(0.0, min(1.0, thrust)), self.now)
        self.velocity_target = None
        self.takeoff_height = None
        return True

    def override_rc(self, channels: list[int | None]) -> None:
        """RC_CHANNELS_OVERRIDE from the GCS: None = leave as is (65535), 0 = release that channel."""
        for i, v in enumerate(channels[:8]):
            if v is None:
                continue
            self.rc_override[i] = None if v == 0 else max(800, min(2200, v))
        self.rc_override_time = self.now

    # ---------------------------------------------------------------------------------------------------
    # dynamics

    def step(self, now: float) -> None:
        dt = now - self.now
        if dt <= 0:
            return
        self.now = now
        p = self.params
        rc = self.rc_channels()
        hv, vd, yr = self._demand(now, rc)  # horizontal velocity target (n, e), down speed, yaw rate
        flying = self.armed and (not self.landed or self._lifting(now, vd))

        if not flying:
            for lag in (self._vn, self._ve, self._vd, self._yr):
                lag.reset()
            self.vel = [0.0, 0.0, 0.0]
            self.acc = [0.0, 0.0, 0.0]
            self.yaw_rate = 0.0
            self.roll = self.pitch = 0.0
        else:
            self._flight_s += dt
            old = list(self.vel)
            if hv is not None:
                h_dead, h_tau, h_acc = self._horizontal_gains(rc)
                self._vn.set(now, hv[0])
                self._ve.set(now, hv[1])
                self.vel[0] = self._vn.update(now, dt, h_dead, h_tau, h_acc)
                self.vel[1] = self._ve.update(now, dt, h_dead, h_tau, h_acc)
                self._lean_from_accel(old, dt)
            else:
                self._fly_angles(now, dt, rc)
            v_dead, v_tau = (p.pilot_v_dead_s, p.pilot_v_tau_s) if self.mode in PILOT_MODES else (p.v_dead_s, p.v_tau_s)
            if self.mode is Mode.LAND:
                v_dead = 0.21
            self._vd.set(now, vd)
            self.vel[2] = self._vd.update(now, dt, v_dead, v_tau)
            y_dead, y_tau = ((p.pilot_yaw_dead_s, p.pilot_yaw_tau_s) if self.mode in PILOT_MODES
                             else (p.yaw_dead_s, p.yaw_tau_s))
            self._yr.set(now, yr)
            self.yaw_rate = self._yr.update(now, dt, y_dead, y_tau)
            self.acc = [(self.vel[i] - old[i]) / dt for i in range(3)]
            for i in range(3):
                self.pos[i] += self.vel[i] * dt
            self.yaw = _wrap(self.yaw + self.yaw_rate * dt)
        self._ground(now)
        self._automatic(now, rc)

    def _lifting(self, now: float, vd: float) -> bool:
        """On the ground, armed: does anything ask to leave it (a take-off under way, climb on the stick)?"""
        if self.takeoff_height is not None:
            return now >= self._takeoff_at
        return vd < 0 and self.mode in PILOT_MODES

    def _horizontal_gains(self, rc: list[int]) -> tuple[float, float, float | None]:
        p = self.params
        if self.mode in (Mode.LOITER, Mode.POSHOLD):
            if self._centred_since is None:
                return p.loiter_dead_s, p.loiter_tau_s, None
            if self.now - self._centred_since < p.loiter_brake_delay_s:
                return 0.0, p.loiter_coast_tau_s, None
            return 0.0, p.loiter_brake_tau_s, p.loiter_brake_accel
        return p.h_dead_s, p.h_tau_s, p.h_accel_max

    def _demand(self, now: float, rc: list[int]) -> tuple[tuple[float, float] | None, float, float]:
        """(horizontal velocity target or None for angle flying, down-speed target, yaw-rate target)."""
        p = self.params
        mode = self.mode
        if mode is Mode.GUIDED:
            if self.takeoff_height is not None:
                if now < self._takeoff_at:
                    return (0.0, 0.0), 0.0, 0.0
                err = self.takeoff_height - self.altitude
                climb = max(-p.takeoff_climb_max, min(p.takeoff_climb_max, p.takeoff_kp * err))
                return (0.0, 0.0), -climb, 0.0
            vt = self.velocity_target
            if vt is not None and now - vt.time <= p.guid_timeout_s:
                yr = vt.yaw_rate
                if yr is None:
                    yr = self._auto_yaw(vt.north, vt.east)
                return (vt.north, vt.east), vt.down, yr
            at = self.attitude_target
            if at is not None:
                if now - at.time > p.guid_timeout_s:
                    return None, 0.0, 0.0  # ArduCopter levels and holds the height after GUID_TIMEOUT
                # thrust is a climb demand around 0.5 (hold); the yaw angle is approached at a bounded rate
                climb = (at.thrust - 0.5) * 2 * p.pilot_speed_up
                yaw_rate = max(-p.pilot_yaw_rate_max, min(p.pilot_yaw_rate_max, 2.0 * _wrap(at.yaw - self.yaw)))
                return None, -climb, yaw_rate
            return (0.0, 0.0), 0.0, 0.0
        if mode is Mode.LAND:
            return (0.0, 0.0), p.land_speed, 0.0
        if mode is Mode.RTL:
            d = math.hypot(self.pos[0], self.pos[1])
            if d < 0.5:
                return (0.0, 0.0), p.land_speed, 0.0
            speed = min(p.rtl_speed, 0.5 * d)
            n, e = -self.pos[0] / d * speed, -self.pos[1] / d * speed
            return (n, e), 0.0, self._auto_yaw(n, e)
        # pilot modes
        climb = pilot_climb_rate(rc[2], p)
        yaw_rate = stick_fraction(rc[3], p.yaw_dz_us) * p.pilot_yaw_rate_max
        if mode in (Mode.LOITER, Mode.POSHOLD):
            fwd = -stick_fraction(rc[1], p.stick_dz_us) * p.loiter_speed_full_stick
            right = stick_fraction(rc[0], p.stick_dz_us) * p.loiter_speed_full_stick
            if fwd == 0.0 and right == 0.0:
                if self._centred_since is None:
                    self._centred_since = now
            else:
                self._centred_since = None
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            return (c * fwd - s * right, s * fwd + c * right), -climb, yaw_rate
        return None, -climb, yaw_rate

    def _auto_yaw(self, north: float, east: float) -> float:
        if math.hypot(north, east) < 0.3:
            return 0.0
        err = _wrap(math.atan2(east, north) - self.yaw)
        return max(-self.params.auto_yaw_rate_max, min(self.params.auto_yaw_rate_max, 2.0 * err))

    def _fly_angles(self, now: float, dt: float, rc: list[int]) -> None:
        """Lean-angle flying (STABILIZE, ALT_HOLD, GUIDED attitude): tilt accelerates, drag slows."""
        p = self.params
        at = self.attitude_target
        if at is not None and self.mode is Mode.GUIDED:
            if now - at.time > p.guid_timeout_s:
                roll_t, pitch_t = 0.0, 0.0
            else:
                roll_t, pitch_t = at.roll, at.pitch
        else:
            roll_t = stick_fraction(rc[0], p.stick_dz_us) * p.angle_max
            pitch_t = stick_fraction(rc[1], p.stick_dz_us) * p.angle_max  # stick back = nose up
        self._angle_roll.set(now, roll_t)
        self._angle_pitch.set(now, pitch_t)
        self.roll = self._angle_roll.update(now, dt, 0.0, p.angle_tau_s)
        self.pitch = self._angle_pitch.update(now, dt, 0.0, p.angle_tau_s)
        a_fwd = -G * math.tan(self.pitch)
        a_right = G * math.tan(self.roll)
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        an = c * a_fwd - s * a_right - p.drag_per_s * self.vel[0]
        ae = s * a_fwd + c * a_right - p.drag_per_s * self.vel[1]
        self.vel[0] += an * dt
        self.vel[1] += ae * dt
        self._vn.reset(self.vel[0])
        self._ve.reset(self.vel[1])

    def _lean_from_accel(self, old: list[float], dt: float) -> None:
        an = (self.vel[0] - old[0]) / dt
        ae = (self.vel[1] - old[1]) / dt
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        a_fwd = c * an + s * ae
        a_right = -s * an + c * ae
        lim = self.params.angle_max
        self.pitch = max(-lim, min(lim, -math.atan2(a_fwd, G)))
        self.roll = max(-lim, min(lim, math.atan2(a_right, G)))

    def _ground(self, now: float) -> None:
        if self.pos[2] >= 0.0:
            if self.vel[2] > 0.0 or self.pos[2] > 0.0:
                if self._touchdown_at is None and not self.landed and self.vel[2] > 0.05:
                    self._say(f"SIM Hit ground at {self.vel[2]:.2f} m/s")
                    self._touchdown_at = now
                self.pos[2] = 0.0
                self.vel[2] = 0.0
                self._vd.reset()
            self.vel[0] = self.vel[1] = 0.0
            self._vn.reset()
            self._ve.reset()
            if self._on_ground_since is None:
                self._on_ground_since = now
            if not self.landed and now - self._on_ground_since >= self.params.land_detect_s:
                self.landed = True
                self.landed_state = Landed.ON_GROUND
        else:
            self._on_ground_since = None
            self._touchdown_at = None
            if self.landed and self.pos[2] < -0.05:
                self.landed = False
            if not self.landed:
                self.landed_state = Landed.LANDING if self.mode is Mode.LAND else (
                    Landed.TAKEOFF if self.takeoff_height is not None else Landed.IN_AIR)

    def _automatic(self, now: float, rc: list[int]) -> None:
        """ArduCopter's own decisions: land disarm, DISARM_DELAY, take-off completion."""
        p = self.params
        if not self.armed:
            return
        if (self.mode in (Mode.LAND, Mode.RTL) and self.pos[2] >= 0.0 and self._on_ground_since is not None
                and now - self._on_ground_since >= p.land_disarm_s and now - self.armed_at > p.land_disarm_s):
            self._disarm()
            return
        if self.landed and self.takeoff_height is None and self._on_ground_since is not None:
            thr_low = rc[2] <= p.receiver[2] + 30 if self.mode not in (Mode.LOITER, Mode.POSHOLD, Mode.ALT_HOLD) \
                else pilot_climb_rate(rc[2], p) <= 0
            if thr_low and now - max(self._on_ground_since, self.armed_at) >= p.disarm_delay_s:
                self._disarm()
                return
        if (self.takeoff_height is not None and not self.landed
                and abs(self.takeoff_height - self.altitude) < 0.05 and abs(self.vel[2]) < 0.1):
            # take-off complete: GUIDED holds this height until a set-point arrives
            self.takeoff_height = None
            self.landed_state = Landed.IN_AIR
