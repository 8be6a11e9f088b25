"""The simulated ArduCopter, pure: a point-mass quadrotor and ArduCopter's mode logic, on an injected clock.

No I/O here. `services.sim.link` turns MAVLink packets into calls on `Copter` and its state into packets. Times are
seconds on the caller's clock (`step(now)`); nothing reads the wall clock, so unit tests run scenarios in
microseconds.

The figures in `CopterParams` come from the real ArduCopter 4.7 SITL recordings in shared/data/ardupilot
(`characteristics.json`) and its parameter list. The copter also has ArduCopter's parameters by name
(`Copter.parameters`, read and written by the MAVLink parameter protocol): those in `PARAM_FIELDS` set the
figures they name, the others drive the GCS failsafe (FS_GCS_*, MAV_GCS_SYSID), the fences (FENCE_*) and
fence avoidance (AVOID_ENABLE) as recordings 7 to 10 show them.

The model is deliberately simple: every controlled axis (horizontal velocity, climb rate, yaw rate) is a
first-order lag behind a dead time, fitted to the measured t63 and t95, with an acceleration limit. It reproduces
the measured step times to within about 20 %, the stick gains, timeouts, landing speed and disarm timing, the
failsafe LAND and RTL timings and speeds and the fence stops to within about 10 % (tests/test_sim_*.py check
this against the recordings). It does not reproduce the jerk-limited S-shape, overshoot or ringing, and there is
no wind, so a zero velocity demand holds position exactly.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections import deque
from dataclasses import dataclass, field

from common.autopilot import ARDUCOPTER_DEFAULTS, FenceAction, FenceType, GcsFailsafe
from common.geometry import wrap_angle
from common.mavlink import HOLDING_MODES, PILOT_MODES, CopterMode, MavResult

G = 9.80665


# The ArduCopter flight modes this simulator flies; any other is refused as ArduCopter refuses a number it does
# not know ("No such mode N").
FLOWN_MODES = frozenset({CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.GUIDED, CopterMode.LOITER,
                         CopterMode.RTL, CopterMode.LAND, CopterMode.POSHOLD})
# Modes whose arming needs a position estimate (ArduCopter's "Need Position Estimate" pre-arm failure).
NEEDS_POSITION = frozenset({CopterMode.GUIDED, CopterMode.LOITER, CopterMode.POSHOLD, CopterMode.RTL})
NOT_ARMABLE = frozenset({CopterMode.LAND, CopterMode.RTL})


class RtlPhase(enum.StrEnum):
    """ArduCopter's RTL, in order: climb to the return altitude, fly home, wait over it, descend and land."""

    CLIMB = "CLIMB"
    RETURN = "RETURN"
    LOITER = "LOITER"
    DESCEND = "DESCEND"


# What each FS_GCS_ENABLE does here. The simulator flies no AUTO mission, SmartRTL or BRAKE, so the options that
# start one do what ArduCopter does when it cannot: RTL, or LAND where the option's fallback is a landing.
GCS_FAILSAFE_MODE: dict[GcsFailsafe, CopterMode | None] = {
    GcsFailsafe.DISABLED: None,
    GcsFailsafe.RTL: CopterMode.RTL,
    GcsFailsafe.CONTINUE_MISSION: CopterMode.RTL,
    GcsFailsafe.SMARTRTL_OR_RTL: CopterMode.RTL,
    GcsFailsafe.SMARTRTL_OR_LAND: CopterMode.LAND,
    GcsFailsafe.LAND: CopterMode.LAND,
    GcsFailsafe.AUTO_DO_LAND_START_OR_RTL: CopterMode.RTL,
    GcsFailsafe.BRAKE_OR_LAND: CopterMode.LAND,
}
# And each FENCE_ACTION (REPORT_ONLY: the text and FENCE_STATUS, no mode change).
FENCE_ACTION_MODE: dict[FenceAction, CopterMode | None] = {
    FenceAction.REPORT_ONLY: None,
    FenceAction.RTL_OR_LAND: CopterMode.RTL,
    FenceAction.ALWAYS_LAND: CopterMode.LAND,
    FenceAction.SMARTRTL_OR_RTL_OR_LAND: CopterMode.RTL,
    FenceAction.BRAKE_OR_LAND: CopterMode.LAND,
    FenceAction.SMARTRTL_OR_LAND: CopterMode.LAND,
}
FENCE_TEXT = {FenceType.ALT_MAX: "Max Alt fence breached", FenceType.CIRCLE: "Circle fence breached"}
FS_OPTION_CONTINUE_IF_LANDING = 8  # FS_OPTIONS bit: a failsafe does not interrupt a landing
FS_OPTION_GCS_CONTINUE_PILOT_CONTROL = 16  # FS_OPTIONS bit: a GCS failsafe leaves the pilot's modes alone
AVOID_USE_FENCE = 1  # AVOID_ENABLE bit: velocities are slowed to stop inside the fence (GUIDED, here)


