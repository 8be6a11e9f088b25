"""flightlink's decisions, on injected clocks and an injected autopilot: which Command to follow and on which
queue its action runs, which set-point to write now and how, when to write it, when silence lands the vehicle,
what the hover and take-off procedures do, whether an ARM is refused, and the Telemetry that reports it all.

The shell (`services.flightlink.main`) only wires threads and I/O to it. Four of its threads call in (Commands,
the set-point loop, the action workers, Telemetry) and a fifth reads the status: every piece of state here is
read and changed under the one lock, and a set-point is chosen and written under it too, so that two writers
cannot interleave a stick override and its release.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from common.keys import Service
from common.mavlink import HOLDING_MODES, PILOT_MODES, CopterMode
from common.messages import (
    Action,
    Command,
    CommandSource,
    Header,
    LinkState,
    Outcome,
    Telemetry,
    new_session_id,
)
from common.stats import RateMeter, Window
from services.flightlink import envelope, procedures, safety
from services.flightlink.envelope import Envelope
from services.flightlink.gate import BurstLog, Gate, Refusal, Silence, needs_consent, new_epoch, published_at
from services.flightlink.procedures import ActionConfig, Requesting
from services.flightlink.setpoints import ControlOutput, Limits, setpoint_to_attitude, setpoint_to_rc
from services.flightlink.vehicle import Authority, VehicleState

OUTCOMES_KEPT = 8
PARAMS_WAIT_S = 3.0  # the longest an ARM waits for the parameters read at connect (two tries take about 1 s)
# While Commands stream each one writes at once: the keepalive waits this much longer than a period, so that
# a slightly late Command is not doubled by a keepalive just before it.
KEEPALIVE_SLACK = 1.25
CENTRED = (1500, 1500, 1500, 1500)  # roll, pitch, throttle, yaw PWM: sticks centred, throttle holding height
FLIGHTLINK = Service.FLIGHTLINK.value


class Link(procedures.Autopilot, Protocol):
    """What the controller needs of the autopilot connection beyond the procedures' commands."""

    def send_velocity(self, forward: float, right: float, down: float, yaw_rate: float) -> bool: ...

    def send_attitude(self, q: list[float], thrust: float) -> bool: ...

    def send_rc(self, roll: int, pitch: int, throttle: int, yaw: int) -> bool: ...

    def release_rc(self) -> bool: ...

    def wait_params(self, timeout: float) -> bool:
        """Wait until the parameters read at connect have come (True) or `timeout` passed."""

    def watched_params(self) -> Mapping[str, float | None]: ...


@dataclass(frozen=True)
class Settings:
    """What the controller is told by flightlink's configuration (where every default is written)."""

    control: ControlOutput
    limits: Limits
    envelope: Envelope
    hover_after_s: float
    land_after_s: float
    console_hold_s: float
    max_command_age_s: float
    future_skew_s: float  # the bus's clock-skew tolerance
    setpoint_hz: float
    max_setpoint_hz: float
    takeoff_height: float
    source_system: int  # for the arm check: the GCS failsafe must count our heartbeats
    link: str  # named in the arm refusal's advice
    allow_no_gcs_failsafe: bool


class Write(enum.StrEnum):
    """What `output` did."""

    NONE = "none"  # nothing to write: not flying in the output's mode, taking off, another has the vehicle
    HELD = "held"  # the rate cap's slot is not free yet: the demand goes out at the next one
    VELOCITY = "velocity"
    ATTITUDE = "attitude"
    RC = "rc"  # the demand as sticks, in a pilot mode
    CENTRED = "centred"  # centred sticks in GUIDED, ready for LOITER
    RELEASE = "release"  # the sticks given back (RC override off)


class Queue(enum.StrEnum):
    """The action worker an admitted action runs on."""

    ACTIONS = "actions"
    URGENT = "urgent"  # an operator's hover or land, the silence LAND: never behind a running take-off


@dataclass(frozen=True)
class Admission:
    """What became of one Command."""

    write: bool = False  # it counts: write the set-point now
    run: Command | None = None  # a discrete action to run on `queue`
    queue: Queue = Queue.ACTIONS
    refused: Refusal | None = None
    outcome: bool = False  # an outcome was kept (an action ignored): Telemetry should say so now


