"""`omnirace bench gesture`: the numpy classifier's inference time per hand, as the service calls it.

One hand at a time through `Classifier.predict` (features, forward pass, softmax, the verdict), on synthetic hands
from the hand model; the median over repeated runs is the figure (a shared machine's load shows in the spread).
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.config import ConfigError, option
from common.messages import Handedness
from services.gesture.core import DEFAULT_WEIGHTS, Classifier, ModelError, features
from tools.options import parse


def _per_call_us(fn, hands: np.ndarray, sides: list[Handedness], calls: int) -> tuple[float, float]:
    """(wall clock, this thread's CPU time) per call, microseconds."""
    n = len(hands)
    c = time.thread_time()
    t = time.perf_counter()
    for i in range(calls):
        fn(hands[i % n], sides[i % n])
    return (time.perf_counter() - t) / calls * 1e6, (time.thread_time() - c) / calls * 1e6


@dataclass(frozen=True)
class GestureBenchConfig:
    model: Path = option(DEFAULT_WEIGHTS, "gesture weights")
    calls: int = option(5000, "calls per run")
    runs: int = option(15, "runs; the median is reported")

    def validate(self) -> None:
        if self.calls < 1 or self.runs < 1:
            raise ConfigError("--calls and --runs must be at least 1")


def main(argv: list[str] | None = None) -> int:
    _p, ns = parse(GestureBenchConfig, "bench gesture", argv, "Time the numpy gesture classifier on one hand per "
                   "call (the service's case) and print the median microseconds per hand.")
    try:
        clf = Classifier.load(ns.model)
    except ModelError as e:
        sys.stderr.write(f"error: {e}\n")
        return 2
    from services.gesture import handmodel

    data = handmodel.synthesize_dataset(256, np.random.default_rng(0))
    hands = data["px"]
    sides = [Handedness(v) for v in data["handedness"]]
    # the same verdicts as the batch path (features + probabilities), or the figure would be for other arithmetic
    single = np.array([max(clf.predict(h, s).probabilities.values()) for h, s in zip(hands, sides, strict=True)])
    batch = clf.probabilities(features(hands, data["handedness"])).max(axis=1)
    if not np.allclose(single, batch, atol=1e-4):
        sys.stderr.write("error: predict and the batch path disagree\n")
        return 1
    _per_call_us(clf.predict, hands, sides, min(ns.calls, 2000))  # warm-up
    both = [_per_call_us(clf.predict, hands, sides, ns.calls) for _ in range(ns.runs)]
    runs = [w for w, _c in both]
    cpu = [c for _w, c in both]
    batch_us = []
    for _ in range(max(1, ns.runs // 3)):
        t = time.perf_counter()
        clf.probabilities(features(hands, data["handedness"]))
        batch_us.append((time.perf_counter() - t) / len(hands) * 1e6)
    sys.stdout.write(f"model: {ns.model} layers {clf.layer_sizes}\n")
    sys.stdout.write(f"single hand (Classifier.predict), {ns.runs} runs x {ns.calls} calls: min {min(runs):.1f} us, "
                     f"max {max(runs):.1f} us\n")
    # on a machine shared with other work the wall clock includes time spent waiting for a core; the thread's
    # CPU time is what the forward pass itself costs
    sys.stdout.write(f"single hand, CPU time of this thread: median {statistics.median(cpu):.1f} us\n")
    sys.stdout.write(f"batch of {len(hands)} (features + probabilities): {statistics.median(batch_us):.2f} us per hand\n")
    sys.stdout.write(f"median per hand: {statistics.median(runs):.1f} us\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
