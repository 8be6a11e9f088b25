"""The RC service's pure core: raw stick axes -> the pilot's four functions -> a `Command`.

- `StickMap`: which physical stick moves which function (Mode 2 by default: throttle and yaw on the left stick,
  pitch and roll on the right; Mode 1 swaps throttle and pitch), then a dead band and an expo curve per axis.
- `StickGestures`: ArduPilot's stick conventions on an injected clock. Throttle down with yaw full right held
  `hold_s` arms, throttle down with yaw full left held disarms on the ground; armed on the ground, throttle
  raised past `takeoff_throttle` takes off (in LOITER, ArduCopter lifts off when the throttle passes mid-stick);
  in the air, throttle held at the bottom lands. Buttons, when mapped, do the same at once.
- `RcPilot`: the four functions as a body-frame demand (full stick = the configured rates) in a `Command`,
  with the operator's consent: the control epoch Telemetry showed when the pilot armed or took off. After an
  interruption (a new epoch) the sticks fly nothing until the pilot centres them, which consents again.

Axes are normalised so that right and up are positive, -1..1. No bus, no device here.
"""

from __future__ import annotations

import enum
import math
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field

from common.config import ConfigError, option
from common.messages import Action, Command, CommandSource, Header, LinkState, Setpoint, Telemetry

# how long a discrete action rides on the Commands without flightlink's outcome in Telemetry: every Command is
# reliable, so a few repetitions are enough, and the sticks fly nothing while one is carried
ACTION_REPEAT_S = 1.0


class Stick(enum.StrEnum):
    """A physical axis: the left or right stick, horizontal (x, right +) or vertical (y, up +)."""

    LEFT_X = "left_x"
    LEFT_Y = "left_y"
    RIGHT_X = "right_x"
    RIGHT_Y = "right_y"


class Function(enum.StrEnum):
    ROLL = "roll"
    PITCH = "pitch"  # up (stick pushed away) = forward
    THROTTLE = "throttle"  # up = climb; centred holds the height, as LOITER's throttle does
    YAW = "yaw"


class StickMode(enum.StrEnum):
    MODE1 = "mode1"
    MODE2 = "mode2"


MODES: dict[StickMode, dict[Function, Stick]] = {
    StickMode.MODE2: {Function.YAW: Stick.LEFT_X, Function.THROTTLE: Stick.LEFT_Y,
                      Function.ROLL: Stick.RIGHT_X, Function.PITCH: Stick.RIGHT_Y},
    StickMode.MODE1: {Function.YAW: Stick.LEFT_X, Function.PITCH: Stick.LEFT_Y,
                      Function.ROLL: Stick.RIGHT_X, Function.THROTTLE: Stick.RIGHT_Y},
}


class Button(enum.StrEnum):
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"


@dataclass(frozen=True)
class Sticks:
    """One reading of the device: the four axes, -1..1, and the buttons held."""

    left_x: float = 0.0
    left_y: float = 0.0
    right_x: float = 0.0
    right_y: float = 0.0
    buttons: frozenset[Button] = frozenset()

    def axis(self, s: Stick) -> float:
        v = float(getattr(self, s.value))
        return max(-1.0, min(1.0, v)) if math.isfinite(v) else 0.0


@dataclass(frozen=True)
class Functions:
    roll: float = 0.0
    pitch: float = 0.0
    throttle: float = 0.0
    yaw: float = 0.0
    buttons: frozenset[Button] = frozenset()

    def centred(self) -> bool:
        return self.roll == 0.0 and self.pitch == 0.0 and self.throttle == 0.0 and self.yaw == 0.0


def shape(x: float, deadband: float, expo: float) -> float:
    """A dead band around centre, the rest rescaled to 0..1, then expo: (1 - e) u + e u^3 (soft near centre)."""
    mag = abs(x)
    if mag <= deadband:
        return 0.0
    u = min(1.0, (mag - deadband) / (1.0 - deadband))
    return math.copysign((1.0 - expo) * u + expo * u**3, x)