class Landed(enum.StrEnum):
    """Named like MAV_LANDED_STATE_*."""

    ON_GROUND = "ON_GROUND"
    IN_AIR = "IN_AIR"
    TAKEOFF = "TAKEOFF"
    LANDING = "LANDING"


class Severity(enum.StrEnum):
    """Named like MAV_SEVERITY_*."""

    CRITICAL = "CRITICAL"
    ERROR = "ERROR"
    WARNING = "WARNING"
    NOTICE = "NOTICE"
    INFO = "INFO"


class ParamType(enum.StrEnum):
    """How ArduPilot stores a parameter (named like MAV_PARAM_TYPE_*): integers are rounded and range-checked."""

    INT8 = "INT8"
    INT16 = "INT16"
    INT32 = "INT32"
    REAL32 = "REAL32"


_INT_RANGE = {ParamType.INT8: (-128, 127), ParamType.INT16: (-32768, 32767),
              ParamType.INT32: (-2 ** 31, 2 ** 31 - 1)}

# The storage type of every parameter the simulator knows, as ArduCopter 4.7 reported it (params.csv,
# mav_param_type column: 2 INT8, 4 INT16, 6 INT32, 9 REAL32).
PARAM_TYPES: dict[str, ParamType] = {
    "AVOID_ENABLE": ParamType.INT8,
    "DISARM_DELAY": ParamType.INT8,
    "FENCE_ACTION": ParamType.INT8,
    "FENCE_ALT_MAX": ParamType.REAL32,
    "FENCE_ENABLE": ParamType.INT8,
    "FENCE_MARGIN": ParamType.REAL32,
    "FENCE_RADIUS": ParamType.REAL32,
    "FENCE_TYPE": ParamType.INT8,
    "FS_GCS_ENABLE": ParamType.INT8,
    "FS_GCS_TIMEOUT": ParamType.REAL32,
    "FS_OPTIONS": ParamType.INT32,
    "GUID_TIMEOUT": ParamType.REAL32,
    "LAND_ALT_LOW": ParamType.INT16,
    "LAND_SPEED": ParamType.INT16,
    "MAV_GCS_SYSID": ParamType.INT16,
    "PILOT_SPEED_UP": ParamType.INT16,
    "RC_OVERRIDE_TIME": ParamType.REAL32,
    "RTL_ALT": ParamType.INT32,
    "RTL_CONE_SLOPE": ParamType.REAL32,
    "RTL_LOIT_TIME": ParamType.INT32,
    "WPNAV_SPEED_DN": ParamType.REAL32,
    "WPNAV_SPEED_UP": ParamType.REAL32,
}

# Parameters that set a CopterParams figure: (field, SI units per parameter unit).
PARAM_FIELDS: dict[str, tuple[str, float]] = {
    "GUID_TIMEOUT": ("guid_timeout_s", 1.0),
    "RC_OVERRIDE_TIME": ("rc_override_time_s", 1.0),
    "DISARM_DELAY": ("disarm_delay_s", 1.0),
    "LAND_SPEED": ("land_speed", 0.01),  # cm/s
    "PILOT_SPEED_UP": ("pilot_speed_up", 0.01),  # cm/s
    "RTL_ALT": ("rtl_alt", 0.01),  # cm
    "RTL_CONE_SLOPE": ("rtl_cone_slope", 1.0),
    "RTL_LOIT_TIME": ("rtl_loiter_s", 0.001),  # ms
    "WPNAV_SPEED_UP": ("wp_speed_up", 0.01),  # cm/s
    "WPNAV_SPEED_DN": ("wp_speed_down", 0.01),  # cm/s
    "LAND_ALT_LOW": ("land_alt_low", 0.01),  # cm
}


