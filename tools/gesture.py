"""`omnirace gesture synth|train|eval|record|classify`: the gesture model's command-line tools.

Each prints its results on stdout (progress and diagnostics on stderr) and returns an exit code; bad input is one
clear line naming the file and the line, exit code 2.
"""

from __future__ import annotations

import enum
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.bus import BusConfig
from common.config import ConfigError, option
from common.messages import GestureLabel, Handedness
from services.gesture.core import DEFAULT_WEIGHTS, LABELS, MODEL_DIR, Classifier, ModelError
from services.gesture.datasets import (
    DataError,
    canonical_right,
    keypoint_rows_to_px,
    parse_label_map,
    read_keypoint_csv,
    read_omnirace_csv,
    write_omnirace_rows,
)
from tools.options import parse

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".webp"}
COMMAND_GESTURES = (GestureLabel.OKAY, GestureLabel.ROCK, GestureLabel.THUMBS_UP)  # start or confirm commands
# MediaPipe's palm detector and hand-presence thresholds for still photos. A photo is seen once, with no tracking
# to fall back on, and its hand may fill the frame or be cut by its border: at the landmarker's 0.5 default some
# photos of plain hands find none (the `four` photo of ../shared/data/hands is found from 0.2 on).
PHOTO_MIN_CONFIDENCE = 0.2


def out(line: str = "") -> None:
    sys.stdout.write(line + "\n")


def err(line: str) -> None:
    sys.stderr.write(line + "\n")


MODEL_HELP = "gesture weights (.npz)"
HAND_MODEL_HELP = "MediaPipe hand_landmarker.task (none = $OMNIRACE_HAND_MODEL or the `omnirace models fetch` cache)"
MIN_DETECTION_HELP = "MediaPipe hand detection and presence confidence for photos, 0..1"


def _check_unit(flag: str, v: float) -> None:
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{flag} {v} outside 0..1")


def _guard(fn: Callable[[Any], int]) -> Callable[[Any], int]:
    def run(ns: Any) -> int:
        try:
            return fn(ns)
        except (DataError, ModelError) as e:
            err(f"error: {e}")
            return 2
        except KeyboardInterrupt:
            return 130

    return run


# ---------------------------------------------------------------------------------------------------------
# synth


@dataclass(frozen=True)
class SynthConfig:
    out: Path = option(help="output folder")
    n: int = option(9000, "about how many hands in all")
    seed: int = option(0, "random seed")
    no_noise: bool = option(False, "exact projections, no landmark noise")

    def validate(self) -> None:
        if self.n < 1:
            raise ConfigError("--n must be at least 1")


def synth(argv: list[str]) -> int:
    _p, ns = parse(SynthConfig, "gesture synth", argv, "Write synthetic hands (parametric 3-D hand model, posed, "
                   "projected, with MediaPipe-like noise) as omnirace-csv: DIR/gesture_<label>.csv, 21 cells '[x y]' "
                   "in pixels per row, left hands mirrored to right.")
    from services.gesture import handmodel

    data = handmodel.synthesize_dataset(ns.n, np.random.default_rng(ns.seed), noise=not ns.no_noise)
    left = data["handedness"] == Handedness.LEFT.value
    px = canonical_right(data["px"].astype(np.float64), False)
    px[left] = canonical_right(px[left], True)
    ns.out.mkdir(parents=True, exist_ok=True)
    for lab in LABELS:
        f = ns.out / f"gesture_{lab.value}.csv"
        if f.exists():
            f.unlink()
    for lab in LABELS:
        m = data["label"] == lab.value
        if m.any():
            path = write_omnirace_rows(ns.out, lab, px[m])
            out(f"{path}: {int(m.sum())} hands")
    return 0


# ---------------------------------------------------------------------------------------------------------
# train


@dataclass(frozen=True)
class GestureTrainConfig:
    n: int = option(120_000, "synthetic hands to generate")
    extra: tuple[Path, ...] = option((), "folders of recorded omnirace-csv rows to add, e.g. from `gesture record`")
    epochs: int = option(40, "training epochs")
    hidden: tuple[int, ...] = option((128, 64), "hidden layer sizes")
    seed: int = option(0, "random seed")
    out: Path = option(MODEL_DIR, "output folder")
    eval_keypoints: Path | None = option(None, "after training, measure on this keypoint-csv file/folder (never "
                                               "trained on) for the model card")
    eval_images: Path | None = option(None, "after training, measure photo -> MediaPipe -> classifier on this "
                                            "folder of label folders")
    hand_model: Path | None = option(None, HAND_MODEL_HELP)
    min_detection: float = option(PHOTO_MIN_CONFIDENCE, MIN_DETECTION_HELP)

    def validate(self) -> None:
        if self.n < 1000 or self.epochs < 1 or not self.hidden:
            raise ConfigError("--n >= 1000, --epochs >= 1 and at least one hidden layer")
        _check_unit("--min-detection", self.min_detection)


