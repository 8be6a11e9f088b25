"""The capture service: one `FrameSource`, paced, published latest-only as `Frame`."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import cv2

from common.bus import BusConfig, Publisher
from common.config import ConfigError, load, option
from common.keys import Service, Stream
from common.messages import Intrinsics
from common.service import ServiceContext, StartupError, run_service
from services.capture.core import (
    DEFAULT_HFOV_DEG,
    DEFAULT_SIZE,
    SOURCE_SYNTAX,
    Pacer,
    RateStats,
    ReadAhead,
    SourceSpec,
    build_frame,
    gap_drops,
    parse_source,
    resolve_intrinsics,
)
from services.capture.sources import Captured, FrameSource, open_source


@dataclass(frozen=True)
class CaptureConfig:
    bus: BusConfig = option(factory=BusConfig)
    source: str = option("auto", f"frame source: {SOURCE_SYNTAX}; auto = a RealSense if attached, else webcam 0, "
                                 "else synthetic (warned)")
    fps: float = option(0.0, "camera frame rate to request; the rate of image folders and the synthetic source; "
                             "0 = the source's own (30 where it has none). Videos and bags play at their own rate")
    realtime: bool = option(True, "pace videos, bags and image folders at their own rate; --no-realtime publishes "
                                  "as fast as frames can be read")
    loop: bool = option(False, "at the end of a video, bag or image folder start again (else the service stops)")
    mirror: bool = option(False, "flip frames left-right, for a camera that delivers a mirrored (selfie) view: "
                                 "handedness is defined on un-mirrored images")
    jpeg: bool = option(False, "publish colour as JPEG (for remote links) instead of raw BGR")
    jpeg_quality: int = option(85, "JPEG quality, 1-100")
    width: int = option(DEFAULT_SIZE[0], "camera width to request (and of the synthetic source)")
    height: int = option(DEFAULT_SIZE[1], "camera height to request (and of the synthetic source)")
    fx: float = option(0.0, "focal length in pixels of sources without intrinsics; 0 = from --hfov-deg")
    fy: float = option(0.0, "vertical focal length in pixels; 0 = fx")
    cx: float = option(-1.0, "principal point x in pixels; negative = image centre")
    cy: float = option(-1.0, "principal point y in pixels; negative = image centre")
    hfov_deg: float = option(DEFAULT_HFOV_DEG, "horizontal field of view for sources without intrinsics (D435 "
                                               "colour: 69)")
    wait_subscriber_s: float = option(10.0, "a recording (video, bag, images) waits up to this long for its first "
                                            "subscriber, so it is not played into the void; 0 = no wait")

    def validate(self) -> None:
        try:
            parse_source(self.source)
        except ValueError as e:
            raise ConfigError(f"--source: {e}") from None
        if not 0 <= self.fps <= 1000:
            raise ConfigError(f"--fps {self.fps} must be between 0 and 1000")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"--jpeg-quality {self.jpeg_quality} must be between 1 and 100")
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise ConfigError(f"--width/--height {self.width}x{self.height} must be between 16 and 8192")
        if not 10 <= self.hfov_deg <= 170:
            raise ConfigError(f"--hfov-deg {self.hfov_deg} must be between 10 and 170")
        if self.fx < 0 or self.fy < 0:
            raise ConfigError("--fx/--fy must be positive (or 0 for the field of view)")
        if not 0 <= self.wait_subscriber_s <= 600:
            raise ConfigError(f"--wait-subscriber-s {self.wait_subscriber_s} must be between 0 and 600")

    @property
    def spec(self) -> SourceSpec:
        return parse_source(self.source)


class Capturer:
    """The capture loop: read, pace, encode, publish; counts frames and drops for the status."""

    def __init__(self, ctx: ServiceContext, cfg: CaptureConfig, source: FrameSource, pub: Publisher):
        self.ctx, self.cfg, self.source, self.pub = ctx, cfg, source, pub
        self.stats = RateStats()
        self.pacer = Pacer()
        self.reads = ReadAhead()
        self.period = 1.0 / source.nominal_fps
        self.ended = False
        self.loops = 0
        self.seq = 0  # our own: ctx.next_seq() also numbers status replies, and a gap would look like a drop
        self._lock = threading.Lock()

    def details(self) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            return {"source": self.source.name, "fps": round(self.stats.fps(now), 2), "frames": self.stats.frames,
                    "drops": self.stats.drops, "nominal_fps": self.source.nominal_fps, "loops": self.loops,
                    "ended": self.ended, "jpeg": self.cfg.jpeg}

    def wait_for_subscriber(self) -> None:
        if not (self.source.recorded and self.cfg.wait_subscriber_s > 0):
            return
        deadline = time.monotonic() + self.cfg.wait_subscriber_s
        while not self.pub.matching and time.monotonic() < deadline:
            if self.ctx.stop.wait(0.05):
                return
        if not self.pub.matching:
            self.ctx.log.warning("no subscriber after %.1f s: playing %s anyway", self.cfg.wait_subscriber_s,
                                 self.source.name)

    def run(self) -> None:
        self.wait_for_subscriber()
        stop = self.ctx.stop
        paced = self.source.recorded and self.cfg.realtime
        prev_t: float | None = None
        next_due: float | None = None  # monotonic; the next recorded frame's, as the last one's due + a period
        while not stop.is_set():
            if paced and next_due is not None:
                early = next_due - self.reads.lead(self.period / self.pacer.speed) - time.monotonic()
                if early > 0 and stop.wait(early):
                    return
            t_read = time.monotonic()
            cap = self.source.read()
            self.reads.add(time.monotonic() - t_read)
            if cap is None:
                next_due = None
                if self.cfg.loop and self.source.rewind():
                    self.pacer.restart()
                    with self._lock:
                        self.loops += 1
                    continue
                self.ctx.log.info("end of %s after %d frames: stopping", self.source.name, self.stats.frames)
                with self._lock:
                    self.ended = True
                stop.set()
                return
            if not self.source.recorded:
                # a live camera's own clock shows the frames it dropped before we saw them
                missed = gap_drops(prev_t, cap.media_time, self.period)
                prev_t = cap.media_time
                if missed:
                    with self._lock:
                        self.stats.drop(missed)
            if paced:
                if self.pacer.late(cap.media_time, self.period):
                    with self._lock:
                        self.stats.drop()  # behind real time: skip rather than drift
                    next_due = None
                    continue
                due = self.pacer.due(cap.media_time)
                next_due = due + self.period / self.pacer.speed
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    return
            self.publish(cap)

    def publish(self, cap: Captured) -> None:
        capture_time = time.time()
        bgr, depth = cap.bgr, cap.depth
        h, w = bgr.shape[:2]
        intr = cap.intrinsics
        if intr is None or (intr.width, intr.height) != (w, h):
            c = self.cfg
            intr = resolve_intrinsics(w, h, c.fx, c.fy, c.cx, c.cy, c.hfov_deg)
        if self.cfg.mirror:
            bgr = cv2.flip(bgr, 1)
            depth = cv2.flip(depth, 1) if depth is not None else None
            intr = Intrinsics(width=w, height=h, fx=intr.fx, fy=intr.fy, cx=(w - 1) - intr.cx, cy=intr.cy)
        self.seq += 1
        seq = self.seq
        if self.cfg.jpeg:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            frame = build_frame(self.source.name, seq, jpeg=buf.tobytes(), size=(w, h), depth=depth,
                                depth_scale=cap.depth_scale, intrinsics=intr, capture_time=capture_time)
        else:
            frame = build_frame(self.source.name, seq, bgr=bgr, depth=depth, depth_scale=cap.depth_scale,
                                intrinsics=intr, capture_time=capture_time)
        self.pub.put(frame)
        with self._lock:
            self.stats.tick(time.monotonic())


def setup(ctx: ServiceContext) -> None:
    cfg: CaptureConfig = ctx.cfg
    spec = cfg.spec
    intr = resolve_intrinsics(cfg.width, cfg.height, cfg.fx, cfg.fy, cfg.cx, cfg.cy, cfg.hfov_deg)
    source = open_source(spec, cfg.width, cfg.height, cfg.fps, intr)
    ctx.on_stop(source.close)
    ctx.log.info("source %s at %.1f fps%s", source.name, source.nominal_fps,
                 " (recording, real time)" if source.recorded and cfg.realtime else "")
    capturer = Capturer(ctx, cfg, source, ctx.publisher(Stream.FRAME))
    ctx.status_details(capturer.details)
    ctx.thread(capturer.run, "capture")


def main(argv: list[str] | None = None) -> int:
    cfg = load(CaptureConfig, argv, "omnirace capture",
               "Publish camera frames (RealSense, webcam, video, RealSense bag, image folder or synthetic) on the "
               "bus, latest-only.")
    return run_service(Service.CAPTURE, cfg, cfg.bus, setup)


__all__ = ["CaptureConfig", "StartupError", "main", "setup"]