if not set(PARAM_TYPES) <= set(ARDUCOPTER_DEFAULTS):
    raise ImportError(f"no ArduCopter default for {sorted(set(PARAM_TYPES) - set(ARDUCOPTER_DEFAULTS))}")


def _si(name: str) -> float:
    return ARDUCOPTER_DEFAULTS[name] * PARAM_FIELDS[name][1]


def store_param(name: str, value: float, old: float) -> float:
    """What ArduPilot keeps when `value` is written: integers rounded, an integer out of its type's range
    leaves the old value."""
    kind = PARAM_TYPES[name]
    if kind is ParamType.REAL32:
        return float(value)
    lo, hi = _INT_RANGE[kind]
    if not lo - 0.5 < value < hi + 0.5:
        return old
    return float(round(value))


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
    guid_timeout_s: float = _si("GUID_TIMEOUT")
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
    pilot_speed_up: float = _si("PILOT_SPEED_UP")  # PILOT_SPEED_DN 0 = the same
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
    land_speed: float = _si("LAND_SPEED")
    land_detect_s: float = 1.6
    land_disarm_s: float = 2.1
    disarm_delay_s: float = _si("DISARM_DELAY")  # armed on the ground with the throttle low; 0 = never
    rc_override_time_s: float = _si("RC_OVERRIDE_TIME")
    # RTL (recording 8): climb to RTL_ALT (lowered near home by RTL_CONE_SLOPE), fly home, wait RTL_LOIT_TIME,
    # descend at WPNAV_SPEED_DN to LAND_ALT_LOW, then land at LAND_SPEED
    rtl_alt: float = _si("RTL_ALT")
    rtl_cone_slope: float = _si("RTL_CONE_SLOPE")
    rtl_loiter_s: float = _si("RTL_LOIT_TIME")
    wp_speed_up: float = _si("WPNAV_SPEED_UP")
    wp_speed_down: float = _si("WPNAV_SPEED_DN")
    land_alt_low: float = _si("LAND_ALT_LOW")
    # what SITL's own RC receiver gives when nothing overrides it (ch1..ch8)
    receiver: tuple[int, ...] = (1500, 1500, 1000, 1500, 1800, 1000, 1000, 1800)
    # the climb to RTL_ALT peaks at 2.44 m/s (WPNAV_SPEED_UP) and tops out at 15 m with no overshoot: an
    # acceleration-limited climb towards a target that slows like a square-root controller (fitted)
    wp_accel_z: float = 0.9
    rtl_alt_kp: float = 1.0
    rtl_alt_accel: float = 0.6
    rtl_min_climb: float = 2.5  # near home the cone lowers the return altitude, but not below 2.5 m of climb
    rtl_return_before_top_m: float = 2.0  # the return leg starts with this much climb left (seen leaving at 13.7 m)
    # the return leg's speed rises like a jerk-limited move: its peak grows with the leg's length, fitted to the
    # recorded 2.36 m/s over 7.9 m (FS RTL) and 3.15 m/s over 12.1 m (circle fence RTL)
    rtl_jerk: float = 0.84
    rtl_stop_kp: float = 0.5
    rtl_stop_accel: float = 1.3
    rtl_home_radius_m: float = 0.3  # RTL_LOIT_TIME counts from when the copter is this close to home and still
    land_pause_s: float = 4.0  # a failsafe LAND holds 4 s before descending (the descent starts 4.23 s after)
    # AC_Avoid with a fence: the velocity towards the fence is limited to what stops at the fence less its margin
    # (the GUIDED climb target falls to 0.90/0.57/0.24/0.10 m/s at 0.93/0.61/0.27/0.12 m from the margin)
    avoid_kp: float = 0.9
    avoid_accel: float = 3.0  # AVOID_ACCEL_MAX
    fence_recovery_s: float = 10.0  # manual recovery: no new fence action for 10 s after a mode change
    fence_backup_m: float = 20.0  # while breached, a new breach counts 20 m further up (or out)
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


