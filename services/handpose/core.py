"""The pure core of handpose: operator choice, depth, deprojection, the palm frame and the `Hand` message.

No zenoh, cv2 or mediapipe here: everything works on numpy arrays and the typed messages, so the unit tests
exercise it directly. Frames: the camera frame is x right, y down, z forward (metres); pixels are u right, v down.

Palm frame (docs/design.md, Gestures): A = wrist, B = index MCP, C = pinky MCP, M = (A + B + C) / 3.
X = unit(AM) points from the wrist to the knuckles; Z = unit(AC x AB) is the palm normal, which for a right hand
points out of the back of the hand; for a left hand Z is negated (the mirror), so that Z is always the back of
the hand and both hands held the same way give the same rotation. Y = Z x X completes a right-handed frame.
R = [X Y Z] (columns) maps palm-frame vectors into the camera frame; roll, pitch and yaw are R's Z-Y-X angles
(`common.geometry.rpy_to_matrix`), the quaternion comes from the robust `matrix_to_quaternion`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from common.geometry import matrix_to_quaternion, matrix_to_rpy
from common.keys import Service
from common.messages import (
    NUM_LANDMARKS,
    Array,
    DepthSource,
    Hand,
    Handedness,
    HandLandmark,
    Header,
    Intrinsics,
    PalmPose,
)

STAGE = Service.HANDPOSE
A_IDX, B_IDX, C_IDX = HandLandmark.WRIST, HandLandmark.INDEX_MCP, HandLandmark.PINKY_MCP
PALM_IDX = (HandLandmark.WRIST, HandLandmark.THUMB_CMC, HandLandmark.INDEX_MCP, HandLandmark.MIDDLE_MCP,
            HandLandmark.RING_MCP, HandLandmark.PINKY_MCP)
MIN_SEGMENT_M = 0.005  # palm points closer than this are one point, whatever the noise
MIN_SIN_ANGLE = math.sin(math.radians(5.0))  # A, B, C within 5 degrees of a line: no plane to speak of
DEFAULT_PALM_LENGTH_M = 0.095  # wrist to middle-finger MCP of an adult hand; calibrate per operator
DEFAULT_DEPTH_RADIUS_PX = 2  # a 5x5 window: a landmark's depth survives a hole or an edge pixel under it
DEFAULT_MIN_CONFIDENCE = 0.5  # MediaPipe's own default for its palm detection, presence and tracking thresholds
# Palm detection and hand presence of the service and `hand detect` (the gesture tools' photo evaluation asks for
# less: tools/gesture.py). At 0.2 the service tracks hands half out of the frame and extrapolates their landmarks
# beyond the image.
DETECTION_CONFIDENCE = DEFAULT_MIN_CONFIDENCE


@dataclass(frozen=True)
class HandDetection:
    """One hand as the landmarker saw it in one image.

    handedness: the subject's anatomical hand, for a NON-mirrored camera image (see `services.handpose`).
    landmarks_px: float32 (21, 2) pixels (u right, v down) of the given image; landmarks_norm: float32 (21, 3)
    MediaPipe's normalised image landmarks (x, y in [0, 1] of width/height, z relative depth); world_m: float32
    (21, 3) MediaPipe's metric world landmarks (origin near the hand's centre, axes like the camera's).
    """

    handedness: Handedness
    score: float
    landmarks_px: np.ndarray
    landmarks_norm: np.ndarray
    world_m: np.ndarray

    def bbox_area(self) -> float:
        lo, hi = self.landmarks_px.min(axis=0), self.landmarks_px.max(axis=0)
        return float(np.prod(np.maximum(hi - lo, 0.0)))


class Backend(enum.StrEnum):
    """What runs the hand models: LiteRT on every core (services.handpose.litert), or MediaPipe Tasks itself."""

    LITERT = "litert"
    TASKS = "tasks"


class LandmarkModel(enum.StrEnum):
    """Which landmark model of the cache a service loads when no bundle is named (`omnirace models fetch`)."""

    FULL = "full"  # the accurate one, the default
    LITE = "lite"  # about half the time per frame, a little less accurate (`omnirace models fetch --lite`)


class OperatorHand(enum.StrEnum):
    """Which of several detected hands is the operator's."""

    RIGHT = "right"
    LEFT = "left"
    LARGEST = "largest"
    MOST_CONFIDENT = "most_confident"


