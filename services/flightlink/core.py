"""flightlink's pure core: which command source to follow, the safety rules, set-point shaping, and the
discrete-action procedures, on an injected clock and an abstract autopilot.

No zenoh or pymavlink here. `services.flightlink.mavlink_io` implements `Autopilot` over a real MAVLink
connection; the unit tests drive these classes directly.
"""

from __future__ import annotations

import enum
import math
import secrets
import statistics
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

from common.autopilot import DEFAULT_MAX_ALTITUDE
from common.messages import Action, Command, CommandSource, LinkState, Outcome, Setpoint

# Modes in which the pilot's sticks (RC override) fly the copter, and modes that hold position by themselves.
PILOT_MODES = frozenset({"LOITER", "POSHOLD", "ALT_HOLD", "STABILIZE"})
HOLDING_MODES = frozenset({"LOITER", "POSHOLD"})
# Modes flightlink's own set-point outputs need.
GUIDED = "GUIDED"
LOITER = "LOITER"
LAND = "LAND"
# a console source wins over these
SOURCE_PRIORITY = {CommandSource.CONSOLE: 2, CommandSource.ARBITER: 1, CommandSource.GROUND_STATION: 0}
GRAVITY = 9.80665  # m/s/s: a lean angle a accelerates the vehicle at GRAVITY * tan(a)


class ControlOutput(enum.StrEnum):
    VELOCITY = "velocity"  # GUIDED, SET_POSITION_TARGET_LOCAL_NED body-frame velocity + yaw rate
    RC = "rc"  # LOITER, RC_CHANNELS_OVERRIDE sticks (the paper's position-hold flying)
    ATTITUDE = "attitude"  # GUIDED, SET_ATTITUDE_TARGET lean angles + climb thrust


class Ack(enum.StrEnum):
    """COMMAND_ACK results, named like MAV_RESULT_*."""

    ACCEPTED = "ACCEPTED"
    TEMPORARILY_REJECTED = "TEMPORARILY_REJECTED"
    DENIED = "DENIED"
    UNSUPPORTED = "UNSUPPORTED"
    FAILED = "FAILED"
    IN_PROGRESS = "IN_PROGRESS"


class Cmd(enum.StrEnum):
    """The MAV_CMDs flightlink sends (mapped onto pymavlink's enum by the I/O layer)."""

    ARM_DISARM = "COMPONENT_ARM_DISARM"
    TAKEOFF = "NAV_TAKEOFF"
    SET_MODE = "DO_SET_MODE"


@dataclass(frozen=True)
class Limits:
    horizontal: float = 3.0  # m/s, norm of forward/right
    vertical: float = 1.0  # m/s, up or down
    yaw_rate: float = 1.0  # rad/s
    angle: float = math.radians(20.0)  # attitude output: max lean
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


# ---------------------------------------------------------------------------------------------------------
# Set-point shaping for the three outputs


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


# ---------------------------------------------------------------------------------------------------------
# Following one source; safety on silence


class Silence(enum.StrEnum):
    NONE = "none"
    HOVER = "hover"
    LAND = "land"


class Refusal(enum.StrEnum):
    """Why a Command was dropped before it could steer anything."""

    NO_SESSION = "no_session"  # session 0: a sender that cannot be told from a replay of another
    SUPERSEDED = "superseded"  # an older session of a source that has since restarted
    NOT_NEWER = "not_newer"  # header.seq not above the last one of its session: repeated, reordered, replayed
    STALE = "stale"  # published longer ago than the command age limit (a backlog, a replay)
    FUTURE = "future"  # dated ahead of our clock by more than the clocks may disagree


# Actions that would make the vehicle move on the operator's behalf: they need the operator's consent under
# the current control epoch. HOVER, LAND and DISARM make it safer and always run.
CONSENT_ACTIONS = frozenset({Action.ARM, Action.TAKEOFF, Action.SET_MODE})
SESSIONS_KEPT = 64  # retired sessions remembered per source
FUTURE_SKEW_S = 0.25  # how far ahead of ours a sender's clock may run (the shell passes the bus's tolerance)


def new_epoch() -> int:
    return secrets.randbits(62) | 1


