"""The arbiter service shell: bus in, `Arbiter` core, `Command` out at a steady rate."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.keys import PERCEPTION, Service, Stream
from common.messages import CommandSource
from common.service import ServiceContext, run_service
from services.arbiter.control import ControlMapping
from services.arbiter.core import DEFAULT_TAKEOFF_HEIGHT_M, Arbiter, SafetyRules
from services.arbiter.grammar import MAX_SPEED, MIN_SPEED, load_grammar

NAME = Service.ARBITER
BURST = 10  # Commands sent back to back on changes before the rate cap holds one back


@dataclass(frozen=True)
class ArbiterConfig:
    bus: BusConfig = option(factory=BusConfig)
    rate_hz: float = option(20.0, "minimum Command rate, Hz: one goes out at least this often, besides one at "
                                    "once whenever the output changes (flightlink treats silence as failure: >= 20)")
    max_rate_hz: float = option(150.0, "most Commands a second sent at once on a change, on average (bursts of "
                                       f"{BURST}), whatever the inputs do; above it a change waits for its turn")
    grammar: Path | None = option(None, "gesture grammar TOML file (default: the one shipped with the arbiter)")
    takeoff_height: float = option(DEFAULT_TAKEOFF_HEIGHT_M, "take-off height when the grammar rule names none, metres")
    speed: int = option(MIN_SPEED, "speed coefficient at start, 1..5 (the grammar's rock -> one..five changes it)")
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
    lock = threading.RLock()  # the core's state; the steady publisher takes it for every Command it makes
    ctx.log.info("grammar %s: %d rules", grammar.source, len(grammar.rules))

    # The period counts every Command, whatever sent it: while hands change the demand 30 times a second the
    # steady tick has nothing to add, and repeating one would only write a duplicate set-point. A fresh header
    # (next seq, new stamps) for every publication: flightlink refuses a repeated seq.
    out = ctx.steady(Stream.COMMAND, CommandSource.ARBITER, period_s=1.0 / cfg.rate_hz, max_hz=cfg.max_rate_hz,
                     burst=BURST, make_message=lambda: core.command(ctx.next_seq()), lock=lock, name="command")

    def feed(fn: Any) -> Any:
        def handler(msg: Any) -> None:
            with lock:
                if fn(msg):
                    out.changed()  # the output changed: at once rather than at the next tick, within the cap

        return handler

    ctx.subscribe(Stream.HAND, feed(core.on_hand))
    ctx.subscribe(Stream.GESTURE, feed(core.on_gesture))
    ctx.subscribe(Stream.TELEMETRY, feed(core.on_telemetry))

    def on_alive(service: str, alive: bool) -> None:
        with lock:
            if core.service_alive(service, alive):
                out.changed()

    ctx.watch_alive([*PERCEPTION, Service.FLIGHTLINK], on_alive)

    def details() -> dict[str, Any]:
        with lock:
            return {**core.status(), "held_back": out.held_back}

    ctx.status_details(details)


def main(argv: list[str] | None = None) -> int:
    cfg = load(ArbiterConfig, argv, "omnirace arbiter",
               "Turn gestures and hand poses into drone commands: the gesture grammar, CONTROL flying and the "
               "safety rules. Publishes Command at a steady rate.")
    return run_service(NAME, cfg, cfg.bus, setup)
