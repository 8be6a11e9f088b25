"""The hand landmarker on LiteRT: the same two models of the `hand_landmarker.task` bundle, on every core.

MediaPipe Tasks runs its CPU graph with one XNNPACK thread on desktop Linux and offers no setting for it; the
landmark model alone then takes most of a 30 fps frame period on a small CPU. This backend loads the bundle's
palm detector and landmark model into LiteRT interpreters with `threads` threads and does the tracking that
MediaPipe's VIDEO mode does (geometry in `services.handpose.roi`): the detector runs only while fewer hands
than `num_hands` are tracked, and each tracked hand's next region comes from its landmarks. Same interface as
`services.handpose.landmarker.Landmarker`; tests check that both agree on the real videos.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import tempfile
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from common.messages import NUM_LANDMARKS, Handedness
from services.handpose import roi
from services.handpose.core import DEFAULT_MIN_CONFIDENCE, HandDetection
from services.handpose.errors import ModelMissingError

log = logging.getLogger("omnirace.handpose.litert")

DETECTOR_MEMBER = "hand_detector.tflite"
LANDMARK_MEMBER = "hand_landmarks_detector.tflite"
# The landmark model's z is in crop pixels scaled like MediaPipe's graph (z / 224 / 0.4 * ROI width).
Z_NORMALISATION = 0.4


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-max(-100.0, min(100.0, x))))


def _tensor_index(details: list[dict], shape: tuple[int, ...], nth: int = 0) -> int:
    """The index of the nth output whose shape is `shape` (output order differs between model files)."""
    hits = [d["index"] for d in details if tuple(d["shape"]) == shape]
    if len(hits) <= nth:
        raise ValueError(f"the model has no output #{nth} of shape {shape}: {[tuple(d['shape']) for d in details]}")
    return hits[nth]


@contextlib.contextmanager
def _native_stderr_logged(logger: logging.Logger) -> Iterator[None]:
    """LiteRT's C++ runtime writes to file descriptor 2 ("INFO: Created TensorFlow Lite XNNPACK delegate for
    CPU." when a process builds its first interpreter), past Python's logging and TF_CPP_MIN_LOG_LEVEL: catch what it writes while the block
    runs and log it, its INFO lines at debug and anything else as a warning, so nothing is lost."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            for line in sink.read().decode(errors="replace").splitlines():
                if line.strip():
                    (logger.debug if line.startswith("INFO:") else logger.warning)("LiteRT: %s", line.strip())


