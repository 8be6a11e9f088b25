"""The gesture service's pure core: landmark features, a numpy MLP forward pass, Hand -> Gesture.

No zenoh, cv2 or torch here: torch only trains (services.gesture.train); inference is a few numpy matrix products.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from common.keys import Service
from common.messages import NUM_LANDMARKS, Gesture, GestureLabel, Hand, Handedness

MODEL_DIR = Path(__file__).resolve().parent / "model"
DEFAULT_WEIGHTS = MODEL_DIR / "weights.npz"
LABELS: tuple[GestureLabel, ...] = tuple(GestureLabel)  # the eight gestures, then none: the output order
NUM_FEATURES = 2 * NUM_LANDMARKS
DEFAULT_THRESHOLD = 0.5  # the service's confidence below which a verdict is none


class ModelError(ValueError):
    """A weights file that cannot be used."""


def features(landmarks_px: np.ndarray, handedness: Handedness | str | np.ndarray = Handedness.UNKNOWN) -> np.ndarray:
    """42 inputs per hand from pixel landmarks (21, 2) or (N, 21, 2): wrist-relative, scale-normalised, left mirrored.

    The scale is the largest wrist-to-landmark distance, so the features do not change when the hand moves,
    grows or turns in the image. A left hand is mirrored (x -> -x) to look like a right one; with unknown
    handedness nothing is mirrored. Rows of wrist-relative coordinates scaled by any factor (the keypoint CSVs
    of other projects) give the same features as the pixels they came from.
    """
    p = np.asarray(landmarks_px, dtype=np.float64)
    single = p.ndim == 2
    if single:
        p = p[None]
    if p.shape[1:] != (NUM_LANDMARKS, 2):
        raise ValueError(f"landmarks must be (N, 21, 2), got {np.shape(landmarks_px)}")
    rel = p - p[:, :1, :]
    hand = np.asarray(handedness)
    left = hand == Handedness.LEFT.value if hand.ndim else np.full(len(p), str(hand) == Handedness.LEFT.value)
    rel[left, :, 0] *= -1.0
    scale = np.sqrt((rel**2).sum(axis=2)).max(axis=1)
    scale = np.where(scale > 1e-9, scale, 1.0)
    out = (rel / scale[:, None, None]).reshape(len(p), NUM_FEATURES).astype(np.float32)
    return out[0] if single else out


def mirror_features(x: np.ndarray) -> np.ndarray:
    """The features of the mirror image (x -> -x); a classifier trained on both is independent of handedness."""
    m = np.array(x, dtype=np.float32, copy=True)
    m[..., 0::2] *= -1.0
    return m


class Prediction(NamedTuple):
    """A verdict (a named tuple, not a dataclass: building one is part of the per-hand budget)."""

    label: GestureLabel
    confidence: float
    probabilities: dict[GestureLabel, float]


class Classifier:
    """A ReLU MLP over `features`, loaded from a .npz of W0, b0, W1, b1, ... and `labels`."""

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], labels: tuple[GestureLabel, ...],
                 meta: dict[str, str] | None = None):
        if len(weights) != len(biases) or not weights:
            raise ModelError("need as many bias vectors as weight matrices")
        if weights[0].shape[0] != NUM_FEATURES or weights[-1].shape[1] != len(labels):
            raise ModelError(f"model maps {weights[0].shape[0]} -> {weights[-1].shape[1]}, "
                             f"expected {NUM_FEATURES} -> {len(labels)}")
        for w, b, w_next in zip(weights, biases, [*weights[1:], None], strict=True):
            if b.shape != (w.shape[1],) or (w_next is not None and w_next.shape[0] != w.shape[1]):
                raise ModelError("inconsistent layer shapes")
        self.weights = [np.ascontiguousarray(w, dtype=np.float32) for w in weights]
        self.biases = [np.ascontiguousarray(b, dtype=np.float32) for b in biases]
        self.labels = labels
        self.meta = meta or {}
        # `predict`'s working memory, allocated once: one hand per frame must not pay for allocations. Each layer
        # takes its bias as a last weight row against a last input holding the hand's scale s: unscaled landmarks
        # in, every pre-activation comes out multiplied by s > 0, which ReLU keeps, and the logits are divided by s
        # at the end. A left hand is mirrored by a first layer whose x rows are negated.
        aug = [np.vstack([w, b[None]]).astype(np.float32) for w, b in zip(self.weights, self.biases, strict=True)]
        w0_left = aug[0].copy()
        w0_left[0:NUM_FEATURES:2] *= -1.0
        self._w0 = {False: aug[0], True: w0_left}
        self._w_rest = aug[1:]
        self._x = np.empty(NUM_FEATURES + 1, dtype=np.float32)
        self._rel = self._x[:NUM_FEATURES].reshape(NUM_LANDMARKS, 2)
        self._sq = np.empty((NUM_LANDMARKS, 2), dtype=np.float32)
        self._sq_rows = np.empty(NUM_LANDMARKS, dtype=np.float32)
        self._ones2 = np.ones(2, dtype=np.float32)
        self._hidden = [np.empty(w.shape[1] + 1, dtype=np.float32) for w in self.weights[:-1]]
        self._hidden_body = [h[:-1] for h in self._hidden]
        self._logits = np.empty(len(labels), dtype=np.float32)
        self._lock = threading.Lock()  # the working memory is shared: one hand at a time

    @classmethod
    def load(cls, path: Path | str = DEFAULT_WEIGHTS) -> Classifier:
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"no gesture model at {path} (train one with `omnirace gesture train`)")
        try:
            with np.load(path, allow_pickle=False) as z:
                n = sum(1 for k in z.files if k.startswith("W"))
                ws = [z[f"W{i}"] for i in range(n)]
                bs = [z[f"b{i}"] for i in range(n)]
                labels = tuple(GestureLabel(str(v)) for v in z["labels"])
                meta = {k[5:]: str(z[k]) for k in z.files if k.startswith("meta_")}
        except (KeyError, ValueError, OSError) as e:
            raise ModelError(f"{path}: not a gesture model ({e})") from None
        return cls(ws, bs, labels, meta)

    def save(self, path: Path | str, **meta: str) -> None:
        arrays: dict[str, np.ndarray] = {}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"W{i}"] = w
            arrays[f"b{i}"] = b
        arrays["labels"] = np.array([lab.value for lab in self.labels])
        for k, v in {**self.meta, **meta}.items():
            arrays[f"meta_{k}"] = np.array(str(v))
        np.savez_compressed(path, **arrays)

    @property
    def layer_sizes(self) -> list[int]:
        return [self.weights[0].shape[0], *(w.shape[1] for w in self.weights)]

    def probabilities(self, x: np.ndarray) -> np.ndarray:
        """Softmax outputs (N, classes) for features (N, 42) or (42,)."""
        h = np.asarray(x, dtype=np.float32)
        single = h.ndim == 1
        if single:
            h = h[None]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w + b
            if i < last:
                np.maximum(h, 0.0, out=h)
        h = h - h.max(axis=1, keepdims=True)
        e = np.exp(h)
        p = e / e.sum(axis=1, keepdims=True)
        return p[0] if single else p

    def predict(self, landmarks_px: np.ndarray, handedness: Handedness | str = Handedness.UNKNOWN,
                threshold: float = 0.0) -> Prediction:
        """The label of one hand; below `threshold` confidence it is `none` (the probabilities stay as they are).

        The same arithmetic as `features` + `probabilities`, without their batch bookkeeping: one hand per
        frame is the service's case and it has a budget of 50 µs (`omnirace bench gesture`). Safe to call from
        several threads (they take turns over the working memory).
        """
        p = np.asarray(landmarks_px, dtype=np.float32)
        if p.shape != (NUM_LANDMARKS, 2):
            raise ValueError(f"landmarks must be (21, 2), got {p.shape}")
        x, rel, sq, rows, logits = self._x, self._rel, self._sq, self._sq_rows, self._logits
        with self._lock:
            np.subtract(p, p[0], out=rel)
            np.multiply(rel, rel, out=sq)
            np.dot(sq, self._ones2, out=rows)
            scale2 = max(rows.tolist())
            scale = math.sqrt(scale2) if scale2 > 1e-18 else 1.0
            x[NUM_FEATURES] = scale
            h, w = x, self._w0[handedness == Handedness.LEFT]
            for nxt, buf, body in zip(self._w_rest, self._hidden, self._hidden_body, strict=True):
                np.dot(h, w, out=body)
                buf[-1] = scale
                np.maximum(buf, 0.0, out=buf)
                h, w = buf, nxt
            np.dot(h, w, out=logits)
            values = logits.tolist()
        inv = 1.0 / scale
        top = max(values)
        e = [math.exp((v - top) * inv) for v in values]
        total = sum(e)
        probs = [v / total for v in e]  # each <= 1 exactly: e_i <= total
        conf = max(probs)
        best = probs.index(conf)
        label = self.labels[best] if conf >= threshold else GestureLabel.NONE
        return Prediction(label, conf, dict(zip(self.labels, probs, strict=True)))

    def predict_batch(self, landmarks_px: np.ndarray, handedness: Handedness | str | np.ndarray = Handedness.UNKNOWN,
                      threshold: float = 0.0) -> list[GestureLabel]:
        p = self.probabilities(features(landmarks_px, handedness))
        return self.decide_batch(p, threshold)

    def decide_batch(self, p: np.ndarray, threshold: float = 0.0) -> list[GestureLabel]:
        best = p.argmax(axis=1)
        conf = p[np.arange(len(p)), best]
        return [self.labels[b] if c >= threshold else GestureLabel.NONE for b, c in zip(best, conf, strict=True)]


class GestureCore:
    """Hand -> Gesture, with the confidence threshold below which the verdict is `none`."""

    STAGE = Service.GESTURE

    def __init__(self, classifier: Classifier, threshold: float = DEFAULT_THRESHOLD):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold {threshold} outside [0, 1]")
        self.classifier = classifier
        self.threshold = threshold
        self.seq = 0
        self.last_infer_s = 0.0

    def on_hand(self, hand: Hand, now: float | None = None) -> Gesture:
        self.seq += 1
        header = hand.header.stamped(self.STAGE, self.seq, now)
        if not hand.detected or hand.landmarks_px is None:
            return Gesture(header=header, label=GestureLabel.NONE, confidence=0.0, probabilities={},
                           hand_detected=False, handedness=hand.handedness)
        px = hand.landmarks_px.numpy()
        if not np.all(np.isfinite(px)):
            return Gesture(header=header, label=GestureLabel.NONE, confidence=0.0, probabilities={},
                           hand_detected=True, handedness=hand.handedness)
        t = time.perf_counter()
        pred = self.classifier.predict(px, hand.handedness, self.threshold)
        self.last_infer_s = time.perf_counter() - t
        header = hand.header.stamped(self.STAGE, self.seq, now)
        return Gesture(header=header, label=pred.label, confidence=pred.confidence, probabilities=pred.probabilities,
                       hand_detected=True, handedness=hand.handedness)
