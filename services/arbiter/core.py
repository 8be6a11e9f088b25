"""The arbiter's pure core: gestures + hand + telemetry + liveliness in, one `Command` out (docs/design.md,
Grammar and Safety).

No bus here: the shell feeds messages and liveliness events in and publishes `command()` at a steady rate (and
at once whenever an input changed the output, within the shell's bound on that rate). Time comes from
injectable clocks, so every rule can be tested with a fake clock: `clock` (monotonic seconds, read when a
message arrives) drives all timers and the CONTROL filters; `wall` (epoch seconds) is only compared with the
capture time in message headers, to refuse a message whose age cannot be trusted. A sender's clock is never a
time base: a skewed or stepped wall clock can refuse input, never freeze or speed up a filter.

Nothing resumes by itself: the arbiter adopts flightlink's `control_epoch` only when the operator's gesture
sequence arms, takes off or enters CONTROL, and leaves CONTROL (hover) as soon as telemetry shows another epoch,
a lost link or no flightlink, saying why.

State: DISARMED / ARMED (on the ground), TAKING_OFF, FLYING (hovering, gestures are commands), CONTROL (the
hand flies), LANDING. What telemetry says wins: a vehicle that is not airborne gets no setpoints, whatever the
arbiter believed.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, get_args

from common.config import ConfigError, option
from common.keys import PERCEPTION, Service
from common.messages import (
    Action,
    Command,
    CommandSource,
    Gesture,
    GestureLabel,
    Hand,
    Header,
    LinkState,
    Name,
    Setpoint,
    Telemetry,
    new_header,
    new_session_id,
)
from services.arbiter.control import ControlMapping, PoseMapper
from services.arbiter.grammar import MAX_SPEED, MIN_SPEED, Grammar, Phase, Rule, RuleAction

log = logging.getLogger("omnirace.arbiter.core")

STAGE = Service.ARBITER
DEFAULT_TAKEOFF_HEIGHT_M = 2.0  # a take-off rule that names no height
_ZERO = Setpoint()
_DISCRETE = {
    RuleAction.ARM: Action.ARM,
    RuleAction.DISARM: Action.DISARM,
    RuleAction.TAKEOFF: Action.TAKEOFF,
    RuleAction.LAND: Action.LAND,
    RuleAction.HOVER: Action.HOVER,
}
_AIRBORNE_PHASES = (Phase.FLYING, Phase.CONTROL)
_DROP_LOG_S = 5.0  # one warning per this many seconds of dropped input
# A note quotes flightlink's words (an outcome, an interruption); one longer than a Command may carry would make
# every Command undecodable, i.e. silence.
_NOTE_MAX = get_args(Name)[1].max_length


@dataclass(frozen=True)
class SafetyRules:
    """Timeouts of the safety rules; flattened into the arbiter's flags."""

    stale_s: float = option(0.15, "hover when no fresh hand or gesture message arrived for this long, seconds")
    max_age_s: float = option(0.5, "a hand/gesture captured longer ago than this is stale on arrival, seconds "
                                   "(0 = do not check; needs synchronised clocks between machines)")
    telemetry_stale_s: float = option(1.0, "telemetry older than this means the vehicle's state is unknown, seconds")
    control_timeout_s: float = option(1.0, "perception stale this long in CONTROL leaves CONTROL (the operator "
                                           "re-enters it), seconds")
    stale_land_s: float = option(5.0, "land when perception stays stale or a perception service stays gone this "
                                      "long while flying, seconds")
    lost_land_s: float = option(10.0, "land when the hand stays out of view this long while flying, seconds")
    action_repeat_s: float = option(1.0, "repeat a discrete action with its id this long unless its outcome "
                                         "arrives first, seconds")
    retry_s: float = option(5.0, "an automatic action flightlink refused (a land while it follows the console) "
                                 "is tried again no sooner than this, seconds")
    takeoff_timeout_s: float = option(20.0, "give up a take-off that is not airborne after this long, seconds")
    landed_settle_s: float = option(3.0, "after touchdown, still armed this long: back to ARMED, seconds")

    def validate(self) -> None:
        if not 0.02 <= self.stale_s <= 2.0:
            raise ConfigError(f"--stale-s {self.stale_s}: must be 0.02..2 seconds")
        if not 0 <= self.max_age_s <= 10:
            raise ConfigError(f"--max-age-s {self.max_age_s}: must be 0..10 seconds")
        if not 0.1 <= self.telemetry_stale_s <= 10:
            raise ConfigError(f"--telemetry-stale-s {self.telemetry_stale_s}: must be 0.1..10 seconds")
        for flag, v in (("--control-timeout-s", self.control_timeout_s), ("--stale-land-s", self.stale_land_s),
                        ("--lost-land-s", self.lost_land_s), ("--action-repeat-s", self.action_repeat_s),
                        ("--retry-s", self.retry_s),
                        ("--takeoff-timeout-s", self.takeoff_timeout_s), ("--landed-settle-s", self.landed_settle_s)):
            if not 0 < v <= 600:
                raise ConfigError(f"{flag} {v}: must be in (0, 600] seconds")


