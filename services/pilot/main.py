"""`omnirace pilot`: the virtual operator. Publishes `Hand` at the camera's rate; watches Telemetry and Command.

Everything after `hand` (gesture, arbiter, flightlink, the simulated ArduCopter or a real SITL) runs unchanged.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.keys import Service, Stream
from common.messages import Command, Gesture, GestureLabel, Handedness, Telemetry
from common.service import ServiceContext, StartupError, run_service
from common.track import TrackError, builtin_tracks, load_track
from services.arbiter.control import ControlMapping
from services.pilot.core import REST, SPEED_LABELS, HandSynth, Pilot, PilotParams, SteerParams, Step

NAME = Service.PILOT


@dataclass(frozen=True)
class PilotConfig:
    bus: BusConfig = option(factory=BusConfig)
    track: str = option("short", f"race track: a shipped one ({', '.join(builtin_tracks())}) or a track TOML file")
    hand_hz: float = option(30.0, "Hand messages per second (the camera's frame rate)")
    speed: int = option(PilotParams.speed, "speed coefficient the pilot asks for (rock -> one..five) before racing")
    cruise: float = option(SteerParams.cruise, "speed the pilot aims to fly along the track, m/s")
    gesture_model: Path | None = option(None, "gesture classifier weights to practise the gestures against before "
                                              "flying (default: the gesture service's model, if present)")
    control: ControlMapping = option(factory=ControlMapping)  # the arbiter's CONTROL mapping: pass the same flags

    def validate(self) -> None:
        if not 10.0 <= self.hand_hz <= 120.0:
            raise ConfigError(f"--hand-hz {self.hand_hz}: must be 10..120 (the arbiter hovers after 150 ms)")
        if self.speed not in SPEED_LABELS:
            raise ConfigError(f"--speed {self.speed}: must be 1..5")
        if not 0.2 <= self.cruise <= 10.0:
            raise ConfigError(f"--cruise {self.cruise}: must be 0.2..10 m/s")
        if self.cruise > self.control.horizontal_ms * self.speed:
            raise ConfigError(f"--cruise {self.cruise} m/s is more than the arbiter gives at speed {self.speed} "
                              f"({self.control.horizontal_ms * self.speed:g} m/s): raise --speed")
        try:
            load_track(self.track)
        except TrackError as e:
            raise ConfigError(f"--track: {e}") from None
        if self.gesture_model is not None and not self.gesture_model.is_file():
            raise ConfigError(f"--gesture-model {self.gesture_model}: no such file")


def practise(synth: HandSynth, model: Path | None, mapping: ControlMapping, log: Any) -> dict[str, float]:
    """Choose how to show each gesture from what the classifier recognises best (skipped without a model)."""
    from services.gesture.core import DEFAULT_WEIGHTS, Classifier, ModelError

    path = model or DEFAULT_WEIGHTS
    try:
        clf = Classifier.load(path)
    except ModelError as e:
        if model is not None:
            raise StartupError(str(e)) from None
        log.warning("no gesture model to practise with (%s): showing the gestures as drawn", e)
        return {}
    index = {lab: i for i, lab in enumerate(clf.labels)}

    def score(px: Any, hand: Handedness, label: GestureLabel) -> float:
        return float(clf.predict(px, hand).probabilities.get(label, 0.0)) if label in index else 0.0

    shapes = [GestureLabel.OKAY, GestureLabel.THUMBS_UP, GestureLabel.ONE, GestureLabel.TWO, GestureLabel.ROCK,
              GestureLabel.FIVE, REST, *{SPEED_LABELS[s] for s in range(1, 6)}]
    conf = synth.calibrate(score, list(dict.fromkeys(shapes)), mapping=mapping)
    log.info("practised with %s: %s", path, ", ".join(f"{k}={v:.2f}" for k, v in conf.items()))
    return {str(k): round(v, 3) for k, v in conf.items()}


def setup(ctx: ServiceContext) -> None:
    cfg: PilotConfig = ctx.cfg
    track = load_track(cfg.track)
    synth = HandSynth()
    practised = practise(synth, cfg.gesture_model, cfg.control, ctx.log)
    params = PilotParams(speed=cfg.speed, steer=SteerParams(cruise=cfg.cruise))
    pilot = Pilot(track, synth, params, cfg.control)
    lock = threading.Lock()
    pub = ctx.publisher(Stream.HAND)
    ctx.log.info("track %s: %d gates (%s)", track.name, len(track.gates), track.source)

    def on_telemetry(tele: Telemetry) -> None:
        with lock:
            pilot.on_telemetry(tele, time.time())

    def on_command(cmd: Command) -> None:
        with lock:
            pilot.on_command(cmd)

    def on_gesture(gesture: Gesture) -> None:
        with lock:
            pilot.on_gesture(gesture, time.time())

    ctx.subscribe(Stream.TELEMETRY, on_telemetry)
    ctx.subscribe(Stream.GESTURE, on_gesture)
    ctx.subscribe(Stream.COMMAND, on_command)

    def tick() -> None:
        with lock:
            hand = pilot.step(time.time(), ctx.next_seq())
            pilot.events.clear()  # already logged by the core
        pub.put(hand)

    ctx.every(1.0 / cfg.hand_hz, tick, "hand")

    def details() -> dict[str, Any]:
        with lock:
            d = pilot.demand
            return {"step": pilot.step_name.value, "track": track.name, "gates_passed": pilot.gates.next,
                    "gates_total": len(track.gates), "arbiter": pilot.arbiter_state,
                    "demand": [round(v, 3) for v in (d.forward, d.right, d.down, d.yaw_rate)],
                    "failure": pilot.failure, "practised": practised,
                    "done": pilot.step_name in (Step.DONE, Step.FAILED)}

    ctx.status_details(details)


def main(argv: list[str] | None = None) -> int:
    cfg = load(PilotConfig, argv, "omnirace pilot",
               "The virtual pilot: a simulated operator's hand in front of the camera. Publishes Hand messages "
               "(landmarks, palm pose) that arm, take off, enter CONTROL, race the track's gates and land, "
               "watching Telemetry like a person watching the drone.")
    return run_service(NAME, cfg, cfg.bus, setup)