@dataclass(frozen=True)
class StickMap:
    mode: StickMode = option(StickMode.MODE2, "which stick does what: mode2 (throttle/yaw left, pitch/roll "
                                              "right) or mode1 (pitch/yaw left, throttle/roll right)")
    deadband: float = option(0.05, "dead band around each stick's centre, a fraction of full travel")
    expo: float = option(0.3, "expo, 0..1: 0 linear, higher is softer near centre (full stick stays full)")
    reverse: str = option("", "functions to reverse, comma-separated (roll, pitch, throttle, yaw)")

    def validate(self) -> None:
        if not 0.0 <= self.deadband < 0.5:
            raise ConfigError(f"--deadband {self.deadband}: must be 0..0.5")
        if not 0.0 <= self.expo <= 1.0:
            raise ConfigError(f"--expo {self.expo}: must be 0..1")
        self.reversed()

    def reversed(self) -> frozenset[Function]:
        names = [n.strip() for n in self.reverse.split(",") if n.strip()]
        try:
            return frozenset(Function(n) for n in names)
        except ValueError:
            raise ConfigError(f"--reverse {self.reverse!r}: expected names among "
                              f"{', '.join(f.value for f in Function)}") from None

    def apply(self, s: Sticks) -> Functions:
        rev = self.reversed()
        out = {}
        for fn, stick in MODES[self.mode].items():
            v = shape(s.axis(stick), self.deadband, self.expo)
            out[fn.value] = -v if fn in rev else v
        return Functions(**out, buttons=s.buttons)


@dataclass(frozen=True)
class Rates:
    """What full stick asks for: flightlink's default speed limits, so the whole travel is usable."""

    speed: float = option(3.0, "forward/right speed at full stick, m/s")
    climb: float = option(1.0, "climb or descent rate at full throttle travel, m/s")
    yaw_rate: float = option(1.0, "yaw rate at full stick, rad/s")

    def validate(self) -> None:
        for name, v, hi in (("--speed", self.speed, 20.0), ("--climb", self.climb, 5.0),
                            ("--yaw-rate", self.yaw_rate, 5.0)):
            if not 0.0 < v <= hi:
                raise ConfigError(f"{name} {v}: must be above 0 and at most {hi}")

    def setpoint(self, f: Functions) -> Setpoint:
        return Setpoint(forward=f.pitch * self.speed, right=f.roll * self.speed, down=-f.throttle * self.climb,
                        yaw_rate=f.yaw * self.yaw_rate)


@dataclass(frozen=True)
class GestureRules:
    hold_s: float = option(2.0, "how long an arm or disarm stick gesture must be held, seconds (ArduPilot: 2)")
    corner: float = option(0.9, "how far a stick must be pushed for the arm/disarm gesture, fraction of travel")
    takeoff_throttle: float = option(0.5, "armed on the ground, throttle above this fraction of its upper "
                                          "travel takes off")
    takeoff_height: float = option(2.0, "take-off height, metres")
    land_hold_s: float = option(3.0, "in the air, throttle held at the bottom this long lands, seconds (longer than "
                                     "an arm: a fast descent is no landing)")

    def validate(self) -> None:
        if not 0.2 <= self.hold_s <= 10.0:
            raise ConfigError(f"--hold-s {self.hold_s}: must be 0.2..10 seconds")
        if not 0.5 <= self.corner <= 1.0:
            raise ConfigError(f"--corner {self.corner}: must be 0.5..1")
        if not 0.1 <= self.takeoff_throttle <= 1.0:
            raise ConfigError(f"--takeoff-throttle {self.takeoff_throttle}: must be 0.1..1")
        if not 1.0 <= self.land_hold_s <= 20.0:
            raise ConfigError(f"--land-hold-s {self.land_hold_s}: must be 1..20 seconds")
        if not 0.5 <= self.takeoff_height <= 100.0:
            raise ConfigError(f"--takeoff-height {self.takeoff_height}: must be 0.5..100 metres")


class Phase(enum.StrEnum):
    UNKNOWN = "unknown"  # no Telemetry yet, or no link
    DISARMED = "disarmed"
    ARMED = "armed"  # on the ground
    FLYING = "flying"


