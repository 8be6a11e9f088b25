"""The virtual RC pilot: a person's hands on a gamepad, flying the race through the RC service.

It watches the drone (Telemetry) as a person watches it, late by a reaction delay, decides where to go with the
same steering as the virtual gesture pilot (`services.pilot.core.steer`), turns that demand into stick
deflections, and moves the sticks with a hand's lag and tremor. It arms and takes off with ArduPilot's stick
gestures, races the gates in order and presses land after the last one. Two skill levels differ in delay,
tremor, lag and speed. `python -m tools.study.virtual_rc --track paper --skill beginner` runs the RC service
with it in place of a joystick.
"""

from __future__ import annotations

import collections
import enum
import math
import sys
import threading
from dataclasses import dataclass

import numpy as np

from common.config import load
from common.messages import LinkState, Setpoint, Telemetry
from common.service import run_service
from common.track import Track, load_track
from services.pilot.core import SteerParams, steer
from services.pilot.evaluate import GateCounter
from services.rc.core import Button, Rates, Sticks
from services.rc.main import NAME, RcConfig, make_setup


class Skill(enum.StrEnum):
    BEGINNER = "beginner"
    INTERMEDIATE = "intermediate"


@dataclass(frozen=True)
class HandModel:
    reaction_s: float  # how late the pilot sees the drone
    lag_s: float  # the thumbs' first-order lag towards the wanted deflection
    tremor: float  # standard deviation of the stick noise, fraction of travel
    cruise: float  # m/s the pilot dares along the track


SKILLS = {
    Skill.BEGINNER: HandModel(reaction_s=0.35, lag_s=0.25, tremor=0.05, cruise=1.1),
    Skill.INTERMEDIATE: HandModel(reaction_s=0.22, lag_s=0.15, tremor=0.025, cruise=1.5),
}


APPROACH_FLOOR = 0.45  # fraction of the pace kept at the gate itself ...
APPROACH_M = 6.0  # ... rising to the full pace this far out


class Step(enum.StrEnum):
    ARM = "arm"
    TAKEOFF = "takeoff"
    CLIMB = "climb"
    RACE = "race"
    LAND = "land"


