"""The handpose service: `Frame` in, MediaPipe landmarks, metric landmarks and palm pose, `Hand` out."""

from __future__ import annotations

import os
import re
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.bus import BusConfig, Publisher
from common.config import ConfigError, load, option
from common.keys import Service, Stream
from common.messages import MAX_IMAGE_SIDE, ColorFormat, Frame, Hand
from common.service import ServiceContext, StartupError, run_service
from services.handpose.core import (
    DEFAULT_DEPTH_RADIUS_PX,
    DEFAULT_MIN_CONFIDENCE,
    DEFAULT_PALM_LENGTH_M,
    DETECTION_CONFIDENCE,
    Backend,
    LandmarkModel,
    OperatorHand,
    build_hand,
    metric_landmarks,
    select_operator,
)
from services.handpose.jpeg import check_jpeg
from services.handpose.landmarker import Landmarker
from services.handpose.litert import LiteRTLandmarker
from services.handpose.models import resolve_model_path


@dataclass(frozen=True)
class HandposeConfig:
    bus: BusConfig = option(factory=BusConfig)
    hand_model: Path | None = option(None, "hand_landmarker.task to load; empty = the cache of `omnirace models fetch`")
    landmark_model: LandmarkModel = option(LandmarkModel.FULL, "the cached bundle to load when --hand-model is "
                                                               "empty: full, or lite (faster, fetched with "
                                                               "`omnirace models fetch --lite`)")
    model_backend: Backend = option(Backend.LITERT, "what runs the bundle's two models: litert (tracks like "
                                                    "MediaPipe's VIDEO mode, on --model-threads cores) or tasks "
                                                    "(MediaPipe Tasks itself, one thread on Linux)")
    model_threads: int = option(0, "LiteRT threads for the models; 0 = one per core")
    num_hands: int = option(1, "hands MediaPipe looks for; more than are in view runs its detector on every frame")
    operator_hand: OperatorHand = option(OperatorHand.MOST_CONFIDENT, "which detected hand is the operator's")
    palm_length_m: float = option(DEFAULT_PALM_LENGTH_M, "the operator's wrist-to-middle-knuckle length in metres, "
                                                         "for the distance estimate without a depth camera")
    depth_window: int = option(DEFAULT_DEPTH_RADIUS_PX, "radius in pixels of the depth window whose non-zero "
                                                        "median is a landmark's depth")
    min_detection_confidence: float = option(DETECTION_CONFIDENCE, "MediaPipe palm detector threshold")
    min_presence_confidence: float = option(DETECTION_CONFIDENCE, "MediaPipe hand presence threshold")
    min_tracking_confidence: float = option(DEFAULT_MIN_CONFIDENCE, "MediaPipe tracking threshold (below it the "
                                                                    "detector runs again)")
    video_mode: bool = option(True, "track between frames (MediaPipe VIDEO mode); --no-video-mode detects every frame")
    max_jpeg_pixels: int = option(4096 * 4096, "largest JPEG frame (width x height) decoded; a larger one, or one "
                                               "whose header disagrees with the frame's size, is rejected unread")

    def validate(self) -> None:
        if not 1 <= self.num_hands <= 4:
            raise ConfigError(f"--num-hands {self.num_hands} must be between 1 and 4")
        if not 0 <= self.model_threads <= 64:
            raise ConfigError(f"--model-threads {self.model_threads} must be between 0 (one per core) and 64")
        if not 0.03 <= self.palm_length_m <= 0.2:
            raise ConfigError(f"--palm-length-m {self.palm_length_m} must be between 0.03 and 0.2 (metres)")
        if not 0 <= self.depth_window <= 20:
            raise ConfigError(f"--depth-window {self.depth_window} must be between 0 and 20 pixels")
        for name in ("min_detection_confidence", "min_presence_confidence", "min_tracking_confidence"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"--{name.replace('_', '-')} {v} must be between 0 and 1")
        if not 1 <= self.max_jpeg_pixels <= MAX_IMAGE_SIDE * MAX_IMAGE_SIDE:
            raise ConfigError(f"--max-jpeg-pixels {self.max_jpeg_pixels} must be between 1 and "
                              f"{MAX_IMAGE_SIDE * MAX_IMAGE_SIDE}")


