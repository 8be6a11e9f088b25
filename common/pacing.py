"""When a stream that must never fall silent goes out: at least once a period, at once when its content
changes, and never faster than a rate cap on average. Pure, on the caller's clock (monotonic seconds)."""

from __future__ import annotations

import math


class Steady:
    """The schedule of one such stream: the Command stream of the arbiter, the set-points of flightlink.

    `period_s`: the longest gap between two sends. `max_hz` and `burst`: a token bucket on sends, so that
    inputs that flap cannot flood the link; a change it holds back is `pending` and goes out at `due()`.
    """

    def __init__(self, period_s: float, max_hz: float, burst: int = 1):
        if not (period_s > 0 and max_hz > 0 and burst >= 1):
            raise ValueError(f"steady schedule needs a positive period, rate and burst, got {period_s}, {max_hz}, {burst}")
        self.period_s = period_s
        self.max_hz = max_hz
        self.burst = burst
        self.last_sent = -math.inf
        self.pending = False  # a change waits for a token
        self.held_back = 0  # changes that had to wait, in all
        self._tokens = float(burst)
        self._t: float | None = None

    def _refill(self, now: float) -> None:
        if self._t is not None:
            self._tokens = min(float(self.burst), self._tokens + max(0.0, now - self._t) * self.max_hz)
        self._t = now

    def _take(self, now: float) -> bool:
        self._refill(now)
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    def change(self, now: float) -> bool:
        """The content changed: True = send it now (counted as a send); False = it is held until `due()`."""
        if self._take(now):
            self.sent(now)
            return True
        if not self.pending:
            self.held_back += 1
        self.pending = True
        return False

    def poll(self, now: float, period_s: float | None = None) -> bool:
        """True = send now (a held change got its token, or the period ran out; counted as a send).
        `period_s` overrides the period for this check (flightlink allows some slack while Commands stream)."""
        period = self.period_s if period_s is None else period_s
        if now >= self.last_sent + period or (self.pending and self._take(now)):
            self.sent(now)  # a send the period asks for takes no token: its own rate bounds it
            return True
        return False

    def sent(self, now: float) -> None:
        self.last_sent = now
        self.pending = False

    def due(self, now: float, period_s: float | None = None) -> float:
        """The next instant `poll` may say True: the end of the period, or sooner for a held change's token."""
        due = self.last_sent + (self.period_s if period_s is None else period_s)
        if self.pending:
            self._refill(now)
            due = min(due, now + max(0.0, (1.0 - self._tokens) / self.max_hz))
        return due