def needs_consent(cmd: Command) -> bool:
    return cmd.action in CONSENT_ACTIONS and not (cmd.action is Action.SET_MODE and cmd.mode.strip().upper() == LAND)


def published_at(cmd: Command) -> float:
    """When the Command was published: the latest stage stamp in its header (wall clock)."""
    return max(cmd.header.stamps.values(), default=cmd.header.capture_time)


@dataclass
class _SourceState:
    last_seen: float
    command: Command
    gone: bool = False  # its process died (liveliness token gone): its last set-point no longer holds


@dataclass
class GateDecision:
    execute: Command | None = None  # a discrete action to run now (first sight of its command_id)
    ignored: str = ""  # why a discrete action was not run (another source is followed, no consent)
    refused: Refusal | None = None  # the whole Command was dropped: it refreshes nothing


class Gate:
    """Follows one command source at a time and applies the freshness, consent and silence rules.

    A console's command always takes over, and the console keeps priority for `console_hold_s` after its last
    message: an operator's hover or land wins over the arbiter. Otherwise the freshest source is followed.
    Each discrete action runs once per (source, session, command_id), however often it is repeated.

    A Command counts only if it is fresh (published within `max_age_s` of our wall clock, not in its future),
    new (seq above the last of its session) and from the newest session of its source. Its set-point flies
    only under the current control epoch, which `interrupt` changes: after an interruption nothing resumes
    until the operator consents again.
    """

    def __init__(self, hover_after_s: float = 0.3, land_after_s: float = 5.0, console_hold_s: float = 3.0,
                 limits: Limits | None = None, *, max_age_s: float = 0.25, future_skew_s: float = FUTURE_SKEW_S,
                 start: float = 0.0, epoch: Callable[[], int] = new_epoch):
        self.hover_after_s = hover_after_s
        self.land_after_s = land_after_s
        self.console_hold_s = console_hold_s
        self.limits = limits or Limits()
        self.max_age_s = max_age_s
        self.future_skew_s = future_skew_s
        self.started = start  # the silence clock runs from here until a first Command
        self.sources: dict[CommandSource, _SourceState] = {}
        self._seen: dict[CommandSource, deque[tuple[int, int]]] = {}
        self._retired: dict[CommandSource, deque[int]] = {}
        self.following: CommandSource | None = None
        self.silence = Silence.NONE
        self._land_sent = False
        self._new_epoch = epoch
        self.epoch = epoch()
        self.interruption = "flightlink started"
        self.refused: dict[Refusal, int] = dict.fromkeys(Refusal, 0)

    def _follow(self, now: float) -> CommandSource | None:
        console = self.sources.get(CommandSource.CONSOLE)
        if console is not None and now - console.last_seen <= self.console_hold_s:
            return CommandSource.CONSOLE
        fresh = [(s.last_seen, SOURCE_PRIORITY[src], src) for src, s in self.sources.items()]
        return max(fresh)[2] if fresh else None

    def admit(self, cmd: Command, wall: float) -> Refusal | None:
        """Why this Command must be dropped, or None. Cheap: it runs for every Command."""
        if cmd.session == 0:
            return Refusal.NO_SESSION
        retired = self._retired.get(cmd.source)
        if retired is not None and cmd.session in retired:
            return Refusal.SUPERSEDED
        sent = published_at(cmd)
        if sent - wall > self.future_skew_s:
            return Refusal.FUTURE
        if wall - sent > self.max_age_s:
            return Refusal.STALE
        state = self.sources.get(cmd.source)
        if state is not None and state.command.session == cmd.session and cmd.header.seq <= state.command.header.seq:
            return Refusal.NOT_NEWER
        return None

    def on_command(self, cmd: Command, now: float, wall: float) -> GateDecision:
        """`now` on the monotonic clock, `wall` on the wall clock the headers use."""
        refusal = self.admit(cmd, wall)
        if refusal is not None:
            self.refused[refusal] += 1
            return GateDecision(refused=refusal)
        previous = self.sources.get(cmd.source)
        if previous is not None and previous.command.session != cmd.session:
            self._retired.setdefault(cmd.source, deque(maxlen=SESSIONS_KEPT)).append(previous.command.session)
        self.sources[cmd.source] = _SourceState(now, cmd)
        self.following = self._follow(now)
        self._land_sent = False
        if cmd.action is Action.NONE:
            return GateDecision()
        seen = self._seen.setdefault(cmd.source, deque(maxlen=64))
        key = (cmd.session, cmd.command_id)
        if key in seen:
            return GateDecision()
        seen.append(key)
        if cmd.source is not self.following:
            return GateDecision(ignored=f"{cmd.action.value} ignored: following {self.following.value if self.following else 'none'}")
        if needs_consent(cmd) and cmd.control_epoch != self.epoch:
            return GateDecision(ignored=f"{cmd.action.value} refused: interrupted: {self.interruption}; re-enter CONTROL")
        return GateDecision(execute=cmd)

    def interrupt(self, why: str) -> int:
        """A new control epoch: every sender's consent is void until the operator gives it again."""
        old = self.epoch
        while self.epoch == old:
            self.epoch = self._new_epoch()
        self.interruption = why
        return self.epoch

    def source_gone(self, source: CommandSource) -> bool:
        """The source's process is gone (kill -9 shows in milliseconds): hover now rather than after
        `hover_after_s`. The LAND timer still runs from its last command. True if it was being followed."""
        state = self.sources.get(source)
        if state is None:
            return False
        state.gone = True
        return self.following is source

    def last_command_age(self, now: float) -> float:
        """Since the followed source's last Command; since our start before any."""
        if self.following is None or self.following not in self.sources:
            return now - self.started
        return now - self.sources[self.following].last_seen

    def setpoint(self, now: float) -> Setpoint:
        """The continuous demand now: the followed source's set-point while fresh and consented, else zero."""
        self.following = self._follow(now)
        age = self.last_command_age(now)
        if age > self.hover_after_s or self.following is None:
            return Setpoint()
        state = self.sources[self.following]
        cmd = state.command
        if state.gone or cmd.control_epoch != self.epoch:
            return Setpoint()
        if cmd.action in (Action.HOVER, Action.LAND, Action.TAKEOFF, Action.ARM, Action.DISARM, Action.SET_MODE):
            return Setpoint()
        return clamp_setpoint(cmd.setpoint, self.limits)

    def check_silence(self, now: float, airborne: bool, pilot_has_it: bool = False) -> Silence:
        """HOVER while no command came for `hover_after_s`; LAND once (at that moment only) when the silence
        reaches `land_after_s` while airborne, unless someone else has taken the vehicle (`pilot_has_it`: a
        mode flightlink did not set), who is not to be fought. A new command re-arms the LAND rule."""
        age = self.last_command_age(now)
        if age > self.land_after_s and airborne and not pilot_has_it and not self._land_sent:
            self._land_sent = True
            self.silence = Silence.LAND
        else:
            self.silence = Silence.HOVER if age > self.hover_after_s else Silence.NONE
        return self.silence


