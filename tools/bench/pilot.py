"""`omnirace bench pilot`: what one frame of the virtual pilot costs (it must stay far below the 33 ms of 30 fps).

Prints the median and 99th percentile of `Pilot.step` while racing (steering, the inverted mapping, the hand
model, projection and handpose's palm pose) and of the practice against the gesture classifier at start.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import ConfigError, option
from common.messages import LinkState, Telemetry, encode, new_header
from common.stats import summary
from common.track import load_track
from services.pilot.core import HandSynth, Pilot, Step
from services.pilot.main import practise
from tools.options import parse


@dataclass(frozen=True)
class PilotBenchConfig:
    frames: int = option(3000, "frames to time")
    gesture_model: Path | None = option(None, "gesture weights for the practice timing (none = the gesture "
                                              "service's default)")

    def validate(self) -> None:
        if self.frames < 1:
            raise ConfigError(f"--frames {self.frames} must be at least 1")


def main(argv: list[str] | None = None) -> int:
    _p, ns = parse(PilotBenchConfig, "bench pilot", argv, __doc__)
    synth = HandSynth()
    pilot = Pilot(load_track("paper"), synth)
    pilot.step_name = Step.RACING
    pilot.arbiter_state, pilot.arbiter_speed = "CONTROL", 3
    rng = np.random.default_rng(0)
    step_s, encode_s = [], []
    for i in range(ns.frames):
        pos = [float(v) for v in rng.uniform(-5, 25, 3) * [1, 1, 0] + [0, 0, -2]]
        pilot.on_telemetry(Telemetry(header=new_header("bench", i, float(i)), link=LinkState.CONNECTED,
                                     has_position=True, airborne=True, armed=True, position_ned=pos,
                                     attitude=[0.0, 0.0, float(rng.uniform(-3, 3))]), float(i))
        t0 = time.perf_counter()
        hand = pilot.step(float(i), i)
        t1 = time.perf_counter()
        encode(hand)
        t2 = time.perf_counter()
        step_s.append(t1 - t0)
        encode_s.append(t2 - t1)
    st, en = summary(step_s, 1e3), summary(encode_s, 1e3)
    sys.stdout.write(f"pilot step while racing: median {st['median']:.3f} ms, p99 {st['p99']:.3f} ms "
                     f"({ns.frames} frames)\n")
    sys.stdout.write(f"Hand encode: median {en['median']:.3f} ms, p99 {en['p99']:.3f} ms\n")
    t0 = time.perf_counter()
    conf = practise(HandSynth(), ns.gesture_model, pilot.mapping, logging.getLogger("omnirace.pilot.bench"))
    if conf:
        sys.stdout.write(f"practice against the gesture model: {time.perf_counter() - t0:.2f} s "
                         f"(lowest confidence {min(conf.values()):.2f})\n")
    else:
        sys.stdout.write("practice not measured: no gesture model\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