def train(argv: list[str]) -> int:
    _p, ns = parse(GestureTrainConfig, "gesture train", argv, "Train the gesture MLP on synthetic hands (and your own "
                   "recorded rows), then save weights, training curves, confusion matrix and model card.")
    return _guard(lambda _ns: _train(ns, ns.hidden))(ns)


def _train(ns: GestureTrainConfig, hidden: tuple[int, ...]) -> int:
    from services.gesture.train import TrainConfig, save_artefacts
    from services.gesture.train import train as run_training

    for folder in ns.extra:
        read_omnirace_csv(folder)  # fail before training, not after
    cfg = TrainConfig(n_synthetic=ns.n, hidden=hidden, epochs=ns.epochs, seed=ns.seed, extra=list(ns.extra))
    res = run_training(cfg)
    sections = ""
    ns.out.mkdir(parents=True, exist_ok=True)
    if ns.eval_keypoints is not None:
        rep = evaluate_keypoints(res.classifier, ns.eval_keypoints, parse_label_map(None))
        sections += "\n" + rep.markdown(f"Real MediaPipe keypoints ({ns.eval_keypoints.name}, mapped; never trained on)")
        from services.gesture.train import plot_confusion

        plot_confusion(rep.confusion, LABELS, ns.out / "confusion_keypoints.png", "real keypoints (mapped)")
    if ns.eval_images is not None:
        rep = evaluate_images(res.classifier, ns.eval_images, ns.hand_model, 0.0, min_detection=ns.min_detection)
        sections += "\n" + rep.markdown(f"Photos end to end ({ns.eval_images.name}: photo → MediaPipe → classifier)")
    weights = save_artefacts(res, cfg, ns.out, sections)
    size = weights.stat().st_size
    out(f"weights: {weights} ({size / 1024:.1f} KiB), layers {res.classifier.layer_sizes}, {res.seconds:.0f} s")
    out(f"synthetic validation accuracy: {np.trace(res.confusion) / res.confusion.sum() * 100:.2f} %")
    return 0


# ---------------------------------------------------------------------------------------------------------
# eval


class Report:
    """Per-class accuracy and a confusion matrix over LABELS (rows truth, columns prediction)."""

    def __init__(self, truth: list[GestureLabel], pred: list[GestureLabel], missed: int = 0):
        idx = {lab: i for i, lab in enumerate(LABELS)}
        self.confusion = np.zeros((len(LABELS), len(LABELS)), dtype=np.int64)
        for t, q in zip(truth, pred, strict=True):
            self.confusion[idx[t], idx[q]] += 1
        self.truth = truth
        self.pred = pred
        self.missed = missed  # scored samples without a prediction (no hand detected): counted as wrong

    @property
    def total(self) -> int:
        return len(self.truth) + self.missed

    @property
    def correct(self) -> int:
        return int(np.trace(self.confusion))

    @property
    def accuracy(self) -> float:
        return self.correct / max(1, self.total)

    def present(self) -> list[int]:
        return [i for i in range(len(LABELS)) if self.confusion[i].sum() or self.confusion[:, i].sum()]

    def lines(self) -> list[str]:
        rows = []
        rows.append("per-class accuracy:")
        for i, lab in enumerate(LABELS):
            n = int(self.confusion[i].sum())
            if n:
                rows.append(f"  {lab.value:<10} {self.confusion[i, i] / n * 100:6.2f} %  ({self.confusion[i, i]}/{n})")
        keep = self.present()
        rows.append("confusion matrix (rows: true, columns: predicted):")
        head = " " * 12 + "".join(f"{LABELS[j].value[:9]:>10}" for j in keep)
        rows.append(head)
        for i in keep:
            if self.confusion[i].sum():
                rows.append(f"  {LABELS[i].value:<10}" + "".join(f"{self.confusion[i, j]:>10}" for j in keep))
        return rows

    def markdown(self, title: str) -> str:
        lines = [f"## {title}", "", "| class | accuracy |", "|---|---|"]
        for i, lab in enumerate(LABELS):
            n = int(self.confusion[i].sum())
            if n:
                lines.append(f"| {lab.value} | {self.confusion[i, i] / n * 100:.1f} % ({self.confusion[i, i]}/{n}) |")
        extra = f", {self.missed} without a detected hand counted as wrong" if self.missed else ""
        lines.append(f"| **overall** | **{self.accuracy * 100:.2f} %** ({self.correct}/{self.total}{extra}) |")
        return "\n".join(lines) + "\n"