class BurstLog:
    """Says when to log a repeated event: its first occurrence, then again only after `quiet_s` without one
    (with how many were not logged), so that a storm of bad Commands is a line, not a flood."""

    def __init__(self, quiet_s: float = 5.0):
        self.quiet_s = quiet_s
        self._last: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def note(self, key: str, now: float) -> int | None:
        """None: stay quiet; else log now, mentioning the returned count of occurrences not logged."""
        last = self._last.get(key)
        self._last[key] = now
        if last is not None and now - last < self.quiet_s:
            self._unlogged[key] = self._unlogged.get(key, 0) + 1
            return None
        return self._unlogged.pop(key, 0)


class RateCap:
    """At most one write per `1 / max_hz`: a demand that comes sooner waits for the next allowed instant
    (the newest one then goes out), so a command storm cannot flood a radio link."""

    def __init__(self, max_hz: float):
        self.interval = 1.0 / max_hz
        self.last = -math.inf
        self.pending = False  # a demand is waiting for the next allowed instant

    def next_at(self) -> float:
        return self.last + self.interval

    def take(self, now: float) -> bool:
        """True and the slot is taken if a write may go out now; else the demand is left pending."""
        if now < self.last + self.interval:
            self.pending = True
            return False
        self.last = now
        self.pending = False
        return True


