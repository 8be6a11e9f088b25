"""CONTROL: the hand's pose, relative to the neutral pose, becomes a body-frame velocity demand.

Pure (no bus): `PoseMapper` keeps the neutral pose and the filters, `shape` is the stick curve.

Why the One Euro filter (Casiez et al., CHI 2012): it is a first-order low-pass whose cut-off rises with the
speed of the signal. A still hand gets a low cut-off (the landmark jitter that would make the drone twitch is
removed), a moving hand a high one (little lag when the operator means it). A fixed low-pass or a moving
average must trade one against the other; a Kalman filter needs a motion model of a human hand and costs
more per frame for no gain here. It needs only the previous value and derivative, so it adds no latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.config import ConfigError, option
from common.geometry import wrap_angle
from common.messages import PalmPose, Setpoint

AXES = ("roll", "pitch", "yaw", "depth")


@dataclass(frozen=True)
class ControlMapping:
    """How a hand pose becomes a demand; flattened into the arbiter's flags."""

    dead_zone_deg: float = option(5.0, "CONTROL: hand roll/pitch/yaw change ignored around the neutral pose, degrees")
    dead_zone_depth_m: float = option(0.03, "CONTROL: hand depth change ignored around the neutral depth, metres")
    clip_deg: float = option(30.0, "CONTROL: hand angle change that gives full demand (more is clipped), degrees")
    clip_depth_m: float = option(0.15, "CONTROL: hand depth change that gives full climb/descent, metres")
    expo: float = option(0.3, "CONTROL: expo curve, 0 = linear .. 1 = cubic (finer control near neutral)")
    horizontal_ms: float = option(1.0, "CONTROL: forward/lateral speed at full hand deflection per unit of speed "
                                       "coefficient, m/s")
    vertical_ms: float = option(0.5, "CONTROL: climb/descent speed at full deflection per unit of speed coefficient, m/s")
    yaw_rate_dps: float = option(30.0, "CONTROL: yaw rate at full deflection per unit of speed coefficient, deg/s")
    invert: tuple[str, ...] = option((), "CONTROL: axes whose sign is flipped: roll, pitch, yaw, depth")
    filter_min_cutoff_hz: float = option(1.0, "CONTROL: One Euro filter cut-off of a still hand, Hz (0 = no filter)")
    filter_beta: float = option(0.5, "CONTROL: One Euro filter speed coefficient (higher = less lag when moving)")

    def validate(self) -> None:
        if not 0 <= self.dead_zone_deg < self.clip_deg <= 90:
            raise ConfigError(f"--dead-zone-deg {self.dead_zone_deg} / --clip-deg {self.clip_deg}: "
                              "need 0 <= dead zone < clip <= 90")
        if not 0 <= self.dead_zone_depth_m < self.clip_depth_m <= 1.0:
            raise ConfigError(f"--dead-zone-depth-m {self.dead_zone_depth_m} / --clip-depth-m {self.clip_depth_m}: "
                              "need 0 <= dead zone < clip <= 1 m")
        if not 0 <= self.expo <= 1:
            raise ConfigError(f"--expo {self.expo}: must be in [0, 1]")
        for flag, v, hi in (("--horizontal-ms", self.horizontal_ms, 5.0), ("--vertical-ms", self.vertical_ms, 3.0),
                            ("--yaw-rate-dps", self.yaw_rate_dps, 90.0)):
            if not 0 < v <= hi:
                raise ConfigError(f"{flag} {v}: must be in (0, {hi}] (it is multiplied by the speed coefficient)")
        bad = [a for a in self.invert if a not in AXES]
        if bad:
            raise ConfigError(f"--invert {','.join(bad)}: unknown axis (expected some of {', '.join(AXES)})")
        if self.filter_min_cutoff_hz < 0 or self.filter_beta < 0:
            raise ConfigError("--filter-min-cutoff-hz and --filter-beta must be >= 0")

    def limits(self, speed: int) -> Setpoint:
        """The largest magnitude of each demand at this speed coefficient."""
        return Setpoint(forward=self.horizontal_ms * speed, right=self.horizontal_ms * speed,
                        down=self.vertical_ms * speed, yaw_rate=math.radians(self.yaw_rate_dps) * speed)


