"""The discrete actions (set a mode, arm, disarm, take off, land) as procedures on an abstract autopilot: send,
wait for the COMMAND_ACK, retry where repeating is harmless, wait for the effect, and say why in the autopilot's
own words when it refuses. Pure: `services.flightlink.mavlink_io` implements `Autopilot` over MAVLink."""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from common.mavlink import CopterMode, MavResult
from services.flightlink.setpoints import Limits
from services.flightlink.vehicle import Authority, VehicleState

TAKEOFF_HEIGHT = 1.5  # m, when a Command gives none: flightlink's configuration takes its default from here
# the modes an ARM keeps: GUIDED (take-off needs it) and the pilot modes an operator may choose to arm in
ARMING_MODES = frozenset({CopterMode.GUIDED, CopterMode.LOITER, CopterMode.POSHOLD, CopterMode.ALT_HOLD})


class Cmd(enum.StrEnum):
    """The MAV_CMDs flightlink sends (mapped onto pymavlink's enum by the I/O layer)."""

    ARM_DISARM = "COMPONENT_ARM_DISARM"
    TAKEOFF = "NAV_TAKEOFF"
    SET_MODE = "DO_SET_MODE"


class Autopilot(Protocol):
    """What an action procedure needs from the link."""

    def send_command(self, cmd: Cmd, params: tuple[float, ...]) -> float:
        """Send a COMMAND_LONG; returns the (monotonic) send time."""

    def mode_number(self, name: str) -> int | None:
        """ArduCopter's number for a mode name, None if there is no such mode."""

    def wait_ack(self, cmd: Cmd, sent_at: float, timeout: float) -> MavResult | None: ...

    def wait_until(self, predicate: Callable[[VehicleState], bool], timeout: float) -> bool: ...

    def snapshot(self) -> VehicleState: ...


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

    def wait_ack(self, cmd: Cmd, sent_at: float, timeout: float) -> MavResult | None:
        return self.ap.wait_ack(cmd, sent_at, timeout)

    def wait_until(self, predicate: Callable[[VehicleState], bool], timeout: float) -> bool:
        return self.ap.wait_until(predicate, timeout)

    def snapshot(self) -> VehicleState:
        return self.ap.snapshot()

    def __getattr__(self, name: str) -> Any:  # the set-point writes the procedures' callers use (send_rc)
        return getattr(self.ap, name)



@dataclass(frozen=True)
class ActionConfig:
    ack_timeout_s: float = 1.0
    retries: int = 2  # extra sends when no ACK came (only where repeating is harmless)
    effect_timeout_s: float = 2.5
    takeoff_timeout_s: float = 15.0
    default_height: float = TAKEOFF_HEIGHT


TEXT_GRACE_S = 0.3


def _why(ap: Autopilot, since: float) -> str:
    """The autopilot's own words after a refusal: status texts since the command, without ArduPilot's prefix."""
    texts = [t.split(": ", 1)[1] if t.startswith(("Arm: ", "PreArm: ")) else t for t in ap.snapshot().texts_since(since)]
    return "; ".join(dict.fromkeys(texts))


def _send(ap: Autopilot, cfg: ActionConfig, cmd: Cmd, params: tuple[float, ...], retry: bool,
          wait_ack: bool = True) -> tuple[MavResult | None, float]:
    first = None
    for _ in range(1 + (cfg.retries if retry else 0)):
        sent = ap.send_command(cmd, params)
        first = sent if first is None else first
        ack = ap.wait_ack(cmd, sent, cfg.ack_timeout_s)
        if ack is MavResult.TEMPORARILY_REJECTED:
            continue
        if ack is not None:
            return ack, first
    return None, first or 0.0


def _refused(what: str, ack: MavResult | None, ap: Autopilot, since: float) -> tuple[bool, str]:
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
    if ack is not MavResult.ACCEPTED:
        return _refused(f"mode {name}", ack, ap, sent)
    if not ap.wait_until(lambda s: s.mode == name, cfg.effect_timeout_s):
        return False, f"mode {name} accepted but the heartbeat still shows {ap.snapshot().mode}"
    return True, f"mode {name}"


def arm(ap: Autopilot, cfg: ActionConfig) -> tuple[bool, str]:
    """Arm in GUIDED (take-off needs it), or in the pilot mode the operator chose (LOITER, POSHOLD, ALT_HOLD)."""
    s = ap.snapshot()
    if s.armed:
        return True, "already armed"
    if s.mode not in ARMING_MODES:
        ok, msg = set_mode(ap, cfg, CopterMode.GUIDED)
        if not ok:
            return False, f"arm refused: {msg}"
    ack, sent = _send(ap, cfg, Cmd.ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), retry=True)
    if ack is not MavResult.ACCEPTED:
        return _refused("arm", ack, ap, sent)
    if not ap.wait_until(lambda s: s.armed, cfg.effect_timeout_s):
        return False, "arm accepted but the heartbeat does not show armed"
    return True, f"armed in {ap.snapshot().mode}"


def disarm(ap: Autopilot, cfg: ActionConfig) -> tuple[bool, str]:
    if not ap.snapshot().armed:
        return True, "already disarmed"
    ack, sent = _send(ap, cfg, Cmd.ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), retry=True)
    if ack is not MavResult.ACCEPTED:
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
    if s.mode != CopterMode.GUIDED:
        ok, msg = set_mode(ap, cfg, CopterMode.GUIDED)
        if not ok:
            return False, f"takeoff refused: {msg}"
    # not repeated blindly: a second NAV_TAKEOFF while climbing is refused, so retry only while still landed
    ack, sent = None, 0.0
    for _ in range(1 + cfg.retries):
        sent = ap.send_command(Cmd.TAKEOFF, (0, 0, 0, 0, 0, 0, h))
        ack = ap.wait_ack(Cmd.TAKEOFF, sent, cfg.ack_timeout_s)
        if ack is not None or ap.snapshot().airborne:
            break
    if ack is not MavResult.ACCEPTED:
        if ack is not None:
            ap.wait_until(lambda s: bool(s.texts_since(sent)), TEXT_GRACE_S)
        why = _why(ap, sent)
        if not ap.snapshot().armed:
            why = why or "disarmed"
        return False, f"takeoff refused: {why}" if why else f"takeoff refused ({ack.value if ack else 'no ACK'})"
    if not ap.wait_until(lambda s: s.relative_alt >= 0.9 * h or not s.armed or s.mode != CopterMode.GUIDED,
                         cfg.takeoff_timeout_s):
        return False, f"takeoff accepted but {0.9 * h:.1f} m not reached in {cfg.takeoff_timeout_s:.0f} s"
    s = ap.snapshot()
    if not s.armed:
        return False, "takeoff aborted: disarmed"
    if s.mode != CopterMode.GUIDED:
        return False, f"takeoff interrupted: mode {s.mode}"
    return True, f"took off to {ap.snapshot().relative_alt:.1f} m"


def land(ap: Autopilot, cfg: ActionConfig) -> tuple[bool, str]:
    if ap.snapshot().mode == CopterMode.LAND:
        return True, "landing"
    ok, msg = set_mode(ap, cfg, CopterMode.LAND)
    return (True, "landing") if ok else (False, msg.replace(f"mode {CopterMode.LAND}", "land"))

