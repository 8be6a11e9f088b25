"""The vehicle as flightlink hears it, whether the link counts as up, and who has the vehicle: the interruptions
(link lost or back, a mode or a disarm flightlink did not ask for) that void the operator's consent. Pure."""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace

from common.messages import LinkState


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
    position_time: float = -1.0  # the autopilot's time_boot of position_ned, seconds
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