def shape(x: float, dead: float, clip: float, expo: float) -> float:
    """Dead zone, clipping and expo: a change `x` to a demand in [-1, 1], continuous at the dead-zone edge."""
    mag = abs(x)
    if mag <= dead:
        return 0.0
    n = min(1.0, (mag - dead) / (clip - dead))
    return math.copysign((1.0 - expo) * n + expo * n**3, x)


class OneEuro:
    """The One Euro filter on one scalar (see the module docstring for why this one)."""

    def __init__(self, min_cutoff: float, beta: float, d_cutoff: float = 1.0):
        self.min_cutoff = min_cutoff
        self.beta = beta
        self.d_cutoff = d_cutoff
        self._x: float | None = None
        self._dx = 0.0
        self._t = 0.0

    @staticmethod
    def _alpha(cutoff: float, dt: float) -> float:
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def reset(self) -> None:
        self._x = None
        self._dx = 0.0

    def __call__(self, x: float, t: float) -> float:
        if self.min_cutoff <= 0:
            return x
        if self._x is None:
            self._x, self._dx, self._t = x, 0.0, t
            return x
        dt = t - self._t
        if dt <= 0:  # same or out-of-order timestamp: keep the estimate, do not divide by zero
            return self._x
        self._t = t
        dx = (x - self._x) / dt
        self._dx += self._alpha(self.d_cutoff, dt) * (dx - self._dx)
        cutoff = self.min_cutoff + self.beta * abs(self._dx)
        self._x += self._alpha(cutoff, dt) * (x - self._x)
        return self._x


class PoseMapper:
    """Neutral pose, filters and the curve: `update(pose, t, speed)` is the setpoint for one hand frame."""

    def __init__(self, mapping: ControlMapping):
        self.m = mapping
        self.neutral: tuple[float, float, float, float] | None = None
        self._filters = {a: OneEuro(mapping.filter_min_cutoff_hz, mapping.filter_beta) for a in AXES}
        self._sign = {a: -1.0 if a in mapping.invert else 1.0 for a in AXES}

    def reset(self) -> None:
        """Forget the neutral pose: the next valid pose becomes it (entering CONTROL)."""
        self.neutral = None
        for f in self._filters.values():
            f.reset()

    def restart_filters(self) -> None:
        """After a gap in the hand stream the old derivative means nothing; keep the neutral pose."""
        for f in self._filters.values():
            f.reset()

    def update(self, pose: PalmPose, t: float, speed: int) -> Setpoint:
        depth = float(pose.position[2])
        if self.neutral is None:
            self.neutral = (pose.roll, pose.pitch, pose.yaw, depth)
        n_roll, n_pitch, n_yaw, n_depth = self.neutral
        raw = {
            "roll": wrap_angle(pose.roll - n_roll),
            "pitch": wrap_angle(pose.pitch - n_pitch),
            "yaw": wrap_angle(pose.yaw - n_yaw),
            "depth": depth - n_depth,
        }
        d = {a: self._filters[a](raw[a], t) * self._sign[a] for a in AXES}
        m = self.m
        dz, clip = math.radians(m.dead_zone_deg), math.radians(m.clip_deg)
        lim = m.limits(speed)
        return Setpoint(
            forward=shape(d["pitch"], dz, clip, m.expo) * lim.forward,
            right=shape(d["roll"], dz, clip, m.expo) * lim.right,
            # hand towards the camera (depth shrinks) climbs, i.e. a negative "down"
            down=shape(d["depth"], m.dead_zone_depth_m, m.clip_depth_m, m.expo) * lim.down,
            yaw_rate=shape(d["yaw"], dz, clip, m.expo) * lim.yaw_rate,
        )
