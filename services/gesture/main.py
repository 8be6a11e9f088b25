"""The gesture service: the latest `hand` in, its `gesture` out (latest-only both ways).

`omnirace gesture synth|train|eval|record|classify ...` dispatches to the tools instead of running the service.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.keys import Service, Stream
from common.messages import Hand
from common.service import ServiceContext, StartupError, run_service
from services.gesture.core import DEFAULT_THRESHOLD, DEFAULT_WEIGHTS, Classifier, GestureCore, ModelError


@dataclass(frozen=True)
class GestureConfig:
    bus: BusConfig = option(factory=BusConfig)
    gesture_model: Path = option(DEFAULT_WEIGHTS, "gesture classifier weights (.npz)")
    gesture_threshold: float = option(DEFAULT_THRESHOLD, "confidence below which the verdict is none")

    def validate(self) -> None:
        if not 0.0 <= self.gesture_threshold <= 1.0:
            raise ConfigError(f"--gesture-threshold {self.gesture_threshold}: must be between 0 and 1")


def setup(ctx: ServiceContext) -> None:
    cfg: GestureConfig = ctx.cfg
    try:
        clf = Classifier.load(cfg.gesture_model)
    except ModelError as e:
        raise StartupError(str(e)) from None
    core = GestureCore(clf, cfg.gesture_threshold)
    pub = ctx.publisher(Stream.GESTURE)
    lock = threading.Lock()
    stats: dict[str, Any] = {"last_label": "", "infer_us": 0.0}

    def on_hand(hand: Hand) -> None:
        with lock:
            g = core.on_hand(hand)
            stats["last_label"] = g.label.value
            stats["infer_us"] = round(core.last_infer_s * 1e6, 1)
        pub.put(g)

    ctx.subscribe(Stream.HAND, on_hand)
    ctx.status_details(lambda: {"model": str(cfg.gesture_model), "layers": clf.layer_sizes,
                                "threshold": cfg.gesture_threshold, **stats})
    ctx.log.info("model %s, layers %s, threshold %.2f", cfg.gesture_model, clf.layer_sizes, cfg.gesture_threshold)


def main(argv: list[str] | None = None) -> int:
    cfg = load(GestureConfig, argv, "omnirace gesture",
               "The gesture service: Hand -> Gesture (one of eight labels or none, with probabilities).\n"
               "Tools: omnirace gesture synth|train|eval|record|classify --help")
    return run_service(Service.GESTURE, cfg, cfg.bus, setup)
