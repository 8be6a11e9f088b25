"""The pure handpose core: palm frame against known rotations, both hands, degenerate input, depth, palm size."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.geometry import quaternion_to_matrix, rot_x, rot_y, rot_z, rpy_to_matrix
from common.messages import (
    NUM_LANDMARKS,
    DepthSource,
    Hand,
    Handedness,
    HandLandmark,
    Intrinsics,
    decode,
    encode,
    new_header,
)
from services.handpose.core import (
    HandDetection,
    OperatorHand,
    build_hand,
    deproject,
    depth_at,
    fit_from_palm_size,
    landmark_depths,
    metric_landmarks,
    pose_from_points,
    project,
    select_operator,
)

W, B, C = HandLandmark.WRIST, HandLandmark.INDEX_MCP, HandLandmark.PINKY_MCP
INTR = Intrinsics(width=848, height=480, fx=610.0, fy=612.0, cx=421.0, cy=243.0)

# A right palm in its own frame (X wrist->knuckles, Z back of the hand, Y = Z x X toward the thumb): with the
# index MCP at +y and the pinky MCP at -y, symmetric, M lies on X, so the palm frame is the identity.
RIGHT_PALM = {W: (0.0, 0.0, 0.0), B: (0.09, 0.03, 0.0), C: (0.09, -0.03, 0.0)}


def hand_points(palm: dict, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    pts = np.zeros((NUM_LANDMARKS, 3))
    rng = np.random.default_rng(1)
    pts[:] = t + rng.normal(0, 0.02, (NUM_LANDMARKS, 3))  # the other landmarks do not enter the pose
    for i, p in palm.items():
        pts[i] = r @ np.array(p) + t
    return pts


def rotations() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    rs = [np.eye(3), rot_x(math.pi), rot_y(math.pi), rot_z(math.pi), rot_x(math.pi / 2), rot_y(-math.pi / 2),
          rpy_to_matrix(0.3, -0.4, 2.9), rot_z(math.pi) @ rot_x(math.pi - 1e-7)]  # trace near -1 in several forms
    for _ in range(40):
        q = rng.normal(size=4)
        rs.append(quaternion_to_matrix(q / np.linalg.norm(q)))
    return rs


ALL = np.ones(NUM_LANDMARKS, dtype=bool)


@pytest.mark.parametrize("k", range(48))
def test_right_hand_recovers_known_rotation(k: int) -> None:
    r_true = rotations()[k]
    t = np.array([0.05, -0.02, 0.6])
    pose = pose_from_points(hand_points(RIGHT_PALM, r_true, t), ALL, Handedness.RIGHT)
    assert pose.valid, pose.reason
    assert np.allclose(quaternion_to_matrix(np.array(pose.quaternion)), r_true, atol=1e-9)
    assert pose.quaternion[0] >= 0 and math.isclose(np.linalg.norm(pose.quaternion), 1.0, abs_tol=1e-12)
    assert np.allclose(rpy_to_matrix(pose.roll, pose.pitch, pose.yaw), r_true, atol=1e-6)
    m_true = r_true @ np.mean([RIGHT_PALM[i] for i in (W, B, C)], axis=0) + t
    assert np.allclose(pose.position, m_true, atol=1e-12)


@pytest.mark.parametrize("k", range(0, 48, 3))
def test_left_hand_is_the_mirror_of_the_right(k: int) -> None:
    r_true = rotations()[k]
    t = np.array([-0.04, 0.03, 0.5])
    left_palm = {i: (x, -y, z) for i, (x, y, z) in RIGHT_PALM.items()}  # thumb side is -Y for a left hand
    pose = pose_from_points(hand_points(left_palm, r_true, t), ALL, Handedness.LEFT)
    assert pose.valid and np.allclose(quaternion_to_matrix(np.array(pose.quaternion)), r_true, atol=1e-9)
    # A left hand seen in a mirror (x -> -x) is a right hand: its frame is S R diag(1, -1, 1).
    s = np.diag([-1.0, 1.0, 1.0])
    mirrored = hand_points(RIGHT_PALM, r_true, t) @ s.T
    pose_m = pose_from_points(mirrored, ALL, Handedness.LEFT)
    assert pose_m.valid
    assert np.allclose(quaternion_to_matrix(np.array(pose_m.quaternion)), s @ r_true @ np.diag([1.0, -1.0, 1.0]), atol=1e-9)


def test_the_wrong_handedness_flips_the_normal() -> None:
    pts = hand_points(RIGHT_PALM, np.eye(3), np.array([0, 0, 0.5]))
    right = quaternion_to_matrix(np.array(pose_from_points(pts, ALL, Handedness.RIGHT).quaternion))
    left = quaternion_to_matrix(np.array(pose_from_points(pts, ALL, Handedness.LEFT).quaternion))
    assert np.allclose(right[:, 0], left[:, 0]) and np.allclose(right[:, 2], -left[:, 2])


def test_physical_meaning_palm_towards_camera_fingers_up() -> None:
    """Right hand raised, palm to the camera: fingers up (-y), back of the hand away (+z), thumb at image right."""
    pts = np.zeros((NUM_LANDMARKS, 3)) + [0, 0, 0.5]
    pts[W] = (0.0, 0.05, 0.5)
    pts[B] = (0.03, -0.04, 0.5)
    pts[C] = (-0.03, -0.04, 0.5)
    pose = pose_from_points(pts, ALL, Handedness.RIGHT)
    r = quaternion_to_matrix(np.array(pose.quaternion))
    assert np.allclose(r[:, 0], [0, -1, 0]) and np.allclose(r[:, 2], [0, 0, 1])
    # the left hand held the same way (thumb at image left) has the same frame
    pts_l = pts.copy()
    pts_l[B], pts_l[C] = pts[C], pts[B]
    r_l = quaternion_to_matrix(np.array(pose_from_points(pts_l, ALL, Handedness.LEFT).quaternion))
    assert np.allclose(r_l, r)


def _finite(pose) -> bool:
    return all(map(math.isfinite, [*pose.quaternion, *pose.position, pose.roll, pose.pitch, pose.yaw]))


@pytest.mark.parametrize(
    "case,reason_word",
    [
        ("collinear", "collinear"),
        ("coincide", "coincide"),
        ("nan", "non-finite"),
        ("inf", "non-finite"),
        ("zero_depth", "depth"),
        ("negative_depth", "depth"),
        ("invalid_mask", "no depth at wrist"),
        ("wrong_shape", "shape"),
    ],
)
def test_degenerate_input_is_flagged_never_nan(case: str, reason_word: str) -> None:
    pts = hand_points(RIGHT_PALM, np.eye(3), np.array([0, 0, 0.5]))
    valid = ALL.copy()
    if case == "collinear":
        pts[B] = pts[W] + [0.09, 0, 0]
        pts[C] = pts[W] + [0.045, 0.0001, 0]
    elif case == "coincide":
        pts[B] = pts[C] = pts[W]
    elif case == "nan":
        pts[B, 1] = np.nan
    elif case == "inf":
        pts[C, 2] = np.inf
    elif case == "zero_depth":
        pts[W, 2] = 0.0
    elif case == "negative_depth":
        pts[[W, B, C], 2] = -0.5
    elif case == "invalid_mask":
        valid[W] = False
    elif case == "wrong_shape":
        pts = pts[:20]
    pose = pose_from_points(pts, valid, Handedness.RIGHT)
    assert not pose.valid and reason_word in pose.reason
    assert _finite(pose)
    # and the Hand built around it still encodes and decodes
    det = HandDetection(Handedness.RIGHT, 0.9, np.full((21, 2), 100, np.float32), np.zeros((21, 3), np.float32),
                        np.zeros((21, 3), np.float32))
    hand = build_hand(new_header("capture", 1), 1, 848, 480, det, None)
    back = decode(encode(hand), Hand)
    assert back.detected and back.pose is not None and not back.pose.valid


def test_depth_window_median_ignores_zeros_and_edges() -> None:
    d = np.zeros((20, 30), np.uint16)
    d[8:13, 10:15] = [[500, 0, 510, 0, 520]] * 5
    d[10, 12] = 9000  # one outlier in the window
    assert depth_at(d, 12, 10, 2) == 510
    assert depth_at(d, 2, 2, 2) == 0  # only zeros
    assert depth_at(d, -1, 5) == 0 and depth_at(d, 30, 5) == 0 and depth_at(d, float("nan"), 5) == 0
    assert depth_at(d, 29.4, 19.4, 1) == 0  # the corner window is clipped, not wrapped
    px = np.array([[12, 10], [2, 2]] + [[0, 0]] * 19, np.float32)
    z, valid = landmark_depths(d, px, 0.001)
    assert valid[0] and not valid[1] and math.isclose(z[0], 0.51) and z[1] == 0


def test_deproject_is_the_pinhole_inverse() -> None:
    px = np.array([[INTR.cx, INTR.cy], [INTR.cx + INTR.fx, INTR.cy - INTR.fy], [10.0, 470.0]])
    z = np.array([0.5, 2.0, 0.8])
    pts = deproject(px, z, INTR)
    assert np.allclose(pts[0], [0, 0, 0.5]) and np.allclose(pts[1], [2.0, -2.0, 2.0])
    assert np.allclose(project(pts, INTR), px)


def synthetic_world() -> np.ndarray:
    """An open right hand in metres, palm facing the camera, wrist at the origin (shape only; not MediaPipe's)."""
    w = np.zeros((NUM_LANDMARKS, 3))
    bases = {1: (0.025, -0.02), 5: (0.025, -0.09), 9: (0.0, -0.095), 13: (-0.02, -0.09), 17: (-0.035, -0.08)}
    for base, (x, y) in bases.items():
        for j in range(4 if base != 1 else 4):
            w[base + j] = (x * (1 + 0.1 * j), y - 0.025 * j, 0.004 * j)
    return w - w.mean(axis=0)  # MediaPipe's origin is near the hand's centre


@pytest.mark.parametrize("t", [(0.0, 0.0, 0.5), (0.12, -0.05, 0.8), (-0.2, 0.1, 1.4)])
def test_palm_size_fit_recovers_distance(t: tuple[float, float, float]) -> None:
    world = synthetic_world()
    length = np.linalg.norm(world[9] - world[0])
    true = (world - world[0]) * (0.095 / length) + np.array(t)
    px = project(true, INTR)
    pts, reason = fit_from_palm_size(px, world, INTR, 0.095)
    assert pts is not None, reason
    assert np.allclose(pts, true, atol=1e-6)
    # a palm twice as long at the same apparent size is twice as far (pinhole)
    pts2, _ = fit_from_palm_size(px, world, INTR, 0.19)
    assert pts2 is not None and math.isclose(pts2[0, 2], 2 * true[0, 2], rel_tol=1e-6)


def test_palm_size_fit_rejects_bad_input() -> None:
    world = synthetic_world()
    px = project(world + [0, 0, 0.5], INTR)
    bad = px.copy()
    bad[3, 0] = np.nan
    assert fit_from_palm_size(bad, world, INTR)[0] is None
    assert fit_from_palm_size(px, np.zeros_like(world), INTR)[0] is None


def _det(hand: Handedness, score: float, scale: float = 1.0, offset: float = 0.0) -> HandDetection:
    px = (project(synthetic_world() + [0, 0, 0.5], INTR) - [INTR.cx, INTR.cy]) * scale + [INTR.cx + offset, INTR.cy]
    return HandDetection(hand, score, px.astype(np.float32), np.zeros((21, 3), np.float32),
                         synthetic_world().astype(np.float32))


def test_operator_choice() -> None:
    small_right, big_left, conf_left = _det(Handedness.RIGHT, 0.7, 0.5), _det(Handedness.LEFT, 0.6, 1.5), _det(
        Handedness.LEFT, 0.95, 1.0)
    dets = [small_right, big_left, conf_left]
    assert select_operator(dets, OperatorHand.RIGHT) is small_right
    assert select_operator(dets, OperatorHand.LEFT) is conf_left
    assert select_operator(dets, OperatorHand.LARGEST) is big_left
    assert select_operator(dets, OperatorHand.MOST_CONFIDENT) is conf_left
    assert select_operator([big_left], OperatorHand.RIGHT) is None
    assert select_operator([], OperatorHand.MOST_CONFIDENT) is None


def test_metric_from_depth_and_fallback_to_palm_size() -> None:
    det = _det(Handedness.RIGHT, 0.9)
    depth = np.full((480, 848), 700, np.uint16)
    depth[::3, ::3] = 0
    m = metric_landmarks(det, INTR, depth, 0.001)
    assert m.source is DepthSource.DEPTH and m.valid.all() and np.allclose(m.points_m[:, 2], 0.7)
    assert np.allclose(project(m.points_m, INTR), det.landmarks_px, atol=1e-3)
    u, v = det.landmarks_px[W].round().astype(int)
    depth[v - 5: v + 6, u - 5: u + 6] = 0  # a hole under the wrist
    m2 = metric_landmarks(det, INTR, depth, 0.001)
    assert m2.source is DepthSource.PALM_SIZE and m2.valid.all()
    assert metric_landmarks(det, None, depth, 0.001).source is DepthSource.NONE
    hand = build_hand(new_header("capture", 3), 9, 848, 480, det, m)
    back = decode(encode(hand), Hand)
    assert back.depth_source is DepthSource.DEPTH and back.pose is not None and back.pose.valid
    assert back.header.seq == 9 and set(back.header.stamps) == {"capture", "handpose"}
    assert back.valid is not None and back.valid.numpy().all()


def test_vectorised_window_median_matches_a_per_pixel_reference() -> None:
    from services.handpose.core import window_medians

    rng = np.random.default_rng(0)
    d = (rng.integers(0, 5, (50, 60)) * rng.integers(0, 3000, (50, 60))).astype(np.uint16)
    px = np.column_stack([rng.uniform(-3, 63, 400), rng.uniform(-3, 53, 400)])
    got = window_medians(d, px, 2)
    for (u, v), g in zip(px, got, strict=True):
        iu, iv = int(np.round(u)), int(np.round(v))
        expected = 0.0
        if 0 <= iu < 60 and 0 <= iv < 50:
            win = d[max(0, iv - 2): iv + 3, max(0, iu - 2): iu + 3]
            nz = win[win > 0]
            expected = float(np.median(nz)) if nz.size else 0.0
        assert g == expected, (u, v)
