"""The gesture grammar as data: which gesture sequence does what in which state (docs/design.md, Grammar).

A TOML file (the default ships next to this module) is parsed into a `Grammar`; anything wrong in it is a
`ConfigError` that names the file and the entry, so a user's typo never reaches the air.
"""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError
from common.messages import GestureLabel

DEFAULT_GRAMMAR = Path(__file__).with_name("grammar.toml")
MIN_SPEED, MAX_SPEED = 1, 5


class Phase(enum.StrEnum):
    """The arbiter's state; the lower-case value is how a grammar file names it."""

    DISARMED = "disarmed"
    ARMED = "armed"
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    CONTROL = "control"
    LANDING = "landing"


class RuleAction(enum.StrEnum):
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"
    HOVER = "hover"
    SPEED = "speed"
    CONTROL = "control"


@dataclass(frozen=True)
class Timing:
    hold_s: float = 0.4
    min_confidence: float = 0.8
    window_s: float = 2.0
    cooldown_s: float = 1.0


@dataclass(frozen=True)
class ControlGestures:
    fly: GestureLabel = GestureLabel.FIVE
    exit: tuple[GestureLabel, ...] = (GestureLabel.OKAY, GestureLabel.ROCK)


@dataclass(frozen=True)
class Rule:
    states: frozenset[Phase]
    sequence: tuple[GestureLabel, ...]
    action: RuleAction
    value: int | None = None  # speed coefficient
    height: float | None = None  # take-off height; None = the configured default
    entry: str = ""  # where it was written, for messages

    def describe(self) -> str:
        return " → ".join(g.value for g in self.sequence)


@dataclass(frozen=True)
class Grammar:
    rules: tuple[Rule, ...]
    timing: Timing = Timing()
    control: ControlGestures = ControlGestures()
    source: str = "<built-in>"

    def rules_for(self, phase: Phase) -> list[Rule]:
        return [r for r in self.rules if phase in r.states]

    @property
    def longest(self) -> int:
        return max((len(r.sequence) for r in self.rules), default=1)


_TOP_KEYS = {"timing", "control", "rule"}
_RULE_KEYS = {"state", "sequence", "action", "value", "height"}


def load_grammar(path: Path | None = None) -> Grammar:
    """Read and check a grammar file (the shipped default when `path` is None)."""
    path = DEFAULT_GRAMMAR if path is None else path
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"grammar file {path}: cannot read: {e.strerror or e}") from None
    return parse_grammar(text, str(path))


def parse_grammar(text: str, source: str = "<string>") -> Grammar:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"grammar file {source}: not valid TOML: {e}") from None
    unknown = set(doc) - _TOP_KEYS
    if unknown:
        raise ConfigError(f"grammar file {source}: unknown section(s) {sorted(unknown)} (expected {sorted(_TOP_KEYS)})")
    timing = _timing(doc.get("timing", {}), source)
    control = _control(doc.get("control", {}), source)
    raw_rules = doc.get("rule", [])
    if not isinstance(raw_rules, list) or not raw_rules:
        raise ConfigError(f"grammar file {source}: needs at least one [[rule]] entry")
    rules = [_rule(i, r, source) for i, r in enumerate(raw_rules, 1)]
    seen: dict[tuple[Phase, tuple[GestureLabel, ...]], Rule] = {}
    for r in rules:
        for s in r.states:
            other = seen.get((s, r.sequence))
            if other is not None:
                raise ConfigError(f"grammar file {source}: {r.entry} ({s.value}: {r.describe()}) repeats {other.entry}")
            seen[(s, r.sequence)] = r
    return Grammar(rules=tuple(rules), timing=timing, control=control, source=source)


def _timing(raw: Any, source: str) -> Timing:
    where = f"grammar file {source}: [timing]"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table")
    fields = Timing.__dataclass_fields__
    unknown = set(raw) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)} (expected {sorted(fields)})")
    values: dict[str, float] = {}
    for k, v in raw.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise ConfigError(f"{where} {k} = {v!r}: must be a number")
        values[k] = float(v)
    t = Timing(**values)
    if not 0.0 < t.hold_s <= 5.0:
        raise ConfigError(f"{where} hold_s = {t.hold_s}: must be in (0, 5] seconds")
    if not 0.0 <= t.min_confidence <= 1.0:
        raise ConfigError(f"{where} min_confidence = {t.min_confidence}: must be in [0, 1]")
    if not 0.0 < t.window_s <= 30.0:
        raise ConfigError(f"{where} window_s = {t.window_s}: must be in (0, 30] seconds")
    if not 0.0 <= t.cooldown_s <= 30.0:
        raise ConfigError(f"{where} cooldown_s = {t.cooldown_s}: must be in [0, 30] seconds")
    return t


