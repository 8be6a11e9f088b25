"""Who flightlink follows: one command source at a time, only fresh, new Commands of its newest session, and
a non-zero set-point, an arm or a take-off only under the current control epoch. The silence rules (hover,
then land) run on the same clock. Pure: plain values on the caller's clocks."""

from __future__ import annotations

import enum
import secrets
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from common.mavlink import CopterMode
from common.messages import Action, Command, CommandSource, Setpoint
from services.flightlink.setpoints import Limits, clamp_setpoint

# a console source wins over these
SOURCE_PRIORITY = {CommandSource.CONSOLE: 3, CommandSource.RC: 2, CommandSource.ARBITER: 1,
                   CommandSource.GROUND_STATION: 0}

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


def new_epoch() -> int:
    return secrets.randbits(62) | 1


def needs_consent(cmd: Command) -> bool:
    return cmd.action in CONSENT_ACTIONS and not (cmd.action is Action.SET_MODE and cmd.mode.strip().upper() == CopterMode.LAND)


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
    until the operator consents again. Its timings come from flightlink's configuration, the one place they
    are written.
    """

    def __init__(self, *, hover_after_s: float, land_after_s: float, console_hold_s: float, limits: Limits,
                 max_age_s: float, future_skew_s: float, start: float = 0.0, epoch: Callable[[], int] = new_epoch):
        self.hover_after_s = hover_after_s
        self.land_after_s = land_after_s
        self.console_hold_s = console_hold_s
        self.limits = limits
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