@dataclass
class StickGestures:
    """Stick gestures and buttons -> at most one discrete action per gesture, on the caller's clock."""

    rules: GestureRules
    _held: Action = Action.NONE
    _since: float = 0.0
    _fired: bool = False

    def update(self, f: Functions, phase: Phase, now: float) -> Action:
        want = self._wanted(f, phase)
        if want is not self._held:
            self._held, self._since, self._fired = want, now, False
        if want is Action.NONE or self._fired:
            return Action.NONE
        instant = want is Action.TAKEOFF or bool(f.buttons)
        hold = self.rules.land_hold_s if want is Action.LAND else self.rules.hold_s
        if instant or now - self._since >= hold:
            self._fired = True
            return want
        return Action.NONE

    def _wanted(self, f: Functions, phase: Phase) -> Action:
        b = f.buttons
        c = self.rules.corner
        low = f.throttle <= -c
        if phase is Phase.DISARMED:
            return Action.ARM if (Button.ARM in b or (low and f.yaw >= c)) else Action.NONE
        if phase is Phase.ARMED:
            if Button.DISARM in b or (low and f.yaw <= -c):
                return Action.DISARM
            if Button.TAKEOFF in b or f.throttle >= self.rules.takeoff_throttle:
                return Action.TAKEOFF
            return Action.NONE
        if phase is Phase.FLYING and (Button.LAND in b or low):
            # throttle held at the bottom in LOITER descends to the ground, where ArduCopter lands and disarms:
            # held, it is the pilot's "land now", carried out by flightlink's LAND
            return Action.LAND
        return Action.NONE


def phase_of(t: Telemetry | None) -> Phase:
    if t is None or t.link is not LinkState.CONNECTED:
        return Phase.UNKNOWN
    if not t.armed:
        return Phase.DISARMED
    return Phase.FLYING if t.airborne else Phase.ARMED


@dataclass
class RcPilot:
    """The sticks and the vehicle's state -> the Command to publish now."""

    sticks: StickMap
    rates: Rates
    gestures: StickGestures
    session: int = field(default_factory=lambda: secrets.randbits(62) | 1)
    tele: Telemetry | None = None
    functions: Functions = field(default_factory=Functions)
    consent: int = 0  # the control epoch the pilot consented to
    action: Action = Action.NONE
    command_id: int = 0
    _next_id: int = 1
    _action_at: float = 0.0

    def on_telemetry(self, t: Telemetry) -> bool:
        before = phase_of(self.tele)
        self.tele = t
        changed = phase_of(t) is not before
        if self.action is not Action.NONE and any(o.source is CommandSource.RC and o.command_id == self.command_id
                                                  for o in t.outcomes):
            # flightlink has answered: the sticks fly again (a Command carrying an action flies no set-point)
            self.action = Action.NONE
            changed = True
        return changed

    def on_sticks(self, s: Sticks, now: float) -> bool:
        """A new device reading; True when the Command changes."""
        f = self.sticks.apply(s)
        changed = f != self.functions
        self.functions = f
        phase = phase_of(self.tele)
        if self.action is not Action.NONE and now - self._action_at > ACTION_REPEAT_S:
            self.action = Action.NONE  # no answer came: the action stays with flightlink's once-per-id rule
            changed = True
        act = self.gestures.update(f, phase, now)
        if act is not Action.NONE:
            self.action, self.command_id, self._action_at = act, self._next_id, now
            self._next_id += 1
            if act in (Action.ARM, Action.TAKEOFF) and self.tele is not None:
                self.consent = self.tele.control_epoch  # the pilot's own gesture: consent to fly
            changed = True
        epoch = self.tele.control_epoch if self.tele is not None else 0
        if phase is Phase.FLYING and self.consent != epoch and f.centred():
            self.consent = epoch  # back at centre after an interruption: the pilot takes the vehicle again
            changed = True
        return changed

    def demand(self) -> tuple[Setpoint, str]:
        phase = phase_of(self.tele)
        if phase is not Phase.FLYING:
            return Setpoint(), f"{phase.value}: sticks fly nothing on the ground"
        if self.tele is not None and self.consent != self.tele.control_epoch:
            return Setpoint(), "interrupted: centre the sticks to take over"
        return self.rates.setpoint(self.functions), "sticks"

    def command(self, header: Header) -> Command:
        sp, note = self.demand()
        return Command(header=header, source=CommandSource.RC, session=self.session, control_epoch=self.consent,
                       action=self.action, command_id=self.command_id, setpoint=sp,
                       height=self.gestures.rules.takeoff_height, state=phase_of(self.tele).value, note=note)

    def status(self) -> Mapping[str, object]:
        f = self.functions
        return {"phase": phase_of(self.tele).value, "sticks": [f.roll, f.pitch, f.throttle, f.yaw],
                "last_action": self.action.value, "consent": self.consent}