@dataclass(frozen=True)
class Tick:
    """What one round of the set-point loop found."""

    interruption: str = ""  # a new control epoch, and why: Telemetry should say so now
    land: Command | None = None  # the silence LAND, to run on the urgent queue
    write: Write = Write.NONE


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


def queue_for(cmd: Command) -> Queue:
    """An operator's hover or land (and the silence LAND) do not wait behind a running take-off."""
    urgent = cmd.action in (Action.LAND, Action.HOVER) and (cmd.source is CommandSource.CONSOLE or not cmd.command_id)
    return Queue.URGENT if urgent else Queue.ACTIONS


def choose_write(control: ControlOutput, s: VehicleState, taking_off: bool, rc_active: bool) -> Write:
    """How the set-point goes out for this vehicle state, when no one else has the vehicle."""
    flying_guided = s.mode == CopterMode.GUIDED and s.airborne and not taking_off
    if control is ControlOutput.RC:
        if s.mode in PILOT_MODES:
            return Write.RC
        if flying_guided:
            return Write.CENTRED
        # leaving the pilot modes (LAND, RTL): give the sticks back
        return Write.RELEASE if rc_active else Write.NONE
    if flying_guided:
        return Write.VELOCITY if control is ControlOutput.VELOCITY else Write.ATTITUDE
    return Write.NONE


def _header(seq: int, wall: float) -> Header:
    return Header(seq=seq, capture_time=wall, stamps={FLIGHTLINK: wall})