@dataclass
class _Pending:
    action: Action
    command_id: int
    since: float
    why: str
    height: float = 0.0


@dataclass
class _Hold:
    """The gesture being held now and whether it already counted."""

    label: GestureLabel | None = None
    since: float = 0.0
    counted: bool = False
    last: float = -math.inf


class Arbiter:
    """The state machine. Not thread-safe: the shell serialises calls."""

    def __init__(
        self,
        grammar: Grammar,
        mapping: ControlMapping | None = None,
        safety: SafetyRules | None = None,
        *,
        takeoff_height: float = DEFAULT_TAKEOFF_HEIGHT_M,
        speed: int = MIN_SPEED,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        first_command_id: int | None = None,
        session: int | None = None,
    ):
        if not MIN_SPEED <= speed <= MAX_SPEED:
            raise ValueError(f"speed coefficient {speed} outside {MIN_SPEED}..{MAX_SPEED}")
        self.grammar = grammar
        self.mapping = mapping or ControlMapping()
        self.safety = safety or SafetyRules()
        self.takeoff_height = takeoff_height
        self.clock = clock
        self.wall = wall
        self.speed = speed
        self.phase = Phase.DISARMED
        self.mapper = PoseMapper(self.mapping)
        # Ids start from the wall clock in milliseconds: flightlink executes each (source, id) once, so a
        # restarted arbiter must never reuse an id it sent before.
        self._next_id = int(wall() * 1000) if first_command_id is None else first_command_id
        # With header.seq (the shell's, rising per publication) it lets flightlink refuse a replayed Command.
        self.session = new_session_id() if session is None else session
        # The telemetry epoch the operator last consented to; 0 until then, so nothing older is ever flown.
        self.control_epoch = 0
        self._seen_epoch: int | None = None
        self._refused_at: dict[Action, float] = {}  # when flightlink last refused an action of ours
        self.dropped = {"stale": 0, "future": 0}
        self._drop_logged = -math.inf
        self._issued: dict[int, Action] = {}
        self._pending: _Pending | None = None
        self.last_action = ""
        self.last_action_why = ""
        self._note = "waiting for telemetry"
        self._control_note = ""
        self._demand = _ZERO
        self._lineage: Header | None = None
        # inputs
        self._tele: Telemetry | None = None
        self._tele_time = -math.inf
        self._hand: Hand | None = None
        self._hand_time = -math.inf
        self._gesture: Gesture | None = None
        self._gesture_time = -math.inf
        self._hand_lost_since: float | None = None
        self._bad_since: float | None = None
        self._alive: dict[str, bool] = {}
        # grammar
        self._hold = _Hold()
        self._history: list[tuple[GestureLabel, float]] = []
        self._cooldown_until = -math.inf
        # phase timers
        self._takeoff_since = 0.0
        self._ground_since: float | None = None

    # ------------------------------------------------------------------------------------------------------
    # inputs: each returns True when the output changed, so the shell publishes at once instead of at the tick

    def on_hand(self, hand: Hand) -> bool:
        before = self._signature()
        now = self.clock()
        if self._untimely(hand.header, now):
            self._evaluate(now)
            return self._signature() != before
        if now - self._hand_time > self.safety.stale_s:
            self.mapper.restart_filters()  # a gap: the filters' derivative is meaningless
        self._hand, self._hand_time, self._lineage = hand, now, hand.header
        if hand.detected:
            self._hand_lost_since = None
        elif self._hand_lost_since is None:
            self._hand_lost_since = now
        self._evaluate(now)
        return self._signature() != before

    def on_gesture(self, gesture: Gesture) -> bool:
        before = self._signature()
        now = self.clock()
        t = self.grammar.timing
        untimely = self._untimely(gesture.header, now)
        usable = (
            gesture.hand_detected
            and gesture.label is not GestureLabel.NONE
            and gesture.confidence >= t.min_confidence
            and not untimely
        )
        label = gesture.label if usable else None
        hold = self._hold
        # a different label, an unusable frame or a gap in the stream restarts the hold: one frame never counts
        if label != hold.label or now - hold.last > self.safety.stale_s:
            self._hold = hold = _Hold(label=label, since=now)
        hold.last = now
        if not untimely:
            self._gesture, self._gesture_time, self._lineage = gesture, now, gesture.header
        if hold.label is not None and not hold.counted and now - hold.since >= t.hold_s - 1e-9:
            hold.counted = True
            self._token(hold.label, now)
        self._evaluate(now)
        return self._signature() != before

    def on_telemetry(self, tele: Telemetry) -> bool:
        before = self._signature()
        now = self.clock()
        self._tele, self._tele_time = tele, now
        for out in tele.outcomes:
            if out.source is not CommandSource.ARBITER or out.command_id not in self._issued:
                continue
            action = self._issued.pop(out.command_id)
            self._on_outcome(action, out.command_id, out.ok, out.message, now)
        self._evaluate(now)
        return self._signature() != before

    def service_alive(self, service: str, alive: bool) -> bool:
        """A liveliness token appeared (True) or disappeared (False)."""
        before = self._signature()
        now = self.clock()
        previous = self._alive.get(service)
        self._alive[service] = alive
        if previous is not None and previous != alive:
            log.warning("service %s %s", service, "is back" if alive else "is gone")
            if service in PERCEPTION:
                self._note = f"{service} {'back' if alive else 'gone'}"
        self._evaluate(now)
        return self._signature() != before

    # ------------------------------------------------------------------------------------------------------
    # output

    def command(self, seq: int) -> Command:
        now = self.clock()
        self._evaluate(now)
        if self._lineage is not None:
            header = self._lineage.stamped(STAGE, seq, self.wall())
        else:
            header = new_header(STAGE, seq)
        pending = self._pending
        return Command(
            header=header,
            source=CommandSource.ARBITER,
            session=self.session,
            control_epoch=self.control_epoch,
            action=pending.action if pending else Action.NONE,
            command_id=pending.command_id if pending else 0,
            setpoint=self._setpoint(),
            height=pending.height if pending else 0.0,
            speed=self.speed,
            state=self.phase.name,
            note=_clip(self.note),
        )

    @property
    def note(self) -> str:
        if self._pending is not None:
            return f"{self._pending.action.value}: {self._pending.why}"
        if self.phase is Phase.CONTROL:
            return self._control_note
        return self._note

    def status(self) -> dict[str, Any]:
        sp = self._setpoint()
        return {
            "mode": self.phase.name,
            "speed": self.speed,
            "last_action": self.last_action,
            "last_action_why": self.last_action_why,
            "note": self.note,
            "summary": f"{self.phase.name}, speed {self.speed}",
            "pending_action": self._pending.action.value if self._pending else "",
            "setpoint": [round(v, 3) for v in (sp.forward, sp.right, sp.down, sp.yaw_rate)],
            "services": {k: ("alive" if v else "gone") for k, v in sorted(self._alive.items())},
            "neutral_pose": list(self.mapper.neutral) if self.mapper.neutral else None,
            "control_epoch": self.control_epoch,
            "dropped": dict(self.dropped),
            "grammar": self.grammar_progress(),
        }

    def grammar_progress(self) -> dict[str, Any]:
        """Where the operator is in the grammar, for a display: the gestures counted so far of a sequence that is
        half done, what each next gesture would do, the cooldown and the sequence's window left (seconds), the
        gesture held now and how long it has been held, and the rules of this state."""
        now = self.clock()
        t = self.grammar.timing
        control = self.phase is Phase.CONTROL
        # in CONTROL only an exit gesture counts: it leaves CONTROL and starts a sequence of FLYING afresh
        rules = self.grammar.rules_for(Phase.FLYING if control else self.phase)
        history = [] if control else list(self._history)
        if history and now - history[-1][1] > t.window_s:
            history = []  # the next gesture would start again
        labels = tuple(g for g, _ in history)
        started: tuple[GestureLabel, ...] = ()
        for k in range(min(len(labels), self.grammar.longest - 1), 0, -1):
            if any(len(r.sequence) > k and r.sequence[:k] == labels[-k:] for r in rules):
                started = labels[-k:]
                break
        nexts: dict[str, str] = {}
        for g in GestureLabel:
            if g is GestureLabel.NONE or (control and g not in self.grammar.control.exit):
                continue
            rule = _completed(rules, (*labels, g)[-self.grammar.longest:])
            if rule is not None:
                nexts[g.value] = f"leave CONTROL, {self._effect(rule)}" if control else self._effect(rule)
            elif control:
                nexts[g.value] = "leave CONTROL"
        hold, holding = self._hold, None
        label = hold.label
        if (label is not None and (not control or label in self.grammar.control.exit)
                and now - hold.last <= self.safety.stale_s):
            holding = {"label": label.value, "held_s": round(now - hold.since, 3), "hold_s": t.hold_s,
                       "counted": hold.counted}
        return {
            "sequence": [g.value for g in started],
            "next": nexts,
            "cooldown_s": round(max(0.0, self._cooldown_until - now), 3),
            "window_s": round(t.window_s - (now - history[-1][1]), 3) if started else None,
            "holding": holding,
            "rules": [[r.describe(), self._effect(r)] for r in rules],
        }

    def _effect(self, rule: Rule) -> str:
        """What a rule does, in a few words."""
        if rule.action is RuleAction.TAKEOFF:
            return f"takeoff to {rule.height or self.takeoff_height:g} m"
        if rule.action is RuleAction.SPEED:
            return f"speed {rule.value}"
        return rule.action.value

    # ------------------------------------------------------------------------------------------------------
    # internals

    def _signature(self) -> tuple:
        sp = self._setpoint()
        p = self._pending
        return (self.phase, self.speed, p.command_id if p else 0, sp.forward, sp.right, sp.down, sp.yaw_rate)

    def _setpoint(self) -> Setpoint:
        if self.phase is not Phase.CONTROL or not self._airborne():
            return _ZERO
        return self._demand

    def _untimely(self, header: Header, now: float) -> bool:
        """Captured too long ago, or so far in the future that its age is unknowable: counted and dropped."""
        max_age = self.safety.max_age_s
        if max_age <= 0 or header.capture_time <= 0:
            return False
        age = self.wall() - header.capture_time
        if -max_age <= age <= max_age:
            return False
        kind = "stale" if age > 0 else "future"
        self.dropped[kind] += 1
        if now - self._drop_logged >= _DROP_LOG_S:  # once per burst: a skewed clock would log every frame
            self._drop_logged = now
            log.warning("dropped a message captured %.3f s %s (max %g s; clocks out of step?); dropped so far: %s",
                        abs(age), "ago" if age > 0 else "in the future", max_age, self.dropped)
        return True

    def _airborne(self) -> bool:
        return self._tele is not None and self._tele.airborne

    def _telemetry_ok(self, now: float) -> bool:
        return (
            self._tele is not None
            and now - self._tele_time <= self.safety.telemetry_stale_s
            and self._tele.link is LinkState.CONNECTED
        )

    def _link_refusal(self, now: float) -> str:
        """Why the vehicle cannot be commanded now, or ''."""
        if not self._alive.get(Service.FLIGHTLINK, False):
            return "flightlink absent"
        if self._tele is None or now - self._tele_time > self.safety.telemetry_stale_s:
            return "vehicle state unknown: no fresh telemetry"
        if self._tele.link is not LinkState.CONNECTED:
            return f"autopilot link {self._tele.link.value}"
        return ""

    def _lost_services(self) -> list[str]:
        return [s for s in PERCEPTION if self._alive.get(s) is False]

    def _perception_problem(self, now: float) -> str:
        lost = self._lost_services()
        if lost:
            return f"{', '.join(lost)} gone"
        if now - self._hand_time > self.safety.stale_s:
            return "hand stream stale"
        if now - self._gesture_time > self.safety.stale_s:
            return "gesture stream stale"
        return ""

    def _gesture_flies(self, now: float) -> bool:
        g = self._gesture
        return (
            g is not None
            and now - self._gesture_time <= self.safety.stale_s
            and g.hand_detected
            and g.label is self.grammar.control.fly
            and g.confidence >= self.grammar.timing.min_confidence
        )

    def _evaluate(self, now: float) -> None:
        """Apply telemetry, timeouts and the safety rules; then recompute the CONTROL demand."""
        s = self.safety
        self._check_consent(now)
        self._follow_telemetry(now)
        if self._pending is not None and now - self._pending.since > s.action_repeat_s:
            self._pending = None
        problem = self._perception_problem(now)
        if problem:
            if self._bad_since is None:
                self._bad_since = now
        else:
            self._bad_since = None
        if self.phase is Phase.CONTROL:
            if self._lost_services():
                # a restarted service must not resume control by itself: the operator re-enters CONTROL
                self._leave_control(f"left CONTROL: {problem}")
            elif problem and self._bad_since is not None and now - self._bad_since >= s.control_timeout_s:
                self._leave_control(f"left CONTROL: {problem} for {now - self._bad_since:.1f} s")
        if self.phase in _AIRBORNE_PHASES:
            if self._bad_since is not None and now - self._bad_since >= s.stale_land_s:
                self._auto_land(now, f"{problem} for {s.stale_land_s:g} s")
            elif self._hand_lost_since is not None and now - self._hand_lost_since >= s.lost_land_s:
                self._auto_land(now, f"hand lost for {s.lost_land_s:g} s")
        self._update_demand(now, problem)

    def _update_demand(self, now: float, problem: str) -> None:
        if self.phase is not Phase.CONTROL:
            self._demand = _ZERO
            return
        hand = self._hand
        why = ""
        if problem:
            why = problem
        elif not self._telemetry_ok(now):
            why = "vehicle state unknown"
        elif not self._airborne():
            why = "not airborne"
        elif hand is None or not hand.detected:
            why = "hand lost"
        elif hand.pose is None or not hand.pose.valid:
            why = f"pose invalid{': ' + hand.pose.reason if hand.pose is not None and hand.pose.reason else ''}"
        elif not self._gesture_flies(now):
            g = self._gesture
            if g is None or not g.hand_detected:
                why = "hand lost"  # the gesture service saw no hand before the hand message said so
            else:
                low = g.label is self.grammar.control.fly
                why = f"gesture {g.label.value}{' (low confidence)' if low else ''}"
        if why:
            self._demand = _ZERO
            self._control_note = f"hover: {why}"
            return
        assert hand is not None and hand.pose is not None
        # the receiver's clock: a sender's stamp that jumps (a skewed or stepped clock) must not freeze the filter
        self._demand = self.mapper.update(hand.pose, self._hand_time, self.speed)
        self._control_note = "flying" if not self._demand.is_zero() else "flying (neutral)"

    def _follow_telemetry(self, now: float) -> None:
        if not self._telemetry_ok(now):
            return
        tele = self._tele
        assert tele is not None
        if tele.airborne:
            self._ground_since = None
        elif self._ground_since is None:
            self._ground_since = now
        phase = self.phase
        if phase is Phase.LANDING:
            if not tele.armed:
                self._set_phase(Phase.DISARMED, "landed and disarmed")
            elif not tele.airborne and now - (self._ground_since or now) >= self.safety.landed_settle_s:
                self._set_phase(Phase.ARMED, "landed")
        elif tele.airborne:
            if phase not in _AIRBORNE_PHASES:
                self._set_phase(Phase.FLYING, "airborne")
        elif tele.armed:
            if phase is Phase.TAKING_OFF:
                if now - self._takeoff_since > self.safety.takeoff_timeout_s:
                    self._set_phase(Phase.ARMED, f"take-off not airborne after {self.safety.takeoff_timeout_s:g} s")
            elif phase in _AIRBORNE_PHASES and now - (self._ground_since or now) < self.safety.landed_settle_s:
                pass  # one report of "on the ground" while flying (a reconnecting link) must not drop CONTROL
            elif phase is not Phase.ARMED:
                self._set_phase(Phase.ARMED, "on the ground, armed")
        elif phase is not Phase.DISARMED:
            self._set_phase(Phase.DISARMED, "disarmed")

    def _check_consent(self, now: float) -> None:
        """Leave CONTROL or a take-off the moment flightlink's epoch is not the one the operator consented to
        (its restart, a link loss or return, a mode change or disarm by someone else), or it is gone: the
        operator's own sequence, never this core, is what flies again."""
        tele = self._tele
        if tele is not None and tele.control_epoch != self._seen_epoch:
            if self._seen_epoch is not None and self.phase not in (Phase.CONTROL, Phase.TAKING_OFF):
                self._note = f"vehicle interrupted: {tele.interruption or 'control epoch changed'}"
                log.info("flightlink's control epoch changed: %s", tele.interruption or "no reason given")
            self._seen_epoch = tele.control_epoch
        phase = self.phase
        if phase is not Phase.CONTROL and phase is not Phase.TAKING_OFF:
            return
        if tele is not None and tele.control_epoch != self.control_epoch:
            why = tele.interruption or "flightlink's control epoch changed"
        else:
            why = self._link_refusal(now)
            if not why:
                return
        if self._pending is not None and self._pending.action in (Action.ARM, Action.TAKEOFF):
            self._pending = None  # consented to under the old epoch: flightlink would refuse it anyway
        known = tele is not None and now - self._tele_time <= self.safety.telemetry_stale_s
        if known and not tele.armed:
            target = Phase.DISARMED
        elif phase is Phase.CONTROL or self._airborne():
            target = Phase.FLYING  # hover; the hand-lost and stale rules go on and may land
        else:
            target = Phase.ARMED
        self._demand = _ZERO
        self._set_phase(target, f"{'left CONTROL' if phase is Phase.CONTROL else 'take-off interrupted'}: {why}")

    def _adopt_epoch(self, what: str) -> None:
        """The operator's explicit act: from now on the vehicle as telemetry shows it is the one consented to."""
        assert self._tele is not None
        epoch = self._tele.control_epoch
        if epoch != self.control_epoch:
            log.info("%s: control epoch %d adopted", what, epoch)
        self.control_epoch = self._seen_epoch = epoch

    def _set_phase(self, phase: Phase, why: str) -> None:
        if phase is self.phase:
            return
        log.info("%s -> %s: %s", self.phase.name, phase.name, why)
        if self.phase is Phase.CONTROL:
            self._demand = _ZERO
        self.phase = phase
        self._note = why

    def _leave_control(self, why: str) -> None:
        self._demand = _ZERO
        self._set_phase(Phase.FLYING, why)

    def _token(self, label: GestureLabel, now: float) -> None:
        """A gesture was held long enough: extend the sequence and fire a matching rule."""
        if now < self._cooldown_until:
            return
        if self.phase is Phase.CONTROL:
            if label not in self.grammar.control.exit:
                return
            self._leave_control(f"left CONTROL: {label.value}")
            self._history.clear()
        if self._history and now - self._history[-1][1] > self.grammar.timing.window_s:
            self._history.clear()
        self._history.append((label, now))
        del self._history[: -self.grammar.longest]
        rule = _completed(self.grammar.rules_for(self.phase), tuple(g for g, _ in self._history))
        if rule is not None:
            self._history.clear()
            self._cooldown_until = now + self.grammar.timing.cooldown_s
            self._fire(rule, now)

    def _fire(self, rule: Rule, now: float) -> None:
        why = rule.describe()
        action = rule.action
        self.last_action, self.last_action_why = action.value, why
        if action in (RuleAction.ARM, RuleAction.TAKEOFF):
            refusal = self._link_refusal(now) or self._perception_problem(now)
            if refusal:
                self._refuse(action.value, refusal)
                return
        elif action in (RuleAction.DISARM, RuleAction.LAND, RuleAction.HOVER):
            refusal = self._link_refusal(now)
            if refusal and action is RuleAction.DISARM:
                self._refuse(action.value, refusal)
                return
        if action is RuleAction.SPEED:
            assert rule.value is not None
            self.speed = rule.value
            self._note = f"speed {self.speed} ({why})"
            log.info("speed coefficient %d (%s)", self.speed, why)
            return
        if action is RuleAction.CONTROL:
            refusal = self._link_refusal(now) or ("" if self._airborne() else "not airborne")
            if refusal:
                self._refuse("control", refusal)
                return
            self._adopt_epoch("control")
            self.mapper.reset()
            self._demand = _ZERO
            self._set_phase(Phase.CONTROL, f"CONTROL ({why})")
            self._control_note = "CONTROL: show five to fly"
            return
        if action in (RuleAction.ARM, RuleAction.TAKEOFF):
            self._adopt_epoch(action.value)
        height = (rule.height or self.takeoff_height) if action is RuleAction.TAKEOFF else 0.0
        self._issue(_DISCRETE[action], why, now, height)
        if action is RuleAction.TAKEOFF:
            self._takeoff_since = now
            self._set_phase(Phase.TAKING_OFF, f"take-off to {height:g} m ({why})")
        elif action is RuleAction.LAND:
            self._set_phase(Phase.LANDING, f"landing ({why})")

    def _refuse(self, what: str, why: str) -> None:
        self._note = f"{what} refused: {why}"
        self.last_action_why = f"refused: {why}"
        log.warning("%s refused: %s", what, why)

    def _issue(self, action: Action, why: str, now: float, height: float = 0.0) -> None:
        cid = self._next_id
        self._next_id += 1
        self._pending = _Pending(action, cid, now, why, height)
        self._issued[cid] = action
        while len(self._issued) > 32:
            del self._issued[next(iter(self._issued))]
        self.last_action, self.last_action_why = action.value, why
        log.info("%s (id %d): %s", action.value, cid, why)

    def _auto_land(self, now: float, why: str) -> None:
        if now - self._refused_at.get(Action.LAND, -math.inf) < self.safety.retry_s:
            # flightlink refused the last one (it follows the console, say): hover and say why, then try once
            # more per cooldown, so that its answer can never drive a storm of new commands
            return
        self._issue(Action.LAND, why, now)
        self._set_phase(Phase.LANDING, f"landing: {why}")

    def _on_outcome(self, action: Action, command_id: int, ok: bool, message: str, now: float) -> None:
        if self._pending is not None and self._pending.command_id == command_id:
            self._pending = None
        text = f"{action.value} {'ok' if ok else 'refused'}{': ' + message if message else ''}"
        self._note = text
        (log.info if ok else log.warning)("outcome of %s (id %d): %s", action.value, command_id, text)
        if ok:
            return
        self._refused_at[action] = now
        if action is Action.TAKEOFF and self.phase is Phase.TAKING_OFF:
            self._set_phase(Phase.ARMED, text)
        elif action is Action.LAND and self.phase is Phase.LANDING and self._airborne():
            self._set_phase(Phase.FLYING, text)
        self._note = text


def _completed(rules: list[Rule], labels: tuple[GestureLabel, ...]) -> Rule | None:
    """The rule the gestures counted so far (oldest first) complete, the longest first, or None."""
    for rule in sorted(rules, key=lambda r: -len(r.sequence)):
        if labels[-len(rule.sequence):] == rule.sequence:
            return rule
    return None


def _clip(text: str) -> str:
    return text if len(text) <= _NOTE_MAX else text[: _NOTE_MAX - 1] + "…"