def select_operator(detections: list[HandDetection], choice: OperatorHand) -> HandDetection | None:
    """The operator's hand, or None. RIGHT/LEFT pick the most confident hand of that side and nothing else."""
    if not detections:
        return None
    if choice is OperatorHand.MOST_CONFIDENT:
        return max(detections, key=lambda d: d.score)
    if choice is OperatorHand.LARGEST:
        return max(detections, key=lambda d: d.bbox_area())
    want = Handedness.RIGHT if choice is OperatorHand.RIGHT else Handedness.LEFT
    side = [d for d in detections if d.handedness is want]
    return max(side, key=lambda d: d.score) if side else None


# ---------------------------------------------------------------------------------------------------------
# Depth and deprojection


def window_medians(depth: np.ndarray, px: np.ndarray, radius: int = DEFAULT_DEPTH_RADIUS_PX) -> np.ndarray:
    """Per pixel (N, 2): the median of the non-zero depth values in its (2r+1)^2 window; 0 where there are none.

    A window is clipped at the image border; a pixel outside the image (or not finite) has no depth. Vectorised:
    this runs for 21 landmarks on every frame.
    """
    h, w = depth.shape
    p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
    finite = np.isfinite(p).all(axis=1)
    iu = np.where(finite, np.round(np.where(finite, p[:, 0], -1)), -1).astype(np.int64)
    iv = np.where(finite, np.round(np.where(finite, p[:, 1], -1)), -1).astype(np.int64)
    inside = finite & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    off = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(off, off)
    uu = iu[:, None] + du.ravel()[None, :]
    vv = iv[:, None] + dv.ravel()[None, :]
    ok = inside[:, None] & (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    vals = np.where(ok, depth[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)], 0).astype(np.float64)
    n = (vals > 0).sum(axis=1)
    vals[vals <= 0] = np.inf  # unknown depth sorts last and is never a median
    vals.sort(axis=1)
    rows = np.arange(len(vals))
    lo = vals[rows, np.maximum(n - 1, 0) // 2]
    hi = vals[rows, np.maximum(n, 1) // 2 - (n == 0)]
    return np.where(n > 0, (lo + hi) / 2.0, 0.0)


def depth_at(depth: np.ndarray, u: float, v: float, radius: int = DEFAULT_DEPTH_RADIUS_PX) -> float:
    """Median of the non-zero depth values (depth units) in the window around pixel (u, v); 0 when none."""
    return float(window_medians(depth, np.array([[u, v]]), radius)[0])


def landmark_depths(depth: np.ndarray, px: np.ndarray, depth_scale: float,
                    radius: int = DEFAULT_DEPTH_RADIUS_PX) -> tuple[np.ndarray, np.ndarray]:
    """(z metres (21,), valid (21,)) from an aligned depth image; invalid landmarks have z = 0."""
    z = window_medians(depth, px, radius) * depth_scale
    valid = np.isfinite(z) & (z > 0)
    return np.where(valid, z, 0.0), valid


def deproject(px: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixels (N, 2) with depths (N,) -> camera-frame points (N, 3): x = (u - cx) z / fx, y = (v - cy) z / fy."""
    px = np.asarray(px, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (px[:, 0] - intr.cx) * z / intr.fx
    y = (px[:, 1] - intr.cy) * z / intr.fy
    return np.stack([x, y, z], axis=1)


def project(points: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Camera-frame points (N, 3) -> pixels (N, 2)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([intr.fx * p[:, 0] / p[:, 2] + intr.cx, intr.fy * p[:, 1] / p[:, 2] + intr.cy], axis=1)


def world_palm_length(world: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(world[HandLandmark.MIDDLE_MCP], np.float64) - world[HandLandmark.WRIST]))


def fit_from_palm_size(px: np.ndarray, world: np.ndarray, intr: Intrinsics,
                       palm_length_m: float = DEFAULT_PALM_LENGTH_M) -> tuple[np.ndarray | None, str]:
    """Camera-frame landmarks without a depth camera: (points (21, 3), "") or (None, reason).

    MediaPipe's world landmarks give the hand's shape and orientation in camera-aligned axes at an average
    scale; they are rescaled so that wrist-to-middle-MCP equals `palm_length_m`, then the translation T that
    best reprojects them onto the detected pixels is solved in closed form (pinhole, linear least squares):
    (u - cx)(Z + Tz) = fx (X + Tx) and likewise for v. The apparent palm size thus sets the distance, with the
    foreshortening of a tilted palm accounted for by the 3D shape.
    """
    px = np.asarray(px, dtype=np.float64)
    w = np.asarray(world, dtype=np.float64)
    if px.shape != (NUM_LANDMARKS, 2) or w.shape != (NUM_LANDMARKS, 3):
        return None, "landmark arrays of the wrong shape"
    if not (np.isfinite(px).all() and np.isfinite(w).all()):
        return None, "non-finite landmarks"
    length = world_palm_length(w)
    if not length > 1e-4:
        return None, "world landmarks have no palm length"
    pts = (w - w[HandLandmark.WRIST]) * (palm_length_m / length)
    du, dv = px[:, 0] - intr.cx, px[:, 1] - intr.cy
    n = len(pts)
    a = np.zeros((2 * n, 3))
    b = np.zeros(2 * n)
    a[:n, 0], a[:n, 2], b[:n] = intr.fx, -du, du * pts[:, 2] - intr.fx * pts[:, 0]
    a[n:, 1], a[n:, 2], b[n:] = intr.fy, -dv, dv * pts[:, 2] - intr.fy * pts[:, 1]
    t, *_ = np.linalg.lstsq(a, b, rcond=None)
    out = pts + t
    if not np.isfinite(out).all() or (out[:, 2] <= 0.01).any():
        return None, "palm-size fit puts the hand behind the camera"
    return out, ""


# ---------------------------------------------------------------------------------------------------------
# Palm pose


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~0.1 ms in argument handling; this runs twice per frame
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def palm_rotation(a: np.ndarray, b: np.ndarray, c: np.ndarray, handedness: Handedness) -> tuple[np.ndarray | None, str]:
    """The palm frame R = [X Y Z] from wrist, index MCP and pinky MCP, or (None, reason) for degenerate input."""
    pts = np.array([a, b, c], dtype=np.float64)
    if pts.shape != (3, 3) or not np.isfinite(pts).all():
        return None, "non-finite palm points"
    ab, ac = pts[1] - pts[0], pts[2] - pts[0]
    lab, lac = float(np.linalg.norm(ab)), float(np.linalg.norm(ac))
    if lab < MIN_SEGMENT_M or lac < MIN_SEGMENT_M or np.linalg.norm(pts[1] - pts[2]) < MIN_SEGMENT_M:
        return None, "palm points coincide"
    normal = _cross(ac, ab)
    if np.linalg.norm(normal) < MIN_SIN_ANGLE * lab * lac:
        return None, "palm points are collinear"
    z = normal / np.linalg.norm(normal)
    if handedness is Handedness.LEFT:
        z = -z  # the mirror: Z is the back of the hand for both hands
    am = pts.mean(axis=0) - pts[0]
    am = am - np.dot(am, z) * z  # re-orthogonalise against the normal
    x = am / np.linalg.norm(am)
    y = _cross(z, x)
    r = np.column_stack([x, y, z])
    if not (np.abs(r.T @ r - np.eye(3)).max() < 1e-6 and abs(np.linalg.det(r) - 1.0) < 1e-6):
        return None, "palm frame is not a rotation"
    return r, ""


def invalid_pose(reason: str) -> PalmPose:
    return PalmPose(valid=False, reason=reason)


def pose_from_points(points_m: np.ndarray, valid: np.ndarray, handedness: Handedness) -> PalmPose:
    """The 6-DoF palm pose from camera-frame landmarks (21, 3) and their validity; never NaN, never raises."""
    pts = np.asarray(points_m, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    if pts.shape != (NUM_LANDMARKS, 3) or ok.shape != (NUM_LANDMARKS,):
        return invalid_pose("landmark arrays of the wrong shape")
    missing = [HandLandmark(i).name.lower() for i in (A_IDX, B_IDX, C_IDX) if not ok[i]]
    if missing:
        return invalid_pose("no depth at " + ", ".join(missing))
    a, b, c = pts[A_IDX], pts[B_IDX], pts[C_IDX]
    if not np.isfinite([a, b, c]).all():
        return invalid_pose("non-finite palm points")
    if min(a[2], b[2], c[2]) <= 0:
        return invalid_pose("zero or negative depth at a palm point")
    r, reason = palm_rotation(a, b, c, handedness)
    if r is None:
        return invalid_pose(reason)
    q = matrix_to_quaternion(r)
    roll, pitch, yaw = matrix_to_rpy(r)
    m = (a + b + c) / 3.0
    values = [*q, roll, pitch, yaw, *m]
    if not all(map(math.isfinite, values)):
        return invalid_pose("pose is not finite")
    return PalmPose(valid=True, quaternion=[float(v) for v in q], roll=roll, pitch=pitch, yaw=yaw,
                    position=[float(v) for v in m])


@dataclass(frozen=True)
class Metric:
    """Where a detection's landmarks are in metres, and how that was found."""

    points_m: np.ndarray  # (21, 3) camera frame; zeros where not valid
    valid: np.ndarray  # (21,) bool
    source: DepthSource
    reason: str = ""  # why nothing metric could be found


def metric_landmarks(det: HandDetection, intr: Intrinsics | None, depth: np.ndarray | None, depth_scale: float,
                     palm_length_m: float = DEFAULT_PALM_LENGTH_M, depth_radius: int = DEFAULT_DEPTH_RADIUS_PX) -> Metric:
    """Metric landmarks from the aligned depth when it covers the palm points, else from the palm size."""
    none = Metric(np.zeros((NUM_LANDMARKS, 3)), np.zeros(NUM_LANDMARKS, dtype=bool), DepthSource.NONE)
    if intr is None:
        return Metric(none.points_m, none.valid, DepthSource.NONE, "frame has no intrinsics")
    if depth is not None:
        z, valid = landmark_depths(depth, det.landmarks_px, depth_scale, depth_radius)
        if valid[[A_IDX, B_IDX, C_IDX]].all():
            pts = deproject(det.landmarks_px, z, intr)
            return Metric(np.where(valid[:, None], pts, 0.0), valid, DepthSource.DEPTH)
    pts, reason = fit_from_palm_size(det.landmarks_px, det.world_m, intr, palm_length_m)
    if pts is None:
        return Metric(none.points_m, none.valid, DepthSource.NONE, reason)
    return Metric(pts, np.ones(NUM_LANDMARKS, dtype=bool), DepthSource.PALM_SIZE)


def build_hand(header: Header, seq: int, width: int, height: int, det: HandDetection | None,
               metric: Metric | None = None, now: float | None = None) -> Hand:
    """The `Hand` message for one frame: `det` None means no operator hand was found.

    The stage stamp is taken when the message is complete (the pose included), so that the next hop's figure
    is the bus's and not handpose's own work."""
    if det is None:
        return Hand(header=header.stamped(STAGE, seq, now), detected=False, image_width=width, image_height=height)
    px = np.asarray(det.landmarks_px, dtype=np.float32)
    if metric is None or metric.source is DepthSource.NONE:
        pose = invalid_pose(metric.reason if metric is not None and metric.reason else "no metric landmarks")
        return Hand(header=header.stamped(STAGE, seq, now), detected=True, handedness=det.handedness,
                    score=det.score, image_width=width, image_height=height, landmarks_px=Array.of(px),
                    depth_source=DepthSource.NONE, pose=pose)
    pose = pose_from_points(metric.points_m, metric.valid, det.handedness)
    pts = np.where(metric.valid[:, None], metric.points_m, 0.0).astype(np.float32)
    h = header.stamped(STAGE, seq, now)
    return Hand(header=h, detected=True, handedness=det.handedness, score=det.score, image_width=width,
                image_height=height, landmarks_px=Array.of(px), landmarks_m=Array.of(pts),
                valid=Array.of(metric.valid.astype(np.bool_)), depth_source=metric.source, pose=pose)
