"""`omnirace bench gesture`: the numpy classifier's inference time per hand, as the service calls it.

One hand at a time through `Classifier.predict` (features, forward pass, softmax, the verdict), on synthetic hands
from the hand model; the median over repeated runs is the figure (a shared machine's load shows in the spread).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from common.messages import Handedness
from services.gesture.core import DEFAULT_WEIGHTS, Classifier, ModelError, features


def _per_call_us(fn, hands: np.ndarray, sides: list[Handedness], calls: int) -> tuple[float, float]:
    """(wall clock, this thread's CPU time) per call, microseconds."""
    n = len(hands)
    c = time.thread_time()
    t = time.perf_counter()
    for i in range(calls):
        fn(hands[i % n], sides[i % n])
    return (time.perf_counter() - t) / calls * 1e6, (time.thread_time() - c) / calls * 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="omnirace bench gesture",
                                description="Time the numpy gesture classifier on one hand per call (the service's "
                                            "case) and print the median microseconds per hand.")
    p.add_argument("--model", type=Path, default=DEFAULT_WEIGHTS, help=f"gesture weights [default {DEFAULT_WEIGHTS}]")
    p.add_argument("--calls", type=int, default=5000, help="calls per run [default 5000]")
    p.add_argument("--runs", type=int, default=15, help="runs; the median is reported [default 15]")
    ns = p.parse_args(argv)
    if ns.calls < 1 or ns.runs < 1:
        p.error("--calls and --runs must be at least 1")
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