# ---------------------------------------------------------------------------------------------------------
# The vehicle as flightlink hears it


@dataclass
class VehicleState:
    link: LinkState = LinkState.CONNECTING
    system_id: int = 0
    armed: bool = False
    mode: str = ""
    mode_number: int = -1
    landed_state: str = ""  # MAV_LANDED_STATE_* suffix, "" unknown
    relative_alt: float = 0.0
    has_position: bool = False
    position_ned: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    velocity_ned: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    attitude: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    home_ned: tuple[float, float, float] | None = None  # where it armed (envelope.track_home), None disarmed
    battery_voltage: float = 0.0
    battery_remaining: int = -1
    last_heartbeat: float = -math.inf  # monotonic
    connected_at: float = -math.inf  # first heartbeat of this connection
    last_landed_state: float = -math.inf  # EXTENDED_SYS_STATE heard (monotonic)
    last_position: float = -math.inf
    status_text: str = ""
    texts: deque[tuple[float, str]] = field(default_factory=lambda: deque(maxlen=32))

    @property
    def airborne(self) -> bool:
        if self.landed_state:
            return self.armed and self.landed_state in ("IN_AIR", "TAKEOFF", "LANDING")
        return self.armed and self.relative_alt > 0.2

    def heartbeat_age(self, now: float) -> float:
        return -1.0 if self.last_heartbeat == -math.inf else now - self.last_heartbeat

    def texts_since(self, t: float) -> list[str]:
        return [text for when, text in self.texts if when >= t]

    def copy(self) -> VehicleState:
        """An independent copy (its lists and texts are its own). Taken for every set-point written, so a
        cheap one: `copy.deepcopy` took ~150 us here, on the path from Command to MAVLink."""
        return replace(self, position_ned=list(self.position_ned), velocity_ned=list(self.velocity_ned),
                       attitude=list(self.attitude), texts=deque(self.texts, maxlen=self.texts.maxlen))


STATE_GRACE_S = 2.0  # an autopilot that never sends EXTENDED_SYS_STATE is taken as connected after this


def link_state(state: VehicleState, now: float, timeout_s: float) -> LinkState:
    """CONNECTED only once the vehicle's state is known: right after a (re)connection the heartbeat says
    armed but position and landed state have not arrived yet, and "armed, on the ground" would be a lie about
    a flying vehicle."""
    if state.last_heartbeat == -math.inf:
        return LinkState.CONNECTING
    if now - state.last_heartbeat > timeout_s:
        return LinkState.LOST
    if state.last_landed_state < state.connected_at and now - state.connected_at < STATE_GRACE_S:
        return LinkState.CONNECTING
    return LinkState.CONNECTED


MODE_GRACE_S = 6.0  # a mode flightlink asked for counts as its own if it shows within this (ACK retries included)


def _clock_text(wall: float) -> str:
    return time.strftime("%H:%M:%S UTC", time.gmtime(wall))


