"""A minimal service on the shared runtime, for the runtime's own contract tests.

It subscribes to `hand` and answers each valid Hand with a Gesture whose seq is the hand's, so a test can
see that the service still processes valid input after garbage. It takes the gesture slot of the mesh.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from common.bus import BusConfig
from common.config import load, option
from common.keys import Stream
from common.messages import Gesture, GestureLabel, Hand
from common.service import ServiceContext, run_service


@dataclass(frozen=True)
class EchoConfig:
    bus: BusConfig = option(factory=BusConfig)
    label: GestureLabel = option(GestureLabel.FIVE, "the label every answer carries")


def setup(ctx: ServiceContext) -> None:
    pub = ctx.publisher(Stream.GESTURE)

    def on_hand(hand: Hand) -> None:
        pub.put(Gesture(header=hand.header.stamped("echo", hand.header.seq), label=ctx.cfg.label, confidence=1.0))

    ctx.subscribe(Stream.HAND, on_hand)
    ctx.status_details(lambda: {"label": ctx.cfg.label.value})


def main(argv: list[str] | None = None) -> int:
    cfg = load(EchoConfig, argv, "echo", "test service")
    return run_service("echo", cfg, cfg.bus, setup, node="gesture")


if __name__ == "__main__":
    sys.exit(main())