class Controller:
    """flightlink's decisions. `clock` is monotonic (timeouts, the silence rule, the rate cap), `wall` the
    clock Command headers are dated on; `next_seq` numbers what it makes; `wake` tells the set-point loop
    that a demand waits for the rate cap's next slot."""

    def __init__(self, settings: Settings, ap: Link, *, clock: Callable[[], float], wall: Callable[[], float],
                 log: logging.Logger, next_seq: Callable[[], int], wake: Callable[[], None] = lambda: None,
                 epoch: Callable[[], int] = new_epoch, gcs_session: int = 0):
        self.settings = settings
        self.ap = ap
        self.clock = clock
        self.wall = wall
        self.log = log
        self.next_seq = next_seq
        self.wake = wake
        self._lock = threading.Lock()
        self.gate = Gate(hover_after_s=settings.hover_after_s, land_after_s=settings.land_after_s,
                         console_hold_s=settings.console_hold_s, limits=settings.limits,
                         max_age_s=settings.max_command_age_s, future_skew_s=settings.future_skew_s,
                         start=clock(), epoch=epoch)
        self.authority = Authority()
        self.actions = ActionConfig(default_height=settings.takeoff_height)
        # the procedures' view of the autopilot: what they ask for is not taken for an interruption
        self.actions_ap = Requesting(ap, self.authority, clock, self._lock)
        self.cap = RateCap(settings.max_setpoint_hz)
        self.refusals = BurstLog()
        self.outcomes: deque[Outcome] = deque(maxlen=OUTCOMES_KEPT)
        # the ground station's requests as Commands of our own: one session, rising seq, one id per request
        self.gcs_session = gcs_session or new_session_id()
        self._gcs_seq = 0
        self.busy = ""  # the action being run
        self.taking_off = False
        self.rc_active = False  # our RC override holds the sticks: give them back when done
        self.last_write = 0.0
        self.last_attempt = 0.0
        self.pending_published: float | None = None
        self.latency = Window()
        self.setpoint_rate = RateMeter()

    # --- Commands
    def ground_station_command(self, action: Action, mode: str, height: float, what: str) -> Command:
        """A ground station's request as a Command of the ground_station source. It carries no consent (epoch
        0): the operator's processes alone give that, so it may land or disarm on the ground, not arm, take
        off or switch to a flying mode."""
        with self._lock:
            self._gcs_seq += 1
            seq = self._gcs_seq
        return Command(header=_header(seq, self.wall()), source=CommandSource.GROUND_STATION,
                       session=self.gcs_session, action=action, command_id=seq, mode=mode, height=height,
                       note=f"ground station {what}")

    def on_command(self, cmd: Command) -> Admission:
        now, wall = self.clock(), self.wall()
        with self._lock:
            if cmd.source is CommandSource.GROUND_STATION and cmd.session != self.gcs_session:
                # only flightlink makes these, from its forwarded ground station: one on the bus is an impostor
                if self.refusals.note("ground_station", now) is not None:
                    self.log.warning("Command claiming the ground_station source dropped: only flightlink makes those")
                return Admission()
            decision = self.gate.on_command(cmd, now, wall)
            if decision.refused is not None:
                unlogged = self.refusals.note(decision.refused.value, now)
            elif decision.ignored:
                self.outcomes.append(self._outcome(cmd, False, decision.ignored))
        if decision.refused is not None:
            if unlogged is not None:
                more = f" ({unlogged} more since the last such line)" if unlogged else ""
                self.log.warning("Command dropped (%s) from %s session %x seq %d, published %.3f s ago%s",
                                 decision.refused.value, cmd.source.value, cmd.session, cmd.header.seq,
                                 wall - published_at(cmd), more)
            return Admission(refused=decision.refused)
        if decision.ignored:
            self.log.info("%s from %s: %s", cmd.action.value, cmd.source.value, decision.ignored)
        run = decision.execute
        if run is not None:
            self.log.info("%s #%d from %s", cmd.action.value, cmd.command_id, cmd.source.value)
        return Admission(write=True, run=run, queue=queue_for(run) if run is not None else Queue.ACTIONS,
                         outcome=bool(decision.ignored))

    def source_gone(self, source: CommandSource) -> None:
        """A command source's process is gone: hover at once if it was the one followed."""
        with self._lock:
            followed = self.gate.source_gone(source)
        if followed:
            self.log.warning("%s is gone (liveliness): hovering", source.value)
            self.output()

    def add_outcome(self, cmd: Command, ok: bool, message: str) -> None:
        with self._lock:
            self.outcomes.append(self._outcome(cmd, ok, message))

    def _outcome(self, cmd: Command, ok: bool, message: str) -> Outcome:
        return Outcome(command_id=cmd.command_id, source=cmd.source, action=cmd.action, ok=ok, message=message,
                       time=self.wall())

    # --- set-points
    def output(self, published: float | None = None) -> Write:
        """Write the current set-point (on each Command, and at least at setpoint_hz), at most at
        max_setpoint_hz: a demand that comes sooner goes out at the cap's next slot, from the set-point loop.
        `published`: when the Command that asked for it was published (wall clock), for the latency figure."""
        return self._output(self.clock(), published)

    def _output(self, now: float, published: float | None) -> Write:
        s = self.ap.snapshot()
        if s.link is not LinkState.CONNECTED or not s.armed:
            return Write.NONE
        with self._lock:
            if not self.cap.take(now):
                self.pending_published = published or self.pending_published
                self.wake()
                return Write.HELD
            sp = self.gate.setpoint(now)
            if self.authority.foreign_mode:
                # another has the vehicle (RC pilot, ground station, failsafe): no set-point fights it
                if not self.rc_active:
                    return Write.NONE
                self.ap.release_rc()
                self.rc_active = False
                return Write.RELEASE
            cfg = self.settings
            sp = envelope.shape(sp, s, cfg.envelope, cfg.limits)
            write = choose_write(cfg.control, s, self.taking_off, self.rc_active)
            sent = False
            if write is Write.RC:
                sent = self.ap.send_rc(*setpoint_to_rc(sp))
                self.rc_active = True
            elif write is Write.CENTRED:
                sent = self.ap.send_rc(*CENTRED)
                self.rc_active = True
            elif write is Write.RELEASE:
                self.ap.release_rc()
                self.rc_active = False
            elif write is Write.VELOCITY:
                sent = self.ap.send_velocity(sp.forward, sp.right, sp.down, sp.yaw_rate)
            elif write is Write.ATTITUDE:
                att = setpoint_to_attitude(sp, s.attitude[2], cfg.limits, s.velocity_ned)
                sent = self.ap.send_attitude(att.quaternion(), att.thrust)
            if sent:
                self.last_write = now
                self.setpoint_rate.tick(now)
                if published:
                    self.latency.add(self.wall() - published, now)
            return write

    def tick(self) -> Tick:
        """One round of the set-point loop: interruptions, the silence rule, a held demand or the keepalive."""
        now = self.clock()
        s = self.ap.snapshot()
        why = self.check_interruption(s, now)
        land = None
        with self._lock:
            silence = self.gate.check_silence(now, s.airborne, pilot_has_it=bool(self.authority.foreign_mode))
            if silence is Silence.LAND and s.mode != CopterMode.LAND:
                note = f"no command for {self.gate.last_command_age(now):.1f} s: landing"
                land = Command(header=_header(self.next_seq(), self.wall()),
                               source=self.gate.following or CommandSource.ARBITER, action=Action.LAND,
                               command_id=0, note=note)
            published, due = None, False
            if self.cap.pending and now >= self.cap.next_at():
                published, self.pending_published, due = self.pending_published, None, True
            elif now >= self._next_keepalive(now):
                self.last_attempt, due = now, True
        if land is not None:
            self.log.warning(land.note)
        write = self._output(now, published) if due else Write.NONE
        return Tick(interruption=why, land=land, write=write)

    def _next_keepalive(self, now: float) -> float:
        """When the loop must write if no Command does: one period after the last write, with some slack
        while Commands stream."""
        if self.cap.pending:
            return self.cap.next_at()
        period = 1.0 / self.settings.setpoint_hz
        streaming = self.gate.last_command_age(now) < 2 * period
        return max(self.last_write, self.last_attempt) + (KEEPALIVE_SLACK if streaming else 1.0) * period

    def wait_s(self) -> float:
        """How long the set-point loop may sleep before its next round (a held demand wakes it sooner)."""
        now = self.clock()
        with self._lock:
            due = self._next_keepalive(now)
        return max(0.001, min(1.0 / self.settings.setpoint_hz, due - now))

    def check_interruption(self, s: VehicleState, now: float) -> str:
        """A new control epoch if the vehicle's state shows an interruption flightlink did not cause. Run on
        every state read that matters (set-points, Telemetry), so that no Telemetry shows a lost link under
        the old epoch."""
        with self._lock:
            why = self.authority.observe(s, now, self.wall())
            if why:
                self.gate.interrupt(why)
        if why:
            self.log.warning("interrupted: %s: set-points hold zero until the operator re-enters CONTROL", why)
        return why

    # --- actions
    def run(self, cmd: Command) -> tuple[bool, str]:
        """Run an admitted action to its end (seconds, on an action worker); (ok, what the operator is told)."""
        with self._lock:
            self.busy = cmd.action.value
        try:
            ok, msg = self._procedure(cmd)
            if ok and cmd.action is not Action.HOVER:
                with self._lock:  # the operator acted through us: the vehicle's mode is ours again
                    self.authority.take_back()
            return ok, msg
        finally:
            with self._lock:
                self.busy = ""

    def _procedure(self, cmd: Command) -> tuple[bool, str]:
        ap, acfg = self.actions_ap, self.actions
        if ap.snapshot().link is not LinkState.CONNECTED:
            return False, f"{cmd.action.value} refused: no link to the autopilot"
        with self._lock:  # queued before an interruption: the consent it carries is void
            epoch, interruption, foreign = self.gate.epoch, self.gate.interruption, self.authority.foreign_mode
        if needs_consent(cmd) and cmd.control_epoch != epoch:
            return False, f"{cmd.action.value} refused: interrupted: {interruption}; re-enter CONTROL"
        if cmd.action is Action.ARM:
            refusal = self.arm_refusal()
            return (False, refusal) if refusal else procedures.arm(ap, acfg)
        if cmd.action is Action.DISARM:
            return procedures.disarm(ap, acfg)
        if cmd.action is Action.LAND:
            return procedures.land(ap, acfg)
        if cmd.action is Action.SET_MODE:
            return procedures.set_mode(ap, acfg, cmd.mode)
        if cmd.action is Action.TAKEOFF:
            return self._takeoff(cmd)
        if cmd.action is Action.HOVER:
            return self._hover(foreign)
        return False, f"{cmd.action.value}: not an action flightlink knows"

    def _takeoff(self, cmd: Command) -> tuple[bool, str]:
        ap, acfg = self.actions_ap, self.actions
        with self._lock:  # no set-point while the autopilot climbs on its own
            self.taking_off = True
        try:
            ok, msg = procedures.takeoff(ap, acfg, cmd.height, self.settings.limits)
        finally:
            with self._lock:
                self.taking_off = False
        if not (ok and self.settings.control is ControlOutput.RC):
            return ok, msg
        # let the climb finish in GUIDED, then centred sticks with throttle 1500 first, or the copter sinks on
        # entering LOITER
        ap.wait_until(lambda s: abs(s.velocity_ned[2]) < 0.1, 3.0)
        with self._lock:
            self.ap.send_rc(*CENTRED)
            self.rc_active = True
        ok2, msg2 = procedures.set_mode(ap, acfg, CopterMode.LOITER)
        return ok2, f"{msg}, {msg2}" if ok2 else f"{msg}, but {msg2}"

    def _hover(self, foreign: str) -> tuple[bool, str]:
        ap, acfg = self.actions_ap, self.actions
        s = ap.snapshot()
        if not s.airborne:
            return True, "hover: on the ground, nothing to hold"
        if foreign:
            return False, f"hover: not switching back from {s.mode}, set by another, who has the vehicle"
        want = CopterMode.LOITER if self.settings.control is ControlOutput.RC else CopterMode.GUIDED
        if s.mode not in HOLDING_MODES | {CopterMode.GUIDED}:
            if want is CopterMode.LOITER:
                self.ap.send_rc(*CENTRED)
            ok, msg = procedures.set_mode(ap, acfg, want)
            if not ok:
                return False, f"hover refused: {msg}"
        self.output()
        return True, f"hovering in {ap.snapshot().mode}"

    def arm_refusal(self) -> str:
        """Why the vehicle must not be armed: it would not land by itself if flightlink died ("" = it would)."""
        if self.ap.snapshot().armed:
            return ""
        self.ap.wait_params(PARAMS_WAIT_S)  # an ARM right after connect waits for the connect's read
        cfg = self.settings
        return safety.arm_refusal(self.ap.watched_params(), cfg.source_system, cfg.link, cfg.allow_no_gcs_failsafe)

    # --- what we report
    def telemetry(self) -> Telemetry:
        now = self.clock()
        s = self.ap.snapshot()
        self.check_interruption(s, now)
        with self._lock:
            outcomes = list(self.outcomes)
            following = self.gate.following.value if self.gate.following else ""
            epoch, interruption = self.gate.epoch, self.gate.interruption
        return Telemetry(
            header=_header(self.next_seq(), self.wall()), link=s.link, armed=s.armed, mode=s.mode,
            mode_number=s.mode_number, airborne=s.airborne, has_position=s.has_position,
            position_ned=list(s.position_ned), velocity_ned=list(s.velocity_ned), position_time=s.position_time,
            attitude=list(s.attitude),
            battery_voltage=s.battery_voltage, battery_remaining=s.battery_remaining,
            heartbeat_age=s.heartbeat_age(now), status_text=s.status_text, following=following,
            outcomes=outcomes, control_epoch=epoch, interruption=interruption)

    def details(self) -> dict[str, Any]:
        s = self.ap.snapshot()
        params = dict(self.ap.watched_params())
        source_system = self.settings.source_system
        now = self.clock()
        with self._lock:
            return {"link": s.link.value, "autopilot_system": s.system_id, "mode": s.mode, "armed": s.armed,
                    "following": self.gate.following.value if self.gate.following else "", "busy": self.busy,
                    "control": self.settings.control.value,
                    "control_epoch": self.gate.epoch, "interruption": self.gate.interruption,
                    "foreign_mode": self.authority.foreign_mode,
                    "commands_refused": {k.value: v for k, v in self.gate.refused.items()},
                    "autopilot_params": params,
                    "gcs_failsafe": safety.describe_failsafe(params, source_system),
                    "fence": safety.describe_fence(params),
                    "cmd_to_mavlink_ms": self.latency.summary(now=now),
                    "setpoint_interval_ms": self.setpoint_rate.summary(now=now)}

    def stop(self) -> None:
        """Give the sticks back if we hold them."""
        with self._lock:
            if self.rc_active:
                self.ap.release_rc()
                self.rc_active = False
