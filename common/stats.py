"""The project's one way to summarise measured figures (latencies, intervals): one percentile formula, one
summary dict, used by the services' status and by every benchmark."""

from __future__ import annotations

import math
import statistics
import time
from collections import deque
from collections.abc import Iterable


def percentile(values: Iterable[float], q: float) -> float:
    """The nearest-rank `q` quantile (0 < q <= 1): the smallest value with at least q of the sample at or below
    it, so p99 of 100 values is the 99th smallest, and of 10 values the largest. NaN for an empty sample."""
    v = sorted(values)
    if not v:
        return math.nan
    if not 0.0 < q <= 1.0:
        raise ValueError(f"quantile {q} must be in (0, 1]")
    return v[max(0, math.ceil(q * len(v)) - 1)]


def summary(values: Iterable[float], scale: float = 1.0, digits: int = 3) -> dict[str, float]:
    """n, median, p99, max, mean and std of a sample, each multiplied by `scale` (1000: seconds -> ms)."""
    v = sorted(values)
    if not v:
        return {"n": 0}
    return {"n": len(v), "median": round(statistics.median(v) * scale, digits),
            "p99": round(percentile(v, 0.99) * scale, digits), "max": round(v[-1] * scale, digits),
            "mean": round(statistics.fmean(v) * scale, digits),
            "std": round((statistics.pstdev(v) if len(v) > 1 else 0.0) * scale, digits)}


class Window:
    """A bounded, time-stamped sample of a quantity (latency, interval), summarised over the last `window_s`."""

    def __init__(self, size: int = 4000, window_s: float = 10.0):
        self.samples: deque[tuple[float, float]] = deque(maxlen=size)
        self.window_s = window_s

    def add(self, v: float, now: float | None = None) -> None:
        self.samples.append((time.monotonic() if now is None else now, v))

    def recent(self, now: float | None = None) -> list[float]:
        now = time.monotonic() if now is None else now
        return [v for t, v in self.samples if now - t <= self.window_s]

    def summary(self, scale: float = 1000.0, now: float | None = None) -> dict[str, float]:
        """Over the last `window_s` seconds; times in ms by default."""
        s = summary(self.recent(now), scale)
        if s["n"]:
            s["window_s"] = self.window_s
        return s


class RateMeter:
    """Intervals between events (a set-point stream): rate and jitter over the last window."""

    def __init__(self, window_s: float = 10.0) -> None:
        self.intervals = Window(window_s=window_s)
        self._last: float | None = None

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self._last is not None:
            self.intervals.add(now - self._last, now)
        self._last = now

    def summary(self, now: float | None = None) -> dict[str, float]:
        s = self.intervals.summary(now=now)
        if s["n"] and s["mean"] > 0:  # events that share a clock reading have no rate of their own
            s["rate_hz"] = round(1000.0 / s["mean"], 2)
        return s