class Authority:
    """Who has the vehicle: watches its state for interruptions flightlink did not cause.

    An interruption is the link lost, the link back after a loss, a mode change flightlink did not ask for
    (the RC pilot, another ground station, an autopilot failsafe), or a disarm it did not ask for (ArduPilot's
    auto-disarm after landing included). `observe` returns its description; the caller starts a new control
    epoch with it. A mode another set stays `foreign_mode` until the operator acts through flightlink again:
    meanwhile flightlink must not fight it (no set-point, no mode change back, no silence LAND).
    """

    def __init__(self, grace_s: float = MODE_GRACE_S):
        self.grace_s = grace_s
        self.foreign_mode = ""
        self._link: LinkState | None = None
        self._lost = False
        self._mode: int | None = None  # the last mode number seen while connected
        self._armed: bool | None = None
        self._asked_modes: dict[int, float] = {}  # mode number -> asked until
        self._disarm_until = -math.inf

    def asked_mode(self, number: int, now: float) -> None:
        self._asked_modes[number] = now + self.grace_s

    def asked_disarm(self, now: float) -> None:
        self._disarm_until = now + self.grace_s

    def take_back(self) -> None:
        """The operator acted through flightlink (armed, took off, set a mode, landed): the vehicle is ours."""
        self.foreign_mode = ""

    def observe(self, s: VehicleState, now: float, wall: float) -> str:
        """The interruption this state shows, "" if none."""
        link, was = s.link, self._link
        self._link = link
        if link is LinkState.LOST:
            if was is not LinkState.LOST and was is not None:
                self._lost = True
                return f"link lost at {_clock_text(wall)}"
            return ""
        if link is not LinkState.CONNECTED:
            return ""
        if self._mode is None:
            self._mode, self._armed = s.mode_number, s.armed
            return ""
        if self._lost:
            self._lost = False
            why = f"link back at {_clock_text(wall)}"
            if s.mode_number != self._mode:  # changed while we could not see it
                self.foreign_mode = s.mode
                why += f", in mode {s.mode} set by another"
            self._mode, self._armed = s.mode_number, s.armed
            return why
        why = []
        if s.mode_number != self._mode:
            self._mode = s.mode_number
            if self._asked_modes.pop(s.mode_number, -math.inf) >= now:
                self.foreign_mode = ""
            else:
                self.foreign_mode = s.mode
                why.append(f"mode {s.mode} set by another (RC pilot, ground station or failsafe) at {_clock_text(wall)}")
        if self._armed and not s.armed:
            if self._disarm_until < now:
                why.append(f"disarmed by the autopilot at {_clock_text(wall)}")
            self._disarm_until = -math.inf
        self._armed = s.armed
        return "; ".join(why)


class Requesting:
    """An `Autopilot` that tells the `Authority` which mode and disarm flightlink itself asks for, before
    asking (the heartbeat showing it may come back before `send_command` returns)."""

    def __init__(self, ap: Autopilot, authority: Authority, clock: Callable[[], float], lock: Any):
        self.ap = ap
        self.authority = authority
        self.clock = clock
        self.lock = lock

    def send_command(self, cmd: Cmd, params: tuple[float, ...]) -> float:
        with self.lock:
            if cmd is Cmd.SET_MODE:
                self.authority.asked_mode(int(params[1]), self.clock())
            elif cmd is Cmd.ARM_DISARM and not params[0]:
                self.authority.asked_disarm(self.clock())
        return self.ap.send_command(cmd, params)

    def mode_number(self, name: str) -> int | None:
        return self.ap.mode_number(name)

    def wait_ack(self, cmd: Cmd, sent_at: float, timeout: float) -> Ack | None:
        return self.ap.wait_ack(cmd, sent_at, timeout)

    def wait_until(self, predicate: Callable[[VehicleState], bool], timeout: float) -> bool:
        return self.ap.wait_until(predicate, timeout)

    def snapshot(self) -> VehicleState:
        return self.ap.snapshot()

    def __getattr__(self, name: str) -> Any:  # the set-point writes the procedures' callers use (send_rc)
        return getattr(self.ap, name)


# ---------------------------------------------------------------------------------------------------------
# Discrete actions


class Autopilot(Protocol):
    """What an action procedure needs from the link."""

    def send_command(self, cmd: Cmd, params: tuple[float, ...]) -> float:
        """Send a COMMAND_LONG; returns the (monotonic) send time."""

    def mode_number(self, name: str) -> int | None:
        """ArduCopter's number for a mode name, None if there is no such mode."""

    def wait_ack(self, cmd: Cmd, sent_at: float, timeout: float) -> Ack | None: ...

    def wait_until(self, predicate: Callable[[VehicleState], bool], timeout: float) -> bool: ...

    def snapshot(self) -> VehicleState: ...


@dataclass(frozen=True)
class ActionConfig:
    ack_timeout_s: float = 1.0
    retries: int = 2  # extra sends when no ACK came (only where repeating is harmless)
    effect_timeout_s: float = 2.5
    takeoff_timeout_s: float = 15.0
    default_height: float = 1.5


TEXT_GRACE_S = 0.3


