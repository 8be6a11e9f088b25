"""MediaPipe Tasks `HandLandmarker`, wrapped for OmniRace (the only module here that imports mediapipe).

`Landmarker.detect(bgr)` returns one `HandDetection` per hand with pixel, normalised and metric world landmarks
and the operator's anatomical handedness for a NON-mirrored camera image (see `services.handpose`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from common.messages import NUM_LANDMARKS, Handedness
from services.handpose.core import DEFAULT_MIN_CONFIDENCE, HandDetection
from services.handpose.errors import ModelMissingError

log = logging.getLogger("omnirace.handpose.landmarker")

# MediaPipe Tasks labels the hand as it appears in an un-mirrored image (unlike the legacy API, which assumed a
# selfie view). Checked on the real photos of ../shared/data/hands against the chirality of the metric world
# landmarks (fingertips lie on the side AB x AC points to only for a right hand; tests/test_handpose_photos.py),
# so the labels map through unchanged. A mirrored source must flip its image (capture --mirror), not this table.
MEDIAPIPE_LABEL_TO_HAND = {"Right": Handedness.RIGHT, "Left": Handedness.LEFT}


class Landmarker:
    """A HandLandmarker in VIDEO (tracking, increasing timestamps) or IMAGE mode; close it (or use `with`)."""

    def __init__(self, model_path: Path, *, video: bool, num_hands: int = 1,
                 min_detection_confidence: float = DEFAULT_MIN_CONFIDENCE,
                 min_presence_confidence: float = DEFAULT_MIN_CONFIDENCE,
                 min_tracking_confidence: float = DEFAULT_MIN_CONFIDENCE):
        from mediapipe.tasks.python.core.base_options import BaseOptions
        from mediapipe.tasks.python.vision import HandLandmarker, HandLandmarkerOptions
        from mediapipe.tasks.python.vision.core.vision_task_running_mode import VisionTaskRunningMode

        path = Path(model_path)
        if not path.is_file():
            raise ModelMissingError(f"no hand landmarker model at {path}")
        if not 1 <= num_hands <= 8:
            raise ValueError(f"num_hands {num_hands} must be between 1 and 8")
        self.model_path = path
        self.video = video
        self.num_hands = num_hands
        options = HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(path)),
            running_mode=VisionTaskRunningMode.VIDEO if video else VisionTaskRunningMode.IMAGE,
            num_hands=num_hands,
            min_hand_detection_confidence=min_detection_confidence,
            min_hand_presence_confidence=min_presence_confidence,
            min_tracking_confidence=min_tracking_confidence,
        )
        self._lm = HandLandmarker.create_from_options(options)
        self._last_ts = -1
        self._t0 = time.monotonic()
        self.last_call_s = 0.0  # duration of the last MediaPipe call alone, for the stage budget

    def __enter__(self) -> Landmarker:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        lm, self._lm = self._lm, None
        if lm is not None:
            lm.close()

    def detect(self, bgr: np.ndarray, timestamp_ms: int | None = None) -> list[HandDetection]:
        """Hands in a uint8 HxWx3 BGR image, best score first.

        VIDEO mode needs strictly increasing timestamps: None uses a monotonic clock, and a timestamp that does
        not increase is moved just past the previous one (a looped video restarts its own clock).
        """
        if self._lm is None:
            raise RuntimeError("Landmarker is closed")
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
            raise ValueError(f"expected a uint8 HxWx3 BGR image, got {bgr.dtype} {bgr.shape}")
        from mediapipe.tasks.python.vision.core.image import Image, ImageFormat

        h, w = bgr.shape[:2]
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        image = Image(image_format=ImageFormat.SRGB, data=rgb)
        t = time.perf_counter()
        if self.video:
            ts = int((time.monotonic() - self._t0) * 1000) if timestamp_ms is None else int(timestamp_ms)
            ts = max(ts, self._last_ts + 1)
            self._last_ts = ts
            result = self._lm.detect_for_video(image, ts)
        else:
            result = self._lm.detect(image)
        self.last_call_s = time.perf_counter() - t
        out = []
        for cats, norm, world in zip(result.handedness, result.hand_landmarks, result.hand_world_landmarks, strict=True):
            if len(norm) != NUM_LANDMARKS or len(world) != NUM_LANDMARKS:
                continue
            best = max(cats, key=lambda c: c.score) if cats else None
            hand = MEDIAPIPE_LABEL_TO_HAND.get(best.category_name, Handedness.UNKNOWN) if best else Handedness.UNKNOWN
            n = np.array([(p.x, p.y, p.z) for p in norm], dtype=np.float32)
            wm = np.array([(p.x, p.y, p.z) for p in world], dtype=np.float32)
            px = n[:, :2] * np.array([w, h], dtype=np.float32)
            score = float(min(1.0, max(0.0, best.score))) if best else 0.0
            out.append(HandDetection(handedness=hand, score=score, landmarks_px=px, landmarks_norm=n, world_m=wm))
        out.sort(key=lambda d: -d.score)
        return out