def stopping_speed(distance: float, kp: float, accel: float) -> float:
    """The speed towards a point `distance` away (negative: away from it) that stops there: linear close to it,
    bounded by a constant deceleration further out (the shape of ArduPilot's square-root controller)."""
    linear = accel / (kp * kp)
    d = abs(distance)
    speed = kp * d if d <= linear else math.sqrt(2.0 * accel * (d - linear / 2.0))
    return math.copysign(speed, distance)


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
        self.mode = CopterMode.STABILIZE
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
        self.gcs_last_seen: float | None = None  # never seen: the GCS failsafe waits for a first heartbeat
        self.gcs_failsafe = False
        self.home = (0.0, 0.0)  # north, east: where it last armed
        self.rtl_phase = RtlPhase.CLIMB
        self._rtl_alt = 0.0
        self._rtl_speed = 0.0
        self._rtl_home_since: float | None = None
        self._land_pause_until = -math.inf
        self.fence_breached: frozenset[FenceType] = frozenset()
        self.fence_breach_count = 0
        self.fence_breach_type: FenceType | None = None
        self.fence_breach_time = 0.0
        self._fence_backup: dict[FenceType, float] = {}  # the backup fences while breached
        self._fence_recovery_until = -math.inf
        # the GUIDED velocity being flown, after avoidance (what POSITION_TARGET_LOCAL_NED reports)
        self.velocity_flown: tuple[float, float, float] | None = None
        # ArduCopter's parameters by name; those in PARAM_FIELDS mirror `params`
        self.parameters: dict[str, float] = {name: ARDUCOPTER_DEFAULTS[name] for name in sorted(PARAM_TYPES)}
        for name, (attr, scale) in PARAM_FIELDS.items():
            self.parameters[name] = getattr(self.params, attr) / scale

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

    def may_setup_signing(self) -> bool:
        """ArduPilot takes a new signing key only while disarmed (and says why not)."""
        if self.armed:
            self._say("ERROR: Won't setup signing when armed", Severity.ERROR)
            return False
        return True

    def _say(self, text: str, severity: Severity = Severity.INFO) -> None:
        self.texts.append(StatusText(severity, text))

    def drain_texts(self) -> list[StatusText]:
        out = list(self.texts)
        self.texts.clear()
        return out

    # ---------------------------------------------------------------------------------------------------
    # parameters

    def param(self, name: str) -> float:
        return self.parameters[name]

    def set_param(self, name: str, value: float) -> float | None:
        """PARAM_SET: the value now stored, or None (no answer) for an unknown name or a value that is not a
        number, as ArduPilot ignores those."""
        if name not in self.parameters or not math.isfinite(value):
            return None
        stored = store_param(name, value, self.parameters[name])
        self.parameters[name] = stored
        if name in PARAM_FIELDS:
            attr, scale = PARAM_FIELDS[name]
            self.params = dataclasses.replace(self.params, **{attr: stored * scale})
        return stored

    def gcs_seen(self) -> None:
        """A HEARTBEAT (or RC override, or MANUAL_CONTROL) from MAV_GCS_SYSID: the ground station is alive."""
        self.gcs_last_seen = self.now

    # ---------------------------------------------------------------------------------------------------
    # commands

    def arm(self, force: bool = False) -> MavResult:
        if self.armed:
            return MavResult.ACCEPTED  # ArduCopter accepts arming an armed vehicle, silently
        if not force:
            if self.mode in NOT_ARMABLE:
                self._say("Arm: Mode not armable", Severity.CRITICAL)
                return MavResult.FAILED
            if self.mode in NEEDS_POSITION and not self.has_position:
                self._say("Arm: Need Position Estimate", Severity.CRITICAL)
                return MavResult.FAILED
            thr = self.rc_channels()[2]
            manual = self.mode is CopterMode.STABILIZE
            if (manual and thr > self.params.receiver[2] + 30) or (
                    self.mode in PILOT_MODES and not manual and pilot_climb_rate(thr, self.params) > 0):
                self._say("Arm: Throttle too high", Severity.CRITICAL)
                return MavResult.FAILED
        self.armed = True
        self.armed_at = self.now
        self.home = (self.pos[0], self.pos[1])
        self._on_ground_since = self.now
        self._say("Arming motors")
        return MavResult.ACCEPTED

    def disarm(self, force: bool = False) -> MavResult:
        if not self.armed:
            return MavResult.ACCEPTED
        if not self.landed and not force:
            return MavResult.FAILED  # in flight without the force magic number: refused, keeps flying
        self._disarm()
        return MavResult.ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.fence_breached = frozenset()
        self._fence_backup.clear()
        self.takeoff_height = None
        self._takeoff_at = math.inf
        self._say("Disarming motors")

    def takeoff(self, height: float) -> MavResult:
        if self.mode is not CopterMode.GUIDED or not self.armed or not self.landed or height <= 0:
            return MavResult.FAILED
        self.takeoff_height = height
        self._takeoff_at = max(self.now + self.params.takeoff_delay_s, self.armed_at + self.params.spool_up_s)
        self.velocity_target = None
        self.attitude_target = None
        self.landed_state = Landed.TAKEOFF
        return MavResult.ACCEPTED

    def set_mode(self, name: str | None, number: int) -> MavResult:
        """`name` is ArduCopter's name for `number` (a `CopterMode`), if any. A mode this simulator does not fly
        answers like a number ArduCopter does not know: FAILED and "No such mode N"."""
        try:
            mode = CopterMode(name) if name is not None else None
        except ValueError:
            mode = None
        if mode is None or mode not in FLOWN_MODES:
            self._say(f"No such mode {number}", Severity.WARNING)
            return MavResult.FAILED
        if mode is self.mode:
            return MavResult.ACCEPTED
        if mode in NEEDS_POSITION and self.armed and not self.has_position:
            self._say("Mode change failed: Need Position Estimate", Severity.WARNING)
            return MavResult.FAILED
        self._enter(mode)
        if self.fence_breached:
            self._manual_recovery()
        return MavResult.ACCEPTED

    def _manual_recovery(self) -> None:
        """A mode change while a fence is breached: the pilot or GCS is given time to fly back."""
        self._fence_recovery_until = self.now + self.params.fence_recovery_s
        self._say("Manual recovery started")

    def _enter(self, mode: CopterMode) -> None:
        self.mode = mode
        self.velocity_target = None
        self.attitude_target = None
        if mode is not CopterMode.GUIDED:
            self.takeoff_height = None
            self._takeoff_at = math.inf
        if mode is CopterMode.LAND and not self.landed:
            self.landed_state = Landed.LANDING
        self._centred_since = None
        self._land_pause_until = -math.inf
        self.velocity_flown = None
        if mode is CopterMode.RTL:
            self._start_rtl()

    def _start_rtl(self) -> None:
        p = self.params
        alt = self.altitude
        target = p.rtl_alt
        if p.rtl_cone_slope > 0:
            target = min(target, max(self._home_distance() * p.rtl_cone_slope, alt + p.rtl_min_climb))
        target = max(target, alt)
        if self._fence_on(FenceType.ALT_MAX):
            target = min(target, self.param("FENCE_ALT_MAX"))
        self._rtl_alt = target
        self._rtl_home_since = None
        self.rtl_phase = RtlPhase.DESCEND if self.landed else RtlPhase.CLIMB

    def _home_distance(self) -> float:
        return math.hypot(self.pos[0] - self.home[0], self.pos[1] - self.home[1])

    def set_velocity(self, north: float, east: float, down: float, yaw_rate: float | None,
                     body: bool = False) -> bool:
        """A GUIDED velocity set-point (body: forward/right rotated by the heading). False if not in GUIDED."""
        if self.mode is not CopterMode.GUIDED or not self.armed or self.landed:
            return False
        if body:
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            north, east = c * north - s * east, s * north + c * east
        self.velocity_target = VelocityTarget(north, east, down, yaw_rate, self.now)
        self.attitude_target = None
        self.takeoff_height = None
        return True

    def set_attitude(self, roll: float, pitch: float, yaw: float, thrust: float) -> bool:
        if self.mode is not CopterMode.GUIDED or not self.armed or self.landed:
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
        self.gcs_seen()  # overrides come from MAV_GCS_SYSID only, and show it is alive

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
            v_accel = None
            if self.mode is CopterMode.LAND:
                v_dead = 0.21
            elif self.mode is CopterMode.RTL:
                v_accel = p.wp_accel_z
            self._vd.set(now, vd)
            self.vel[2] = self._vd.update(now, dt, v_dead, v_tau, v_accel)
            y_dead, y_tau = ((p.pilot_yaw_dead_s, p.pilot_yaw_tau_s) if self.mode in PILOT_MODES
                             else (p.yaw_dead_s, p.yaw_tau_s))
            self._yr.set(now, yr)
            self.yaw_rate = self._yr.update(now, dt, y_dead, y_tau)
            self.acc = [(self.vel[i] - old[i]) / dt for i in range(3)]
            for i in range(3):
                self.pos[i] += self.vel[i] * dt
            self.yaw = wrap_angle(self.yaw + self.yaw_rate * dt)
        self._ground(now)
        self._automatic(now, rc)
        self._check_gcs_failsafe(now)
        self._check_fence(now)

    def _lifting(self, now: float, vd: float) -> bool:
        """On the ground, armed: does anything ask to leave it (a take-off under way, climb on the stick)?"""
        if self.takeoff_height is not None:
            return now >= self._takeoff_at
        return vd < 0 and self.mode in PILOT_MODES

    def _horizontal_gains(self, rc: list[int]) -> tuple[float, float, float | None]:
        p = self.params
        if self.mode in HOLDING_MODES:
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
        if mode is CopterMode.GUIDED:
            if self.takeoff_height is not None:
                if now < self._takeoff_at:
                    return (0.0, 0.0), 0.0, 0.0
                err = self.takeoff_height - self.altitude
                climb = max(-p.takeoff_climb_max, min(p.takeoff_climb_max, p.takeoff_kp * err))
                return (0.0, 0.0), -climb, 0.0
            vt = self.velocity_target
            if vt is not None and now - vt.time <= p.guid_timeout_s:
                n, e, d = self._avoid(vt.north, vt.east, vt.down)
                self.velocity_flown = (n, e, d)
                yr = vt.yaw_rate
                if yr is None:
                    yr = self._auto_yaw(n, e)
                return (n, e), d, yr
            self.velocity_flown = None
            at = self.attitude_target
            if at is not None:
                if now - at.time > p.guid_timeout_s:
                    return None, 0.0, 0.0  # ArduCopter levels and holds the height after GUID_TIMEOUT
                # thrust is a climb demand around 0.5 (hold); the yaw angle is approached at a bounded rate
                climb = (at.thrust - 0.5) * 2 * p.pilot_speed_up
                yaw_rate = max(-p.pilot_yaw_rate_max, min(p.pilot_yaw_rate_max, 2.0 * wrap_angle(at.yaw - self.yaw)))
                return None, -climb, yaw_rate
            return (0.0, 0.0), 0.0, 0.0
        if mode is CopterMode.LAND:
            return (0.0, 0.0), (0.0 if now < self._land_pause_until else p.land_speed), 0.0
        if mode is CopterMode.RTL:
            return self._rtl_demand(now)
        # pilot modes
        climb = pilot_climb_rate(rc[2], p)
        yaw_rate = stick_fraction(rc[3], p.yaw_dz_us) * p.pilot_yaw_rate_max
        if mode in HOLDING_MODES:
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

    def _rtl_demand(self, now: float) -> tuple[tuple[float, float], float, float]:
        p = self.params
        alt = self.altitude
        climb = stopping_speed(self._rtl_alt - alt, p.rtl_alt_kp, p.rtl_alt_accel)
        climb = max(-p.wp_speed_down, min(p.wp_speed_up, climb))
        dn, de = self.home[0] - self.pos[0], self.home[1] - self.pos[1]
        dist = math.hypot(dn, de)
        if self.rtl_phase is RtlPhase.CLIMB and self._rtl_alt - alt <= p.rtl_return_before_top_m:
            self.rtl_phase = RtlPhase.RETURN
            self._rtl_speed = (p.rtl_jerk * dist * dist / 4.0) ** (1.0 / 3.0)
        if self.rtl_phase is RtlPhase.CLIMB:
            return (0.0, 0.0), -climb, 0.0
        if self.rtl_phase is RtlPhase.RETURN:
            speed = min(self._rtl_speed, stopping_speed(dist, p.rtl_stop_kp, p.rtl_stop_accel))
            n, e = (dn / dist * speed, de / dist * speed) if dist > 1e-6 else (0.0, 0.0)
            if dist < p.rtl_home_radius_m and math.hypot(self.vel[0], self.vel[1]) < 0.1:
                self.rtl_phase = RtlPhase.LOITER
                self._rtl_home_since = now
            return (n, e), -climb, self._auto_yaw(n, e)
        hold = (dn, de)  # a gentle pull onto home while waiting and descending
        if self.rtl_phase is RtlPhase.LOITER:
            if self._rtl_home_since is not None and now - self._rtl_home_since >= p.rtl_loiter_s:
                self.rtl_phase = RtlPhase.DESCEND
                if not self.landed:
                    self.landed_state = Landed.LANDING
            return hold, -climb, 0.0
        down = p.wp_speed_down if alt > p.land_alt_low else p.land_speed
        return hold, down, 0.0

    def _fence_on(self, kind: FenceType) -> bool:
        return self.param("FENCE_ENABLE") >= 1 and bool(int(self.param("FENCE_TYPE")) & kind)

    def _avoid(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """GUIDED velocity slowed so that the copter stops FENCE_MARGIN inside the fence (AVOID_ENABLE)."""
        if not int(self.param("AVOID_ENABLE")) & AVOID_USE_FENCE:
            return north, east, down
        p = self.params
        margin = self.param("FENCE_MARGIN")
        if self._fence_on(FenceType.ALT_MAX):
            room = self.param("FENCE_ALT_MAX") - margin - self.altitude
            down = max(down, -stopping_speed(room, p.avoid_kp, p.avoid_accel))
        if self._fence_on(FenceType.CIRCLE):
            rn, re = self.pos[0] - self.home[0], self.pos[1] - self.home[1]
            d = math.hypot(rn, re)
            if d > 1e-6:
                un, ue = rn / d, re / d
                outward = north * un + east * ue
                allowed = stopping_speed(self.param("FENCE_RADIUS") - margin - d, p.avoid_kp, p.avoid_accel)
                if outward > allowed:
                    north -= (outward - allowed) * un
                    east -= (outward - allowed) * ue
        return north, east, down

    def _auto_yaw(self, north: float, east: float) -> float:
        if math.hypot(north, east) < 0.3:
            return 0.0
        err = wrap_angle(math.atan2(east, north) - self.yaw)
        return max(-self.params.auto_yaw_rate_max, min(self.params.auto_yaw_rate_max, 2.0 * err))

    def _fly_angles(self, now: float, dt: float, rc: list[int]) -> None:
        """Lean-angle flying (STABILIZE, ALT_HOLD, GUIDED attitude): tilt accelerates, drag slows."""
        p = self.params
        at = self.attitude_target
        if at is not None and self.mode is CopterMode.GUIDED:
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
                landing = self.mode is CopterMode.LAND or (self.mode is CopterMode.RTL
                                                           and self.rtl_phase is RtlPhase.DESCEND)
                self.landed_state = Landed.LANDING if landing else (
                    Landed.TAKEOFF if self.takeoff_height is not None else Landed.IN_AIR)

    def _automatic(self, now: float, rc: list[int]) -> None:
        """ArduCopter's own decisions: land disarm, DISARM_DELAY, take-off completion."""
        p = self.params
        if not self.armed:
            return
        if (self.mode in (CopterMode.LAND, CopterMode.RTL) and self.pos[2] >= 0.0 and self._on_ground_since is not None
                and now - self._on_ground_since >= p.land_disarm_s and now - self.armed_at > p.land_disarm_s):
            self._disarm()
            return
        if self.landed and self.takeoff_height is None and self._on_ground_since is not None:
            thr_low = rc[2] <= p.receiver[2] + 30 if self.mode not in (*HOLDING_MODES, CopterMode.ALT_HOLD) \
                else pilot_climb_rate(rc[2], p) <= 0
            if (thr_low and p.disarm_delay_s > 0
                    and now - max(self._on_ground_since, self.armed_at) >= p.disarm_delay_s):
                self._disarm()
                return
        if (self.takeoff_height is not None and not self.landed
                and abs(self.takeoff_height - self.altitude) < 0.05 and abs(self.vel[2]) < 0.1):
            # take-off complete: GUIDED holds this height until a set-point arrives
            self.takeoff_height = None
            self.landed_state = Landed.IN_AIR

    def _check_gcs_failsafe(self, now: float) -> None:
        """ArduCopter's GCS failsafe: once the GCS has been heard, FS_GCS_TIMEOUT of silence while armed
        switches to FS_GCS_ENABLE's mode, except on the ground (disarms), in a landing with FS_OPTIONS
        "continue if landing", or in a pilot's mode with "continue in pilot control" (the default 16). It clears
        when the GCS is heard again; the mode stays."""
        if self.gcs_last_seen is None:
            return
        value = int(self.param("FS_GCS_ENABLE"))
        action = GcsFailsafe(value) if value in GcsFailsafe._value2member_map_ else GcsFailsafe.LAND
        silent = now - self.gcs_last_seen > self.param("FS_GCS_TIMEOUT")
        if not silent:
            if self.gcs_failsafe:
                self.gcs_failsafe = False
                self._say("GCS Failsafe Cleared", Severity.WARNING)
            return
        if self.gcs_failsafe or action is GcsFailsafe.DISABLED or not self.armed:
            return
        self.gcs_failsafe = True
        self._say("GCS Failsafe", Severity.WARNING)
        self.rc_override = [None] * 8  # the receiver takes over again
        if self.landed:
            self._disarm()
            return
        options = int(self.param("FS_OPTIONS"))
        if options & FS_OPTION_CONTINUE_IF_LANDING and self.landed_state is Landed.LANDING:
            return
        if options & FS_OPTION_GCS_CONTINUE_PILOT_CONTROL and self.mode in PILOT_MODES:
            return
        self._failsafe_mode(GCS_FAILSAFE_MODE[action], pause=True)

    def _failsafe_mode(self, mode: CopterMode | None, pause: bool) -> None:
        """RTL, or LAND when RTL is impossible (no position); a failsafe LAND may first hold for a few seconds."""
        if mode is None or mode is self.mode:
            return
        if mode is CopterMode.RTL and not self.has_position:
            mode = CopterMode.LAND
        self._enter(mode)
        if mode is CopterMode.LAND and pause:
            self._land_pause_until = self.now + self.params.land_pause_s

    def _check_fence(self, now: float) -> None:
        """FENCE_ALT_MAX and FENCE_RADIUS (around home) while armed and flying: a new breach is counted
        (FENCE_STATUS) and, outside the manual-recovery window, announced and answered with FENCE_ACTION."""
        if self.param("FENCE_ENABLE") < 1 or not self.armed:
            self.fence_breached = frozenset()
            self._fence_backup.clear()
            return
        if self.landed:
            return
        beyond = {}  # how far up (altitude) or out (circle) the copter is, for each fence it is outside
        if self._fence_on(FenceType.ALT_MAX) and self.altitude > self.param("FENCE_ALT_MAX"):
            beyond[FenceType.ALT_MAX] = self.altitude
        if self._fence_on(FenceType.CIRCLE) and (d := self._home_distance()) > self.param("FENCE_RADIUS"):
            beyond[FenceType.CIRCLE] = d
        new = {k for k, v in beyond.items() if k not in self.fence_breached or v > self._fence_backup[k]}
        if self.fence_breached and not beyond:
            self._say("Fence breach cleared", Severity.NOTICE)
        self.fence_breached = frozenset(beyond)
        for kind in list(self._fence_backup):
            if kind not in beyond:
                del self._fence_backup[kind]
        if not new:
            return
        for kind in new:
            self._fence_backup[kind] = beyond[kind] + self.params.fence_backup_m
        self.fence_breach_count += 1
        self.fence_breach_type = min(new)
        self.fence_breach_time = now
        if now < self._fence_recovery_until:
            return  # the pilot or GCS is recovering: counted, nothing else
        for kind in sorted(new):
            self._say(FENCE_TEXT[kind], Severity.NOTICE)
        action = int(self.param("FENCE_ACTION"))
        mode = FENCE_ACTION_MODE[FenceAction(action)] if action in FenceAction._value2member_map_ else CopterMode.RTL
        if mode is not None:
            self._failsafe_mode(mode, pause=False)
            self._manual_recovery()