def _label(v: Any, where: str) -> GestureLabel:
    try:
        label = GestureLabel(v)
    except ValueError:
        names = [g.value for g in GestureLabel if g is not GestureLabel.NONE]
        raise ConfigError(f"{where}: unknown gesture {v!r} (expected one of {names})") from None
    if label is GestureLabel.NONE:
        raise ConfigError(f"{where}: 'none' is the absence of a gesture and cannot be part of the grammar")
    return label


def _control(raw: Any, source: str) -> ControlGestures:
    where = f"grammar file {source}: [control]"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table")
    unknown = set(raw) - {"fly", "exit"}
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)} (expected ['exit', 'fly'])")
    default = ControlGestures()
    fly = _label(raw["fly"], f"{where} fly") if "fly" in raw else default.fly
    exits = raw.get("exit", list(default.exit))
    if not isinstance(exits, list):
        raise ConfigError(f"{where} exit must be a list of gestures")
    exit_labels = tuple(_label(g, f"{where} exit") for g in exits)
    if fly in exit_labels:
        raise ConfigError(f"{where}: {fly.value!r} cannot both fly and exit")
    return ControlGestures(fly=fly, exit=exit_labels)


def _rule(index: int, raw: Any, source: str) -> Rule:
    entry = f"rule #{index}"
    where = f"grammar file {source}: {entry}"
    if not isinstance(raw, dict):
        raise ConfigError(f"{where} must be a table")
    unknown = set(raw) - _RULE_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)} (expected {sorted(_RULE_KEYS)})")
    for k in ("state", "sequence", "action"):
        if k not in raw:
            raise ConfigError(f"{where}: missing {k!r}")
    raw_states = raw["state"] if isinstance(raw["state"], list) else [raw["state"]]
    states = set()
    for s in raw_states:
        try:
            states.add(Phase(s))
        except ValueError:
            raise ConfigError(f"{where}: unknown state {s!r} (expected one of {[p.value for p in Phase]})") from None
    if not states:
        raise ConfigError(f"{where}: state must name at least one state")
    seq = raw["sequence"]
    if not isinstance(seq, list) or not seq:
        raise ConfigError(f"{where}: sequence must be a non-empty list of gestures")
    sequence = tuple(_label(g, f"{where} sequence") for g in seq)
    if any(a == b for a, b in zip(sequence, sequence[1:], strict=False)):
        # a held gesture counts once, so the same gesture twice in a row needs a release in between; allowed
        # would be surprising, so it is refused with a reason
        raise ConfigError(f"{where}: sequence repeats {sequence[0].value!r} back to back; put another gesture between")
    try:
        action = RuleAction(raw["action"])
    except ValueError:
        raise ConfigError(
            f"{where}: unknown action {raw['action']!r} (expected one of {[a.value for a in RuleAction]})"
        ) from None
    value = raw.get("value")
    if action is RuleAction.SPEED:
        if isinstance(value, bool) or not isinstance(value, int) or not MIN_SPEED <= value <= MAX_SPEED:
            raise ConfigError(f"{where}: action 'speed' needs value = {MIN_SPEED}..{MAX_SPEED}, got {value!r}")
    elif value is not None:
        raise ConfigError(f"{where}: 'value' only applies to action 'speed'")
    height = raw.get("height")
    if height is not None:
        if action is not RuleAction.TAKEOFF:
            raise ConfigError(f"{where}: 'height' only applies to action 'takeoff'")
        if isinstance(height, bool) or not isinstance(height, int | float) or not 0.5 <= height <= 100:
            raise ConfigError(f"{where}: height = {height!r} must be 0.5..100 metres")
        height = float(height)
    if action in (RuleAction.ARM, RuleAction.DISARM, RuleAction.TAKEOFF) and states & {
        Phase.TAKING_OFF, Phase.FLYING, Phase.CONTROL, Phase.LANDING
    }:
        raise ConfigError(f"{where}: {action.value!r} is only allowed on the ground (states disarmed/armed)")
    if action is RuleAction.CONTROL and states - {Phase.FLYING}:
        raise ConfigError(f"{where}: 'control' can only be entered from state 'flying'")
    return Rule(frozenset(states), sequence, action, value, height, entry)
