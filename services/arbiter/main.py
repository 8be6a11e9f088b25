"""The arbiter service shell: bus in, `Arbiter` core, `Command` out at a steady rate."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.keys import Stream
from common.messages import CommandSource
from common.service import ServiceContext, run_service
from services.arbiter.control import ControlMapping
from services.arbiter.core import FLIGHTLINK, PERCEPTION_SERVICES, Arbiter, Pacer, SafetyRules
from services.arbiter.grammar import MAX_SPEED, MIN_SPEED, load_grammar

NAME = "arbiter"


@dataclass(frozen=True)
class ArbiterConfig:
    bus: BusConfig = option(factory=BusConfig)
    rate_hz: float = option(20.0, "minimum Command rate, Hz: one goes out at least this often, besides one at "
                                    "once whenever the output changes (flightlink treats silence as failure: >= 20)")
    max_rate_hz: float = option(150.0, "most Commands a second sent at once on a change, on average (bursts of "
                                       "10), whatever the inputs do; above it a change waits for its turn")
    grammar: Path | None = option(None, "gesture grammar TOML file (default: the one shipped with the arbiter)")
    takeoff_height: float = option(2.0, "take-off height when the grammar rule names none, metres")
    speed: int = option(1, "speed coefficient at start, 1..5 (the grammar's rock -> one..five changes it)")
    control: ControlMapping = option(factory=ControlMapping)
    safety: SafetyRules = option(factory=SafetyRules)

    def validate(self) -> None:
        if not 20.0 <= self.rate_hz <= 200.0:
            raise ConfigError(f"--rate-hz {self.rate_hz}: must be 20..200 (silence on the command key means failure)")
        if not 30.0 <= self.max_rate_hz <= 1000.0:
            raise ConfigError(f"--max-rate-hz {self.max_rate_hz}: must be 30..1000 (a 30 fps hand changes the "
                              "demand 30 times a second)")
        if not 0.5 <= self.takeoff_height <= 100:
            raise ConfigError(f"--takeoff-height {self.takeoff_height}: must be 0.5..100 metres")
        if not MIN_SPEED <= self.speed <= MAX_SPEED:
            raise ConfigError(f"--speed {self.speed}: must be {MIN_SPEED}..{MAX_SPEED}")
        load_grammar(self.grammar)  # a malformed grammar is a config error at start, naming file and entry


def setup(ctx: ServiceContext) -> None:
    cfg: ArbiterConfig = ctx.cfg
    grammar = load_grammar(cfg.grammar)
    core = Arbiter(grammar, cfg.control, cfg.safety, takeoff_height=cfg.takeoff_height, speed=cfg.speed)
    lock = threading.Lock()
    pub = ctx.bus.publisher(Stream.COMMAND, CommandSource.ARBITER)
    ctx.log.info("grammar %s: %d rules", grammar.source, len(grammar.rules))

    period = 1.0 / cfg.rate_hz
    last_published = [-math.inf]  # monotonic
    pacer = Pacer(cfg.max_rate_hz)
    held = [False]  # a change the pacer held back, due at its next token
    held_back = [0]
    wake = threading.Event()
    ctx.on_stop(wake.set)

    def publish_locked() -> None:
        # a fresh header (next seq, new stamps) for every publication: flightlink refuses a repeated seq
        pub.put(core.command(ctx.next_seq()))
        last_published[0] = time.monotonic()
        held[0] = False

    def changed_locked() -> None:
        """The output changed: publish at once rather than at the next tick, within the pacer's bound."""
        if pacer.take(time.monotonic()):
            publish_locked()
        elif not held[0]:
            held[0] = True
            held_back[0] += 1
            wake.set()

    def feed(fn: Any) -> Any:
        def handler(msg: Any) -> None:
            with lock:
                if fn(msg):
                    changed_locked()

        return handler

    ctx.subscribe(Stream.HAND, feed(core.on_hand))
    ctx.subscribe(Stream.GESTURE, feed(core.on_gesture))
    ctx.subscribe(Stream.TELEMETRY, feed(core.on_telemetry))

    watched = {*PERCEPTION_SERVICES, FLIGHTLINK}
    keys = ctx.bus.keys

    def on_alive(sample: zenoh.Sample) -> None:
        kind, service = keys.parse(str(sample.key_expr))
        if kind != "alive" or service not in watched:
            return
        with lock:
            if core.service_alive(service, sample.kind == zenoh.SampleKind.PUT):
                changed_locked()

    alive_sub = ctx.bus.session.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True)
    ctx.on_stop(alive_sub.undeclare)

    def steady() -> None:
        # The steady rate counts every Command, whatever sent it: while hands change the demand 30 times a
        # second the tick has nothing to add, and repeating one would only write a duplicate set-point. So it
        # fires a full period after the latest Command; the gap between two never exceeds the period. A change
        # the pacer held back goes out here as soon as it has a token.
        while not ctx.stop.is_set():
            with lock:
                now = time.monotonic()
                if now >= last_published[0] + period or (held[0] and pacer.take(now)):
                    try:
                        publish_locked()
                    except Exception as e:  # a steady stream matters more than one failed put
                        ctx.counters.error(ctx.log, "command", e)
                        last_published[0] = now
                        held[0] = False
                due = last_published[0] + period
                if held[0]:
                    due = min(due, pacer.next_at(now))
            wake.wait(max(0.0, due - time.monotonic()))
            wake.clear()

    ctx.thread(steady, "command")

    def details() -> dict[str, Any]:
        with lock:
            return {**core.status(), "held_back": held_back[0]}

    ctx.status_details(details)


def main(argv: list[str] | None = None) -> int:
    cfg = load(ArbiterConfig, argv, "omnirace arbiter",
               "Turn gestures and hand poses into drone commands: the gesture grammar, CONTROL flying and the "
               "safety rules. Publishes Command at a steady rate.")
    return run_service(NAME, cfg, cfg.bus, setup)