def evaluate_keypoints(clf: Classifier, path: Path, mapping: dict, threshold: float = 0.0,
                       per_file: Callable[[str, Report], None] | None = None) -> Report:
    sets = read_keypoint_csv(path, mapping)
    truth: list[GestureLabel] = []
    pred: list[GestureLabel] = []
    for name, rows in sets.items():
        assert rows.features is not None
        # keypoint rows do not say which hand: unknown, not mirrored (the model is trained on both)
        p = clf.predict_batch(keypoint_rows_to_px(rows.features), Handedness.UNKNOWN, threshold)
        if per_file is not None:
            per_file(name, Report(rows.labels, p))
        truth += rows.labels
        pred += p
    return Report(truth, pred)


def evaluate_omnirace(clf: Classifier, folder: Path, threshold: float = 0.0) -> Report:
    rows = read_omnirace_csv(folder)
    assert rows.px is not None
    return Report(rows.labels, clf.predict_batch(rows.px, Handedness.UNKNOWN, threshold))


def image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def evaluate_images(clf: Classifier, folder: Path, hand_model: Path | None, threshold: float,
                    detail: Callable[[str], None] | None = None,
                    min_detection: float = PHOTO_MIN_CONFIDENCE) -> ImageReport:
    """Photos in label folders (one..thumbs_up, none; other folders such as `unscored` are skipped)."""
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder of label folders")
    scored = []
    for sub in sorted(folder.iterdir()):
        if sub.is_dir() and sub.name in GestureLabel.__members__.values():
            scored += [(GestureLabel(sub.name), p) for p in image_files(sub)]
    if not scored:
        raise DataError(f"{folder}: no images in label folders ({', '.join(g.value for g in GestureLabel)})")
    truth, pred = [], []
    missed = 0
    with _landmarker(hand_model, min_detection) as lm:
        for label, path in scored:
            det = _detect_image(lm, path)
            if det is None:
                missed += 1
                if detail:
                    detail(f"  {path.parent.name}/{path.name}: no hand detected")
                continue
            pr = clf.predict(det.landmarks_px, det.handedness, threshold)
            truth.append(label)
            pred.append(pr.label)
            if detail and pr.label is not label:
                detail(f"  {path.parent.name}/{path.name}: {pr.label.value} ({pr.confidence:.2f})")
    return ImageReport(truth, pred, missed)


class ImageReport(Report):
    @property
    def none_as_command(self) -> int:
        return sum(1 for t, q in zip(self.truth, self.pred, strict=True)
                   if t is GestureLabel.NONE and q in COMMAND_GESTURES)


def _landmarker(hand_model: Path | None, min_detection: float = 0.5):
    try:
        from services.handpose.landmarker import Landmarker
        from services.handpose.models import resolve_model_path
    except ImportError as e:  # the vision extra is not installed
        raise DataError(f"photos need MediaPipe and OpenCV (pip install omnirace[vision]): {e}") from None
    try:
        path = resolve_model_path(hand_model)
    except Exception as e:  # ModelMissingError: says how to fetch it
        raise DataError(str(e)) from None
    return Landmarker(path, video=False, num_hands=1, min_detection_confidence=min_detection,
                      min_presence_confidence=min_detection)


def _detect_image(lm, path: Path):
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{path}: not a readable image")
    dets = lm.detect(bgr)
    return dets[0] if dets else None


class DataFormat(enum.StrEnum):
    OMNIRACE_CSV = "omnirace-csv"
    KEYPOINT_CSV = "keypoint-csv"
    IMAGES = "images"


