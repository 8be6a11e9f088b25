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
from common.service import ServiceContext, run_service
from services.arbiter.control import ControlMapping
from services.arbiter.core import FLIGHTLINK, PERCEPTION_SERVICES, Arbiter, SafetyRules
from services.arbiter.grammar import MAX_SPEED, MIN_SPEED, load_grammar

NAME = "arbiter"


@dataclass(frozen=True)
class ArbiterConfig:
    bus: BusConfig = option(factory=BusConfig)
    rate_hz: float = option(20.0, "minimum Command rate, Hz: one goes out at least this often, besides one at "
                                    "once whenever the output changes (flightlink treats silence as failure: >= 20)")
    grammar: Path | None = option(None, "gesture grammar TOML file (default: the one shipped with the arbiter)")
    takeoff_height: float = option(2.0, "take-off height when the grammar rule names none, metres")
    speed: int = option(1, "speed coefficient at start, 1..5 (the grammar's rock -> one..five changes it)")
    control: ControlMapping = option(factory=ControlMapping)
    safety: SafetyRules = option(factory=SafetyRules)

    def validate(self) -> None:
        if not 20.0 <= self.rate_hz <= 200.0:
            raise ConfigError(f"--rate-hz {self.rate_hz}: must be 20..200 (silence on the command key means failure)")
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
    pub = ctx.publisher(Stream.COMMAND)
    ctx.log.info("grammar %s: %d rules", grammar.source, len(grammar.rules))

    period = 1.0 / cfg.rate_hz
    last_published = [-math.inf]  # monotonic

    def publish_locked() -> None:
        pub.put(core.command(ctx.next_seq()))
        last_published[0] = time.monotonic()

    def feed(fn: Any) -> Any:
        def handler(msg: Any) -> None:
            with lock:
                if fn(msg):
                    publish_locked()  # the output changed: do not wait for the next tick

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
                publish_locked()

    alive_sub = ctx.bus.session.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True)
    ctx.on_stop(alive_sub.undeclare)

    def steady() -> None:
        # The steady rate counts every Command, whatever sent it: while hands change the demand 30 times a
        # second the tick has nothing to add, and repeating one would only write a duplicate set-point. So it
        # fires a full period after the latest Command; the gap between two never exceeds the period.
        while True:
            with lock:
                now = time.monotonic()
                if now >= last_published[0] + period:
                    try:
                        publish_locked()
                    except Exception as e:  # a steady stream matters more than one failed put
                        ctx.counters.error(ctx.log, "command", e)
                        last_published[0] = now
                due = last_published[0] + period
            if ctx.stop.wait(max(0.0, due - time.monotonic())):
                return

    ctx.thread(steady, "command")

    def details() -> dict[str, Any]:
        with lock:
            return core.status()

    ctx.status_details(details)


def main(argv: list[str] | None = None) -> int:
    cfg = load(ArbiterConfig, argv, "omnirace arbiter",
               "Turn gestures and hand poses into drone commands: the gesture grammar, CONTROL flying and the "
               "safety rules. Publishes Command at a steady rate.")
    return run_service(NAME, cfg, cfg.bus, setup)
