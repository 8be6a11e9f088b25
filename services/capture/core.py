"""The pure core of capture: source specs, real-time pacing, frame building and rate statistics.

No zenoh, cv2 or pyrealsense2 here.
"""

from __future__ import annotations

import enum
import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.keys import Service
from common.messages import Array, ColorFormat, Frame, Intrinsics, new_header

STAGE = Service.CAPTURE
DEFAULT_SIZE = (848, 480)  # the RealSense D435 colour mode the project is built around
DEFAULT_HFOV_DEG = 69.0  # the D435 colour stream's horizontal field of view
DEFAULT_FPS = 30.0


class SourceKind(enum.StrEnum):
    AUTO = "auto"
    REALSENSE = "realsense"
    WEBCAM = "webcam"
    VIDEO = "video"
    BAG = "bag"
    IMAGES = "images"
    SYNTHETIC = "synthetic"


SOURCE_SYNTAX = "realsense | webcam:N | video:FILE | bag:FILE | images:DIR | synthetic | auto"


@dataclass(frozen=True)
class SourceSpec:
    kind: SourceKind
    index: int = 0  # webcam
    path: Path | None = None  # video, bag, images

    def __str__(self) -> str:
        if self.kind is SourceKind.WEBCAM:
            return f"webcam:{self.index}"
        if self.path is not None:
            return f"{self.kind.value}:{self.path}"
        return self.kind.value


def parse_source(text: str) -> SourceSpec:
    """Parse `--source`; raises ValueError naming the accepted forms."""
    raw = text.strip()
    kind_text, sep, arg = raw.partition(":")
    try:
        kind = SourceKind(kind_text.strip().lower())
    except ValueError:
        raise ValueError(f"unknown source {text!r}; expected {SOURCE_SYNTAX}") from None
    arg = arg.strip()
    if kind in (SourceKind.AUTO, SourceKind.REALSENSE, SourceKind.SYNTHETIC):
        if arg:
            raise ValueError(f"source {kind.value} takes no argument, got {text!r}")
        return SourceSpec(kind)
    if kind is SourceKind.WEBCAM:
        if not sep or not arg:
            return SourceSpec(kind, index=0)
        if not arg.isdigit():
            raise ValueError(f"webcam index must be a number, got {text!r}")
        return SourceSpec(kind, index=int(arg))
    if not arg:
        raise ValueError(f"source {kind.value} needs a path: {kind.value}:PATH")
    return SourceSpec(kind, path=Path(arg).expanduser())


# ---------------------------------------------------------------------------------------------------------


class Pacer:
    """Publishes recorded frames at their own rate: the wall time each frame is due, from its media time.

    `due(media_t)` returns the wall time (monotonic) to publish at; `late(media_t, now)` says a frame is more
    than one period behind, so a slow machine skips frames (counted as drops) instead of drifting. `restart()`
    re-anchors after a loop.
    """

    def __init__(self, speed: float = 1.0, clock=time.monotonic):
        if not speed > 0:
            raise ValueError("speed must be positive")
        self.speed = speed
        self.clock = clock
        self._anchor: tuple[float, float] | None = None  # (wall, media)

    def restart(self) -> None:
        self._anchor = None

    def due(self, media_t: float) -> float:
        if self._anchor is None:
            self._anchor = (self.clock(), media_t)
        wall0, media0 = self._anchor
        return wall0 + (media_t - media0) / self.speed

    def late(self, media_t: float, period: float, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        return now - self.due(media_t) > period


class ReadAhead:
    """When to start reading a recorded frame: just early enough to have it at its due time.

    Reading it right after publishing the previous one (decoding a video frame or an image file takes ~1 ms at
    848x480) would run on a core that handpose needs for that previous frame; a camera's driver, which this
    stands in for, delivers a frame when it is due. The lead is a margin over the slowest recent read.
    """

    def __init__(self, n: int = 30, margin_s: float = 0.002):
        self._reads: deque[float] = deque(maxlen=n)
        self.margin_s = margin_s

    def add(self, seconds: float) -> None:
        self._reads.append(seconds)

    def lead(self, period: float) -> float:
        """Seconds before a frame's due time to start reading it (never more than a period)."""
        if not self._reads:
            return period
        return min(period, 1.5 * max(self._reads) + self.margin_s)


class RateStats:
    """Frames per second over a sliding window, plus totals, for `ServiceStatus.details`."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._times: deque[float] = deque()
        self.frames = 0
        self.drops = 0

    def tick(self, now: float) -> None:
        self.frames += 1
        self._times.append(now)
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()

    def drop(self, n: int = 1) -> None:
        self.drops += n

    def fps(self, now: float) -> float:
        times = [t for t in self._times if now - t <= self.window_s]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-9)


def gap_drops(prev_t: float | None, t: float, period: float) -> int:
    """Frames missing between two camera timestamps (seconds) at the nominal period."""
    if prev_t is None or not period > 0 or not math.isfinite(t - prev_t):
        return 0
    return max(0, int(round((t - prev_t) / period)) - 1)


# ---------------------------------------------------------------------------------------------------------


def resolve_intrinsics(width: int, height: int, fx: float = 0.0, fy: float = 0.0, cx: float = -1.0, cy: float = -1.0,
                       hfov_deg: float = DEFAULT_HFOV_DEG) -> Intrinsics:
    """Intrinsics from explicit values (fx > 0; fy defaults to fx, the centre to the image centre) or a field of view."""
    if fx > 0:
        return Intrinsics(width=width, height=height, fx=fx, fy=fy if fy > 0 else fx,
                          cx=cx if cx >= 0 else width / 2, cy=cy if cy >= 0 else height / 2)
    return Intrinsics.from_fov(width, height, hfov_deg)


def build_frame(source: str, seq: int, bgr: np.ndarray | None = None, jpeg: bytes | None = None,
                size: tuple[int, int] | None = None, depth: np.ndarray | None = None, depth_scale: float = 0.001,
                intrinsics: Intrinsics | None = None, capture_time: float | None = None) -> Frame:
    """A `Frame` from raw BGR (or JPEG bytes with the image `size` = (w, h)) and optional aligned depth."""
    if bgr is not None:
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
            raise ValueError(f"colour must be uint8 HxWx3, got {bgr.dtype} {bgr.shape}")
        h, w = bgr.shape[:2]
    elif size is not None:
        w, h = size
    else:
        raise ValueError("a frame needs colour or a size")
    d = None
    if depth is not None:
        if depth.shape != (h, w):
            raise ValueError(f"depth {depth.shape} is not aligned with colour {(h, w)}")
        d = Array.of(depth.astype(np.uint16, copy=False))
    header = new_header(STAGE, seq, capture_time)
    if jpeg is not None:
        return Frame(header=header, source=source, width=w, height=h, color_format=ColorFormat.JPEG, jpeg=jpeg,
                     depth=d, depth_scale=depth_scale, intrinsics=intrinsics)
    return Frame(header=header, source=source, width=w, height=h, color_format=ColorFormat.BGR8,
                 color=Array.of(bgr), depth=d, depth_scale=depth_scale, intrinsics=intrinsics)