@dataclass(frozen=True)
class EvalConfig:
    data: Path = option(help="the data (file or folder, see formats)")
    format: DataFormat = option(help="the data's format")
    labels: str | None = option(None, "keypoint-csv class names to labels, 'Open=five,Pointer=one,OK=okay,Close=none' "
                                      "(none = that) or a file of Name=label lines")
    threshold: float = option(0.0, "confidence below which a hand is none")
    model: Path = option(DEFAULT_WEIGHTS, MODEL_HELP)
    hand_model: Path | None = option(None, HAND_MODEL_HELP)
    min_detection: float = option(PHOTO_MIN_CONFIDENCE, MIN_DETECTION_HELP)

    def validate(self) -> None:
        _check_unit("--min-detection", self.min_detection)


def eval_(argv: list[str]) -> int:
    _p, ns = parse(EvalConfig, "gesture eval", argv,
                   "Measure the gesture model on data it never trained on: per-class accuracy, confusion matrix, "
                   "and the overall accuracy as the last line.\n"
                   "Formats: omnirace-csv (folder of gesture_<label>.csv, 21 cells '[x y]' pixels per row); "
                   "keypoint-csv (class id + 42 wrist-relative values, a <name>_labels.csv beside it; a file or a "
                   "folder of *_keypoint.csv); images (folder of label folders: photo -> MediaPipe -> classifier).",
                   raw_description=True)
    return _guard(_eval)(ns)


def _eval(ns: EvalConfig) -> int:
    clf = Classifier.load(ns.model)
    if ns.format is DataFormat.KEYPOINT_CSV:
        def per_file(name: str, rep: Report) -> None:
            out(f"{name}: {rep.accuracy * 100:.2f} % of {rep.total}")

        rep: Report = evaluate_keypoints(clf, ns.data, parse_label_map(ns.labels), ns.threshold, per_file)
    elif ns.format is DataFormat.OMNIRACE_CSV:
        rep = evaluate_omnirace(clf, ns.data, ns.threshold)
    else:
        rep = evaluate_images(clf, ns.data, ns.hand_model, ns.threshold, detail=out, min_detection=ns.min_detection)
    for line in rep.lines():
        out(line)
    if isinstance(rep, ImageReport):
        out(f"no hand detected: {rep.missed} of {rep.total} scored photos (counted as wrong)")
        out(f"detected photos correct: {rep.correct}/{len(rep.truth)}")
        out(f"none photos recognised as okay/rock/thumbs_up: {rep.none_as_command}")
    out(f"overall accuracy: {rep.accuracy * 100:.2f} % ({rep.correct}/{rep.total})")
    return 0


# ---------------------------------------------------------------------------------------------------------
# classify


@dataclass(frozen=True)
class ClassifyConfig:
    images: tuple[Path, ...] = option((), "image files")
    threshold: float = option(0.5, "confidence below which a hand is none")
    model: Path = option(DEFAULT_WEIGHTS, MODEL_HELP)
    hand_model: Path | None = option(None, HAND_MODEL_HELP)
    min_detection: float = option(PHOTO_MIN_CONFIDENCE, MIN_DETECTION_HELP)

    def validate(self) -> None:
        if not self.images:
            raise ConfigError("IMAGES: at least one image file")
        _check_unit("--min-detection", self.min_detection)


def classify(argv: list[str]) -> int:
    _p, ns = parse(ClassifyConfig, "gesture classify", argv, "Photo -> MediaPipe -> gesture classifier: one JSON "
                   "object per image (label, confidence, handedness, probabilities).", positional=("images",))
    return _guard(_classify)(ns)


def _classify(ns: ClassifyConfig) -> int:
    clf = Classifier.load(ns.model)
    code = 0
    with _landmarker(ns.hand_model, ns.min_detection) as lm:
        for path in ns.images:
            try:
                det = _detect_image(lm, path)
            except DataError as e:
                out(json.dumps({"image": str(path), "error": str(e)}))
                code = 1
                continue
            if det is None:
                out(json.dumps({"image": str(path), "hand_detected": False, "label": GestureLabel.NONE.value,
                                "confidence": 0.0}))
                continue
            pr = clf.predict(det.landmarks_px, det.handedness, ns.threshold)
            out(json.dumps({"image": str(path), "hand_detected": True, "label": pr.label.value,
                            "confidence": round(pr.confidence, 4), "handedness": det.handedness.value,
                            "hand_score": round(float(det.score), 4),
                            "probabilities": {k.value: round(v, 4) for k, v in pr.probabilities.items()}}))
    return code


# ---------------------------------------------------------------------------------------------------------
# record


