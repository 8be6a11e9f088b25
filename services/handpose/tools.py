"""`omnirace hand detect IMAGE... [--annotate DIR]`: check a camera set-up on still images.

Prints one JSON object per image (the operator's hand at the top level, every hand under "hands") and,
with --annotate, writes DIR/<image stem>.png with the landmarks, the bones and the palm axes drawn on it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import msgspec
import numpy as np

from common.geometry import quaternion_to_matrix
from common.messages import HandLandmark as L
from common.messages import Intrinsics
from services.handpose.core import (
    DEFAULT_PALM_LENGTH_M,
    DETECTION_CONFIDENCE,
    HandDetection,
    OperatorHand,
    metric_landmarks,
    pose_from_points,
    project,
    select_operator,
)
from services.handpose.landmarker import Landmarker
from services.handpose.models import ModelMissingError, resolve_model_path

BONES = [(L.WRIST, L.THUMB_CMC), (L.THUMB_CMC, L.THUMB_MCP), (L.THUMB_MCP, L.THUMB_IP), (L.THUMB_IP, L.THUMB_TIP),
         (L.WRIST, L.INDEX_MCP), (L.INDEX_MCP, L.MIDDLE_MCP), (L.MIDDLE_MCP, L.RING_MCP), (L.RING_MCP, L.PINKY_MCP),
         (L.WRIST, L.PINKY_MCP)]
for _base in (L.INDEX_MCP, L.MIDDLE_MCP, L.RING_MCP, L.PINKY_MCP):
    BONES += [(L(_base + j), L(_base + j + 1)) for j in range(3)]
AXIS_COLOURS = ((0, 0, 255), (0, 200, 0), (255, 0, 0))  # X red, Y green, Z blue (BGR)


def _r(a: np.ndarray) -> list:
    return np.round(np.asarray(a, dtype=np.float64), 4).tolist()


def describe_hand(det: HandDetection, intr: Intrinsics, palm_length_m: float) -> dict[str, Any]:
    m = metric_landmarks(det, intr, None, 0.001, palm_length_m)
    pose = pose_from_points(m.points_m, m.valid, det.handedness) if m.source.value != "none" else None
    return {
        "handedness": det.handedness.value,
        "score": round(det.score, 4),
        # wrist to farthest landmark: the size the gesture classifier needs (`omnirace gesture classify` says
        # when a hand is too small to classify)
        "span_px": round(float(np.sqrt(((det.landmarks_px - det.landmarks_px[0]) ** 2).sum(axis=1)).max()), 1),
        "landmarks_px": _r(det.landmarks_px),
        "landmarks_m": _r(m.points_m) if m.valid.any() else None,
        "depth_source": m.source.value,
        "pose": msgspec.to_builtins(pose) if pose is not None else {"valid": False, "reason": m.reason},
    }


def annotate(img: np.ndarray, dets: list[HandDetection], rows: list[dict[str, Any]], intr: Intrinsics) -> np.ndarray:
    out = img.copy()
    h, w = out.shape[:2]
    thick = max(1, round(min(h, w) / 250))
    for det, row in zip(dets, rows, strict=True):
        px = det.landmarks_px
        for a, b in BONES:
            cv2.line(out, tuple(map(int, px[a])), tuple(map(int, px[b])), (255, 255, 255), thick, cv2.LINE_AA)
        for i, p in enumerate(px):
            colour = (0, 0, 255) if i in (L.WRIST, L.INDEX_MCP, L.PINKY_MCP) else (0, 255, 255)
            cv2.circle(out, tuple(map(int, p)), thick + 2, colour, -1, cv2.LINE_AA)
        pose = row["pose"]
        if pose.get("valid"):
            r = quaternion_to_matrix(np.array(pose["quaternion"]))
            m = np.array(pose["position"])
            length = 0.6 * float(np.linalg.norm(np.array(row["landmarks_m"][L.MIDDLE_MCP]) - row["landmarks_m"][L.WRIST]))
            ends = project(np.array([m, *(m + length * r[:, k] for k in range(3))]), intr)
            for k in range(3):
                cv2.arrowedLine(out, tuple(map(int, ends[0])), tuple(map(int, ends[k + 1])), AXIS_COLOURS[k],
                                thick + 1, cv2.LINE_AA, tipLength=0.2)
        label = f"{row['handedness']} {row['score']:.2f}"
        org = (int(px[:, 0].min()), max(12, int(px[:, 1].min()) - 6))
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thick + 0.2, (0, 255, 0), thick, cv2.LINE_AA)
    return out


def detect_main(args: argparse.Namespace) -> int:
    try:
        model = resolve_model_path(args.hand_model)
    except ModelMissingError as e:
        print(f"omnirace hand detect: {e}", file=sys.stderr)
        return 1
    if args.annotate is not None:
        args.annotate.mkdir(parents=True, exist_ok=True)
    failures = 0
    try:
        landmarker = Landmarker(model, video=False, num_hands=args.num_hands, min_detection_confidence=args.min_detection,
                                min_presence_confidence=args.min_detection)
    except RuntimeError as e:  # MediaPipe's word for a file that is not a model bundle
        print(f"omnirace hand detect: {model}: not a hand landmarker model ({e})", file=sys.stderr)
        return 1
    with landmarker as lm:
        for path in args.images:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                failures += 1
                print(json.dumps({"image": str(path), "error": "not a readable image"}), flush=True)
                continue
            h, w = img.shape[:2]
            intr = Intrinsics.from_fov(w, h, args.hfov_deg)
            dets = lm.detect(img)
            rows = [describe_hand(d, intr, args.palm_length_m) for d in dets]
            op = select_operator(dets, args.operator_hand)
            top: dict[str, Any] = {"image": str(path), "width": w, "height": h, "detected": op is not None}
            if op is not None:
                top.update(rows[dets.index(op)])
            top["hands"] = rows
            print(json.dumps(top), flush=True)
            if args.annotate is not None:
                out = args.annotate / (path.stem + ".png")
                if not cv2.imwrite(str(out), annotate(img, dets, rows, intr)):
                    failures += 1
                    print(f"omnirace hand detect: cannot write {out}", file=sys.stderr)
    return 1 if failures else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="omnirace hand", description="Hand detection tools (MediaPipe, IMAGE mode).")
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("detect", help="detect hands in images: one JSON object per image on stdout",
                       description="Detect hands in still images and print one JSON object per image: detected, "
                                   "handedness, score, landmarks (pixels, and metres from the palm size), pose; "
                                   "every hand under 'hands'. Exit 1 if an image could not be read.")
    d.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    d.add_argument("--annotate", type=Path, metavar="DIR", help="write DIR/<stem>.png with landmarks and palm axes")
    d.add_argument("--hand-model", type=Path, metavar="PATH", help="hand_landmarker.task (default: the cache)")
    d.add_argument("--num-hands", type=int, default=2, help="hands to look for (default 2)")
    d.add_argument("--min-detection", type=float, default=DETECTION_CONFIDENCE,
                   help="MediaPipe palm detection and hand presence threshold, 0..1 (default "
                        f"{DETECTION_CONFIDENCE}, the handpose service's and every gesture tool's)")
    d.add_argument("--operator-hand", type=OperatorHand, default=OperatorHand.MOST_CONFIDENT,
                   choices=list(OperatorHand), help="which hand goes to the top level (default most_confident)")
    d.add_argument("--hfov-deg", type=float, default=60.0, help="camera horizontal field of view (default 60)")
    d.add_argument("--palm-length-m", type=float, default=DEFAULT_PALM_LENGTH_M,
                   help=f"wrist to middle knuckle, metres (default {DEFAULT_PALM_LENGTH_M})")
    args = p.parse_args(argv)
    if not 1 <= args.num_hands <= 8:
        p.error("--num-hands must be between 1 and 8")
    if not 0.0 <= args.min_detection <= 1.0:
        p.error("--min-detection must be between 0 and 1")
    return detect_main(args)