class VirtualRcPilot:
    """A `StickDevice` that flies `track`; `observe` is fed every Telemetry."""

    def __init__(self, track: Track, rates: Rates, skill: Skill = Skill.INTERMEDIATE, seed: int = 0,
                 expo: float = 0.3, deadband: float = 0.05):
        self.track, self.rates, self.hand = track, rates, SKILLS[skill]
        self.rng = np.random.default_rng(seed)
        # LOITER brakes on its own acceleration limit, much later than GUIDED follows a velocity: a pilot on sticks
        # turns gently and keeps a slower pace than the gesture pilot's
        # (and never holds the throttle at the bottom, which would land)
        self.steer = SteerParams(cruise=self.hand.cruise, yaw_gain=0.8, max_yaw_rate=0.6, turn_slowdown=0.8,
                                 max_climb=0.6)
        self.expo, self.deadband = expo, deadband
        self.gates = GateCounter(track)
        self._seen: collections.deque[tuple[float, Telemetry]] = collections.deque(maxlen=400)
        self._lock = threading.Lock()
        self._now = 0.0
        self._stick = np.zeros(4)  # roll, pitch, throttle, yaw as the thumbs hold them
        self._last_t = 0.0
        self.step = Step.ARM
        self._step_since = 0.0

    def observe(self, t: Telemetry) -> None:
        with self._lock:
            self._seen.append((self._now, t))
            if t.has_position:
                self.gates.add(t.header.capture_time, t.position_ned)

    def _perceived(self, now: float) -> Telemetry | None:
        """The newest Telemetry at least the reaction delay old."""
        seen = None
        for at, t in self._seen:
            if now - at >= self.hand.reaction_s:
                seen = t
        return seen

    def _invert(self, u: float) -> float:
        """The stick deflection that the RC service's dead band and expo turn into `u`."""
        mag = min(1.0, abs(u))
        if mag == 0.0:
            return 0.0
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if (1 - self.expo) * mid + self.expo * mid**3 < mag else (lo, mid)
        return math.copysign(self.deadband + (lo + hi) / 2 * (1 - self.deadband), u)

    def _goto(self, step: Step, now: float) -> None:
        self.step, self._step_since = step, now

    def read(self, now: float) -> Sticks | None:
        with self._lock:
            self._now = now
            t = self._perceived(now)
            done = self.gates.complete
        held = now - self._step_since
        want = np.zeros(4)
        buttons: frozenset[Button] = frozenset()
        if t is None or t.link is not LinkState.CONNECTED or not t.has_position:
            pass
        elif self.step is Step.ARM:
            if t.armed:
                self._goto(Step.TAKEOFF, now)
            elif held > 1.0:  # throttle down, yaw right, held until the motors spin
                want = np.array([0.0, 0.0, -1.0, 1.0])
        elif self.step is Step.TAKEOFF:
            if t.airborne:
                self._goto(Step.CLIMB, now)
            elif held > 0.8:
                want = np.array([0.0, 0.0, 0.8, 0.0])
        elif self.step is Step.CLIMB:
            if held > 1.5 and t.mode == "LOITER":
                self._goto(Step.RACE, now)
        elif self.step is Step.RACE:
            if done:
                self._goto(Step.LAND, now)
            else:
                gate = self.track.gates[min(self.gates.next, len(self.track.gates) - 1)]
                pos = np.asarray(t.position_ned)
                sp = steer(gate, pos, t.attitude[2], self.steer)
                # slower near the gate, where a late brake in LOITER would carry it past the opening
                near = min(1.0, APPROACH_FLOOR + float(np.linalg.norm(gate.centre[:2] - pos[:2])) / APPROACH_M)
                sp = Setpoint(forward=sp.forward * near, right=sp.right * near, down=sp.down, yaw_rate=sp.yaw_rate)
                r = self.rates
                want = np.array([self._invert(sp.right / r.speed), self._invert(sp.forward / r.speed),
                                 self._invert(-sp.down / r.climb), self._invert(sp.yaw_rate / r.yaw_rate)])
        elif self.step is Step.LAND and t.armed:
            buttons = frozenset({Button.LAND})
        dt = max(0.0, now - self._last_t)
        self._last_t = now
        a = 1.0 - math.exp(-dt / self.hand.lag_s) if dt > 0 else 0.0
        self._stick += a * (want - self._stick)
        # a thumb trembles on a stick it holds off centre, but not on one pushed against its end stop
        moving = (np.abs(want) > 0) & (np.abs(want) < 0.98)
        shown = np.clip(self._stick + self.rng.normal(0.0, self.hand.tremor, 4) * moving, -1, 1)
        roll, pitch, throttle, yaw = (float(v) for v in shown)
        return Sticks(left_x=yaw, left_y=throttle, right_x=roll, right_y=pitch, buttons=buttons)

    def close(self) -> None:
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = {"--track": "paper", "--skill": Skill.INTERMEDIATE.value, "--seed": "0"}
    rest = []
    it = iter(argv)
    for a in it:
        if a in extra:
            extra[a] = next(it, "")
        else:
            rest.append(a)
    try:
        skill = Skill(extra["--skill"])
        seed = int(extra["--seed"])
        track = load_track(extra["--track"])
    except ValueError as e:
        sys.stderr.write(f"virtual RC pilot: {e}\n")
        return 2
    cfg = load(RcConfig, rest, "python -m tools.study.virtual_rc",
               "The RC service flown by the virtual RC pilot (--track, --skill beginner|intermediate, --seed).")

    def open_(c: RcConfig) -> VirtualRcPilot:
        return VirtualRcPilot(track, c.rates, skill, seed, c.sticks.expo, c.sticks.deadband)

    return run_service(NAME, cfg, cfg.bus, make_setup(open_))


if __name__ == "__main__":
    sys.exit(main())