def _why(ap: Autopilot, since: float) -> str:
    """The autopilot's own words after a refusal: status texts since the command, without ArduPilot's prefix."""
    texts = [t.split(": ", 1)[1] if t.startswith(("Arm: ", "PreArm: ")) else t for t in ap.snapshot().texts_since(since)]
    return "; ".join(dict.fromkeys(texts))


def _send(ap: Autopilot, cfg: ActionConfig, cmd: Cmd, params: tuple[float, ...], retry: bool,
          wait_ack: bool = True) -> tuple[Ack | None, float]:
    first = None
    for _ in range(1 + (cfg.retries if retry else 0)):
        sent = ap.send_command(cmd, params)
        first = sent if first is None else first
        ack = ap.wait_ack(cmd, sent, cfg.ack_timeout_s)
        if ack is Ack.TEMPORARILY_REJECTED:
            continue
        if ack is not None:
            return ack, first
    return None, first or 0.0


def _refused(what: str, ack: Ack | None, ap: Autopilot, since: float) -> tuple[bool, str]:
    if ack is None:
        return False, f"{what} failed: no COMMAND_ACK from the autopilot"
    # ArduPilot's reason is a STATUSTEXT that may trail the ACK: give it a moment
    ap.wait_until(lambda s: bool(s.texts_since(since)), TEXT_GRACE_S)
    why = _why(ap, since)
    return False, f"{what} refused: {why}" if why else f"{what} refused ({ack.value})"


def set_mode(ap: Autopilot, cfg: ActionConfig, name: str) -> tuple[bool, str]:
    name = name.strip().upper()
    number = ap.mode_number(name)
    if number is None:
        return False, f"mode {name!r} refused: no such ArduCopter mode"
    if ap.snapshot().mode == name:
        return True, f"mode {name}"
    # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1, as ArduPilot expects
    ack, sent = _send(ap, cfg, Cmd.SET_MODE, (1, number, 0, 0, 0, 0, 0), retry=True)
    if ack is not Ack.ACCEPTED:
        return _refused(f"mode {name}", ack, ap, sent)
    if not ap.wait_until(lambda s: s.mode == name, cfg.effect_timeout_s):
        return False, f"mode {name} accepted but the heartbeat still shows {ap.snapshot().mode}"
    return True, f"mode {name}"


def arm(ap: Autopilot, cfg: ActionConfig) -> tuple[bool, str]:
    """Arm in GUIDED (take-off needs it), or in the pilot mode the operator chose (LOITER, POSHOLD, ALT_HOLD)."""
    s = ap.snapshot()
    if s.armed:
        return True, "already armed"
    if s.mode not in {GUIDED, "LOITER", "POSHOLD", "ALT_HOLD"}:
        ok, msg = set_mode(ap, cfg, GUIDED)
        if not ok:
            return False, f"arm refused: {msg}"
    ack, sent = _send(ap, cfg, Cmd.ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), retry=True)
    if ack is not Ack.ACCEPTED:
        return _refused("arm", ack, ap, sent)
    if not ap.wait_until(lambda s: s.armed, cfg.effect_timeout_s):
        return False, "arm accepted but the heartbeat does not show armed"
    return True, f"armed in {ap.snapshot().mode}"


def disarm(ap: Autopilot, cfg: ActionConfig) -> tuple[bool, str]:
    if not ap.snapshot().armed:
        return True, "already disarmed"
    ack, sent = _send(ap, cfg, Cmd.ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), retry=True)
    if ack is not Ack.ACCEPTED:
        ok, msg = _refused("disarm", ack, ap, sent)
        if ack is not None and ap.snapshot().airborne:
            msg = "disarm refused: the vehicle is flying (land first)"
        return ok, msg
    if not ap.wait_until(lambda s: not s.armed, cfg.effect_timeout_s):
        return False, "disarm accepted but the heartbeat still shows armed"
    return True, "disarmed"