class LiteRTLandmarker:
    """Palm detection + landmark tracking with LiteRT; `detect()` like `Landmarker.detect()`."""

    def __init__(self, model_path: Path, *, video: bool, num_hands: int = 1,
                 min_detection_confidence: float = DEFAULT_MIN_CONFIDENCE,
                 min_presence_confidence: float = DEFAULT_MIN_CONFIDENCE,
                 min_tracking_confidence: float = DEFAULT_MIN_CONFIDENCE, threads: int = 0):
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError:
            raise RuntimeError("ai-edge-litert is not installed: pip install 'omnirace[vision]', "
                               "or use --model-backend tasks") from None

        path = Path(model_path)
        if not path.is_file():
            raise ModelMissingError(f"no hand landmarker model at {path}")
        if not 1 <= num_hands <= 8:
            raise ValueError(f"num_hands {num_hands} must be between 1 and 8")
        try:
            with zipfile.ZipFile(path) as z:
                detector, landmarks = z.read(DETECTOR_MEMBER), z.read(LANDMARK_MEMBER)
        except (zipfile.BadZipFile, KeyError) as e:
            raise ValueError(f"{path} is not a hand landmarker bundle ({e})") from None
        self.model_path = path
        self.video = video
        self.num_hands = num_hands
        self.threads = threads if threads > 0 else (os.cpu_count() or 1)
        self.min_detection = min_detection_confidence
        self.min_presence = min_presence_confidence
        # a tracked region that overlaps a new detection this much is the same hand
        self.same_hand_iou = max(0.1, min_tracking_confidence)
        with _native_stderr_logged(log):
            self._det = Interpreter(model_content=detector, num_threads=self.threads)
            self._lmk = Interpreter(model_content=landmarks, num_threads=self.threads)
            self._det.allocate_tensors()
            self._lmk.allocate_tensors()
        din, lin = self._det.get_input_details()[0], self._lmk.get_input_details()[0]
        if tuple(din["shape"]) != (1, roi.DETECTOR_SIZE, roi.DETECTOR_SIZE, 3) or \
                tuple(lin["shape"]) != (1, roi.LANDMARK_SIZE, roi.LANDMARK_SIZE, 3):
            raise ValueError(f"{path}: unexpected model inputs {din['shape']} / {lin['shape']}")
        self._din, self._lin = din["index"], lin["index"]
        dout = self._det.get_output_details()
        self._dboxes = _tensor_index(dout, (1, 2016, 4 + 2 * roi.NUM_KEYPOINTS))
        self._dscores = _tensor_index(dout, (1, 2016, 1))
        lout = self._lmk.get_output_details()
        # outputs: screen landmarks (1, 63), presence (1, 1), handedness (1, 1), world landmarks (1, 63), in the
        # order of the model's signature; the two (1, 63) and two (1, 1) outputs are told apart by name
        self._lscreen, self._lworld = self._named(lout, (1, 63), ("Identity", "Identity_3"))
        self._lpresence, self._lhanded = self._named(lout, (1, 1), ("Identity_1", "Identity_2"))
        self._anchors = roi.ssd_anchors()
        self._tracked: list[roi.Roi] = []
        self._closed = False
        self.last_call_s = 0.0  # model inference time of the last call (both interpreters), for the stage budget
        self.detector_runs = 0

    @staticmethod
    def _named(details: list[dict], shape: tuple[int, ...], names: tuple[str, str]) -> tuple[int, int]:
        by_name = {d["name"].split(":")[0]: d["index"] for d in details if tuple(d["shape"]) == shape}
        if all(n in by_name for n in names):
            return by_name[names[0]], by_name[names[1]]
        return _tensor_index(details, shape, 0), _tensor_index(details, shape, 1)

    def __enter__(self) -> LiteRTLandmarker:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True
        self._tracked = []

    def reset(self) -> None:
        """Forget the tracked hands (the next frame runs the detector)."""
        self._tracked = []

    def detect(self, bgr: np.ndarray, timestamp_ms: int | None = None) -> list[HandDetection]:
        """Hands in a uint8 HxWx3 BGR image, best score first (timestamp_ms is accepted for the same interface)."""
        if self._closed:
            raise RuntimeError("LiteRTLandmarker is closed")
        if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
            raise ValueError(f"expected a uint8 HxWx3 BGR image, got {bgr.dtype} {bgr.shape}")
        h, w = bgr.shape[:2]
        infer = 0.0
        rois = list(self._tracked) if self.video else []
        if len(rois) < self.num_hands:
            palms, infer = self._palms(bgr)
            for p in palms:
                r = roi.palm_roi(p)
                if r.valid() and all(r.iou(t) < self.same_hand_iou for t in rois) and len(rois) < self.num_hands:
                    rois.append(r)
        out: list[HandDetection] = []
        next_rois: list[roi.Roi] = []
        for r in rois:
            det, t = self._landmarks(bgr, r, w, h)
            infer += t
            if det is None:
                continue
            nr = roi.landmarks_roi(det.landmarks_px)
            if not nr.valid() or any(nr.iou(o) > 0.5 for o in next_rois):  # two regions converged on one hand
                continue
            next_rois.append(nr)
            out.append(det)
        self._tracked = next_rois
        self.last_call_s = infer
        out.sort(key=lambda d: -d.score)
        return out

    @staticmethod
    def _feed(interpreter, index: int, bgr_crop: np.ndarray) -> None:
        """Write a BGR uint8 crop into the model's input as RGB in [0, 1], in place (the crop is small; the
        colour swap happens here so the full frame is never converted)."""
        view = interpreter.tensor(index)()[0]
        np.multiply(cv2.cvtColor(bgr_crop, cv2.COLOR_BGR2RGB), np.float32(1 / 255.0), out=view, casting="unsafe")

    def _palms(self, bgr: np.ndarray) -> tuple[list[roi.Palm], float]:
        h, w = bgr.shape[:2]
        lb = roi.Letterbox.fit(w, h)
        x = cv2.warpAffine(bgr, lb.matrix(), (roi.DETECTOR_SIZE, roi.DETECTOR_SIZE), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        self._feed(self._det, self._din, x)
        t = time.perf_counter()
        self._det.invoke()
        dt = time.perf_counter() - t
        self.detector_runs += 1
        boxes = self._det.get_tensor(self._dboxes)[0]
        scores = self._det.get_tensor(self._dscores)[0, :, 0]
        return roi.decode_palms(boxes, scores, self._anchors, lb, self.min_detection, self.num_hands), dt

    def _landmarks(self, bgr: np.ndarray, r: roi.Roi, w: int, h: int) -> tuple[HandDetection | None, float]:
        s = roi.LANDMARK_SIZE
        crop = cv2.warpAffine(bgr, r.crop_matrix(s), (s, s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=(0, 0, 0))
        self._feed(self._lmk, self._lin, crop)
        t = time.perf_counter()
        self._lmk.invoke()
        dt = time.perf_counter() - t
        presence = float(self._lmk.get_tensor(self._lpresence).reshape(-1)[0])
        if not 0.0 <= presence <= 1.0:
            presence = _sigmoid(presence)
        if presence < self.min_presence:
            return None, dt
        screen = self._lmk.get_tensor(self._lscreen).reshape(NUM_LANDMARKS, 3).astype(np.float64)
        world = self._lmk.get_tensor(self._lworld).reshape(NUM_LANDMARKS, 3)
        right = float(self._lmk.get_tensor(self._lhanded).reshape(-1)[0])
        if not np.all(np.isfinite(screen)) or not np.all(np.isfinite(world)):
            return None, dt
        px = r.to_image(screen[:, :2], s)
        z = screen[:, 2] / s / Z_NORMALISATION * (r.w / w)
        norm = np.column_stack([px[:, 0] / w, px[:, 1] / h, z]).astype(np.float32)
        # the score is the handedness confidence, as MediaPipe Tasks reports it, so both backends rank hands alike
        hand = Handedness.RIGHT if right >= 0.5 else Handedness.LEFT
        score = min(1.0, max(0.0, right if right >= 0.5 else 1.0 - right))
        return HandDetection(handedness=hand, score=score, landmarks_px=px.astype(np.float32), landmarks_norm=norm,
                             world_m=roi.world_to_image_axes(world, r.rotation).astype(np.float32)), dt