def decode_color(frame: Frame, max_jpeg_pixels: int) -> np.ndarray:
    """The frame's colour as a writable-or-not uint8 HxWx3 BGR array; ValueError if the JPEG is broken or too big.

    A JPEG's header is read before the decoder sees it: the decoder allocates whatever size the header claims.
    """
    if frame.color_format is ColorFormat.BGR8:
        assert frame.color is not None
        return frame.color.numpy()
    check_jpeg(frame.jpeg or b"", frame.width, frame.height, max_jpeg_pixels)
    img = cv2.imdecode(np.frombuffer(frame.jpeg or b"", np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.shape[:2] != (frame.height, frame.width):
        raise ValueError(f"frame {frame.header.seq}: JPEG does not decode to {frame.width}x{frame.height}")
    return img


def open_landmarker(cfg: HandposeConfig, path: Path) -> Landmarker | LiteRTLandmarker:
    """The configured backend on the bundle at `path` (close it, or use `with`)."""
    kwargs = dict(video=cfg.video_mode, num_hands=cfg.num_hands, min_detection_confidence=cfg.min_detection_confidence,
                  min_presence_confidence=cfg.min_presence_confidence,
                  min_tracking_confidence=cfg.min_tracking_confidence)
    if cfg.model_backend is Backend.LITERT:
        return LiteRTLandmarker(path, threads=cfg.model_threads, **kwargs)
    return Landmarker(path, **kwargs)


class HandTracker:
    """Frame -> Hand with timing; shared by the service and the benchmark."""

    def __init__(self, cfg: HandposeConfig, landmarker: Landmarker | LiteRTLandmarker):
        self.cfg = cfg
        self.landmarker = landmarker
        self.seq = 0

    def process(self, frame: Frame) -> Hand:
        bgr = decode_color(frame, self.cfg.max_jpeg_pixels)
        ts = int(round(frame.header.capture_time * 1000))
        dets = self.landmarker.detect(bgr, ts)
        det = select_operator(dets, self.cfg.operator_hand)
        metric = None
        if det is not None:
            depth = frame.depth.numpy() if frame.depth is not None else None
            metric = metric_landmarks(det, frame.intrinsics, depth, frame.depth_scale, self.cfg.palm_length_m,
                                      self.cfg.depth_window)
        self.seq += 1
        return build_hand(frame.header, self.seq, frame.width, frame.height, det, metric)


class Timings:
    """Rolling figures for the status: total handler time, MediaPipe's share, ours."""

    def __init__(self, n: int = 300):
        self._lock = threading.Lock()
        self.total: deque[float] = deque(maxlen=n)
        self.mediapipe: deque[float] = deque(maxlen=n)
        self.frames = 0
        self.detected = 0
        self.bad_frames = 0

    def add(self, total: float, mp: float, detected: bool) -> None:
        with self._lock:
            self.total.append(total)
            self.mediapipe.append(mp)
            self.frames += 1
            self.detected += int(detected)

    def details(self) -> dict[str, Any]:
        with self._lock:
            tot, mp = np.array(self.total), np.array(self.mediapipe)
            out: dict[str, Any] = {"frames": self.frames, "detected": self.detected, "bad_frames": self.bad_frames}
        if tot.size:
            out.update(ms_total_median=round(float(np.median(tot)) * 1000, 2),
                       ms_mediapipe_median=round(float(np.median(mp)) * 1000, 2),
                       ms_ours_median=round(float(np.median(tot - mp)) * 1000, 2))
        return out


def setup(ctx: ServiceContext) -> None:
    cfg: HandposeConfig = ctx.cfg
    path = resolve_model_path(cfg.hand_model, cfg.landmark_model.value)
    try:
        lm = open_landmarker(cfg, path)
    except (RuntimeError, ValueError, OSError) as e:
        raise StartupError(f"cannot load the hand model {path}: {e}") from None
    ctx.on_stop(lm.close)
    threads = f", {lm.threads} threads" if isinstance(lm, LiteRTLandmarker) else ""
    ctx.log.info("hand model %s on %s%s, %s mode", path, cfg.model_backend.value, threads,
                 "VIDEO" if cfg.video_mode else "IMAGE")
    tracker = HandTracker(cfg, lm)
    timings = Timings()
    pub: Publisher = ctx.publisher(Stream.HAND)
    ctx.status_details(timings.details)

    def on_frame(frame: Frame) -> None:
        t0 = time.perf_counter()
        try:
            hand = tracker.process(frame)
        except ValueError as e:
            timings.bad_frames += 1
            ctx.counters.reject(ctx.log, "frame", str(e))
            return
        pub.put(hand)
        timings.add(time.perf_counter() - t0, lm.last_call_s, hand.detected)

    ctx.subscribe(Stream.FRAME, on_frame)


# what MediaPipe's and LiteRT's native code print on their own at every start: absl's INFO and WARNING lines,
# TFLite's delegate notice and absl's note that it was never initialised (errors and fatal lines stay)
NATIVE_NOISE = re.compile(r"^(?:[IW]\d{4} [\d:.]+\s+\d+ \S+:\d+\] |INFO: |WARNING: All log messages before absl)")


def quiet_native_logs() -> None:
    """Keep the native libraries' routine lines out of the service's output, which is our log.

    These builds read no setting for them (absl is never initialised, GLOG_minloglevel and TF_CPP_MIN_LOG_LEVEL
    are ignored) and write straight to file descriptor 2. So descriptor 2 becomes a pipe whose lines go on to
    the real stderr unless they are that noise, while Python's own stderr (our log, tracebacks) keeps writing
    to the real one directly, so that nothing of ours waits on the filter or is lost with it.
    """
    real = os.dup(2)
    sys.stderr = open(real, "w", buffering=1, errors="backslashreplace", closefd=False)  # noqa: SIM115
    read_end, write_end = os.pipe()
    os.dup2(write_end, 2)
    os.close(write_end)

    def forward() -> None:
        with open(read_end, "rb", buffering=0) as native:
            for raw in native:
                if not NATIVE_NOISE.match(raw.decode(errors="replace")):
                    os.write(real, raw)

    threading.Thread(target=forward, name="native stderr", daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    quiet_native_logs()
    cfg = load(HandposeConfig, argv, "omnirace handpose",
               "Find the operator's hand in each frame (MediaPipe), estimate its 6-DoF palm pose and publish Hand.")
    return run_service(Service.HANDPOSE, cfg, cfg.bus, setup)