def takeoff(ap: Autopilot, cfg: ActionConfig, height: float, limits: Limits) -> tuple[bool, str]:
    s = ap.snapshot()
    h = height if height > 0 else cfg.default_height
    if h > limits.max_height:
        return False, f"takeoff refused: {h:.1f} m is above the {limits.max_height:.1f} m limit"
    if s.airborne:
        return False, "takeoff refused: already flying"
    if not s.armed:
        return False, "takeoff refused: not armed (arm first)"
    if s.mode != GUIDED:
        ok, msg = set_mode(ap, cfg, GUIDED)
        if not ok:
            return False, f"takeoff refused: {msg}"
    # not repeated blindly: a second NAV_TAKEOFF while climbing is refused, so retry only while still landed
    ack, sent = None, 0.0
    for _ in range(1 + cfg.retries):
        sent = ap.send_command(Cmd.TAKEOFF, (0, 0, 0, 0, 0, 0, h))
        ack = ap.wait_ack(Cmd.TAKEOFF, sent, cfg.ack_timeout_s)
        if ack is not None or ap.snapshot().airborne:
            break
    if ack is not Ack.ACCEPTED:
        if ack is not None:
            ap.wait_until(lambda s: bool(s.texts_since(sent)), TEXT_GRACE_S)
        why = _why(ap, sent)
        if not ap.snapshot().armed:
            why = why or "disarmed"
        return False, f"takeoff refused: {why}" if why else f"takeoff refused ({ack.value if ack else 'no ACK'})"
    if not ap.wait_until(lambda s: s.relative_alt >= 0.9 * h or not s.armed or s.mode != GUIDED,
                         cfg.takeoff_timeout_s):
        return False, f"takeoff accepted but {0.9 * h:.1f} m not reached in {cfg.takeoff_timeout_s:.0f} s"
    s = ap.snapshot()
    if not s.armed:
        return False, "takeoff aborted: disarmed"
    if s.mode != GUIDED:
        return False, f"takeoff interrupted: mode {s.mode}"
    return True, f"took off to {ap.snapshot().relative_alt:.1f} m"


def land(ap: Autopilot, cfg: ActionConfig) -> tuple[bool, str]:
    if ap.snapshot().mode == LAND:
        return True, "landing"
    ok, msg = set_mode(ap, cfg, LAND)
    return (True, "landing") if ok else (False, msg.replace(f"mode {LAND}", "land"))


# ---------------------------------------------------------------------------------------------------------
# Measuring ourselves


class Stats:
    """A bounded, time-stamped sample of a quantity (latency, interval): median / p99 / jitter over a window."""

    def __init__(self, size: int = 4000, window_s: float = 10.0):
        self.samples: deque[tuple[float, float]] = deque(maxlen=size)
        self.window_s = window_s

    def add(self, v: float, now: float | None = None) -> None:
        self.samples.append((time.monotonic() if now is None else now, v))

    def recent(self, now: float | None = None) -> list[float]:
        now = time.monotonic() if now is None else now
        return [v for t, v in self.samples if now - t <= self.window_s]

    def summary(self, scale: float = 1000.0, now: float | None = None) -> dict[str, float]:
        """Over the last `window_s` seconds; times in ms by default."""
        v = sorted(self.recent(now))
        if not v:
            return {"n": 0}
        return {"n": len(v), "window_s": self.window_s, "median": round(statistics.median(v) * scale, 3),
                "p99": round(v[min(len(v) - 1, int(0.99 * len(v)))] * scale, 3),
                "max": round(v[-1] * scale, 3),
                "std": round((statistics.pstdev(v) if len(v) > 1 else 0.0) * scale, 3),
                "mean": round(statistics.fmean(v) * scale, 3)}


class RateMeter:
    """Intervals between events (the set-point stream): rate and jitter over the last window."""

    def __init__(self, window_s: float = 10.0) -> None:
        self.intervals = Stats(window_s=window_s)
        self._last: float | None = None

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self._last is not None:
            self.intervals.add(now - self._last, now)
        self._last = now

    def summary(self, now: float | None = None) -> dict[str, float]:
        s = self.intervals.summary(now=now)
        if s.get("n"):
            s["rate_hz"] = round(1000.0 / s["mean"], 2)
        return s


def new_outcome(cmd: Command, ok: bool, message: str) -> Outcome:
    return Outcome(command_id=cmd.command_id, source=cmd.source, action=cmd.action, ok=ok, message=message,
                   time=time.time())