@dataclass(frozen=True)
class GestureRecordConfig:
    bus: BusConfig  # the live stream's mesh
    label: GestureLabel = option(help="the gesture you show")
    out: Path = option(Path("gesture_data"), "output folder")
    video: Path | None = option(None, "read a video file instead of the live stream")
    images: Path | None = option(None, "read every image of a folder instead of the live stream")
    count: int = option(200, "stop after this many rows")
    every: int = option(1, "keep every Nth hand (consecutive frames are alike)")
    min_score: float = option(0.5, "skip hands MediaPipe is less sure of")
    timeout: float = option(0.0, "live stream: stop after this many seconds (0 = never)")
    hand_model: Path | None = option(None, HAND_MODEL_HELP)

    def validate(self) -> None:
        if self.count < 1 or self.every < 1:
            raise ConfigError("--count and --every must be at least 1")
        if self.video is not None and self.images is not None:
            raise ConfigError("--video and --images: one source at a time")


def record(argv: list[str]) -> int:
    _p, ns = parse(GestureRecordConfig, "gesture record", argv, "Record your own rows for one gesture, from the live "
                   "`hand` stream, a video or a folder of images, into OUT/gesture_<label>.csv (omnirace-csv, left "
                   "hands mirrored to right); retrain with `gesture train --extra OUT`.")
    return _guard(_record)(ns)


def _record(ns: GestureRecordConfig) -> int:
    label = GestureLabel(ns.label)
    kept = 0
    seen = 0
    path = ns.out / f"gesture_{label.value}.csv"

    def take(px: np.ndarray, hand: Handedness, score: float) -> bool:
        nonlocal kept, seen
        if score < ns.min_score or not np.all(np.isfinite(px)):
            return False
        seen += 1
        if (seen - 1) % ns.every:
            return False
        write_omnirace_rows(ns.out, label, canonical_right(px, hand is Handedness.LEFT)[None])
        kept += 1
        err(f"\r{kept}/{ns.count} rows -> {path}")
        return kept >= ns.count

    if ns.images is not None or ns.video is not None:
        with _landmarker(ns.hand_model) as lm:
            for bgr in _frames(ns):
                dets = lm.detect(bgr)
                if dets and take(dets[0].landmarks_px, dets[0].handedness, dets[0].score):
                    break
    else:
        _record_live(ns, take)
    out(f"{path}: {kept} rows added")
    return 0


def _frames(ns: GestureRecordConfig) -> Iterator[np.ndarray]:
    import cv2

    if ns.images is not None:
        files = image_files(ns.images)
        if not files:
            raise DataError(f"{ns.images}: no images")
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                err(f"{f}: not a readable image, skipped")
                continue
            yield img
        return
    cap = cv2.VideoCapture(str(ns.video))
    if not cap.isOpened():
        raise DataError(f"{ns.video}: cannot open the video")
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                return
            yield img
    finally:
        cap.release()


def _record_live(ns: GestureRecordConfig, take: Callable[[np.ndarray, Handedness, float], bool]) -> None:
    from common.bus import Bus, tool_session
    from common.keys import Stream

    cfg = ns.bus
    done = threading.Event()

    def on_hand(hand) -> None:
        if done.is_set() or not hand.detected or hand.landmarks_px is None:
            return
        if take(hand.landmarks_px.numpy(), hand.handedness, hand.score):
            done.set()

    err(f"recording '{ns.label}' from {cfg.keys.stream(Stream.HAND)}; show the gesture to the camera (Ctrl-C stops)")
    with tool_session(cfg) as session:
        bus = Bus(session, cfg)
        bus.subscribe(Stream.HAND, on_hand)
        deadline = time.monotonic() + ns.timeout if ns.timeout > 0 else None
        try:
            while not done.wait(0.2):
                if deadline is not None and time.monotonic() > deadline:
                    err("timeout")
                    break
        except KeyboardInterrupt:
            pass
        done.set()


# ---------------------------------------------------------------------------------------------------------

TOOLS: dict[str, Callable[[list[str]], int]] = {
    "synth": synth,
    "train": train,
    "eval": eval_,
    "record": record,
    "classify": classify,
}



def main(argv: list[str]) -> int:
    """`omnirace gesture TOOL ...`."""
    tool = TOOLS.get(argv[0]) if argv else None
    if tool is None:
        sys.stderr.write(f"omnirace gesture: unknown tool {argv[0] if argv else ''!r} (expected one of "
                         f"{', '.join(TOOLS)}, or flags to run the service)\n")
        return 2
    return tool(argv[1:])
