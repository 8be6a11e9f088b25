"""Feature normalisation: what the classifier sees must not change with where, how big or which hand."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import rot_z
from common.messages import GestureLabel, Handedness, Intrinsics
from services.gesture import handmodel as hm
from services.gesture.core import NUM_FEATURES, features, mirror_features
from services.gesture.datasets import keypoint_rows_to_px


@pytest.fixture(scope="module")
def hands() -> np.ndarray:
    return hm.synthesize_dataset(300, np.random.default_rng(3))["px"].astype(np.float64)


def test_shape_and_wrist_origin(hands: np.ndarray) -> None:
    f = features(hands)
    assert f.shape == (len(hands), NUM_FEATURES) and f.dtype == np.float32
    assert np.allclose(f[:, :2], 0.0)
    # the largest wrist distance is exactly 1
    d = np.linalg.norm(f.reshape(-1, 21, 2), axis=2).max(axis=1)
    assert np.allclose(d, 1.0, atol=1e-5)
    assert np.array_equal(features(hands[0]), f[0])


def test_translation_and_scale_invariance(hands: np.ndarray) -> None:
    f = features(hands)
    moved = hands * 2.7 + np.array([313.0, -41.5])
    assert np.allclose(features(moved), f, atol=1e-5)
    shrunk = hands * 0.05
    assert np.allclose(features(shrunk), f, atol=1e-5)


def test_in_plane_rotation_keeps_scale(hands: np.ndarray) -> None:
    # the scale is rotation invariant, so a turned hand gives the turned features
    r = rot_z(0.7)[:2, :2]
    turned = hands @ r.T
    ft = features(turned).reshape(-1, 21, 2)
    f = features(hands).reshape(-1, 21, 2)
    assert np.allclose(ft, f @ r.T, atol=1e-5)


def test_left_hand_is_mirrored_to_right() -> None:
    k = Intrinsics.from_fov(848, 480, 69.0)
    person = hm.PersonParams()
    pose = hm.HandPose(roll=0.2, pitch=0.1, yaw=-0.3, position=(0.0, 0.0, 0.6))
    right = hm.render(GestureLabel.THREE, person, pose, k, handedness=Handedness.RIGHT, rng=np.random.default_rng(1))
    # the same hand seen in a mirror: x -> width - x
    mirrored_px = right.landmarks_px.astype(np.float64).copy()
    mirrored_px[:, 0] = k.width - mirrored_px[:, 0]
    f_right = features(right.landmarks_px, Handedness.RIGHT)
    f_left = features(mirrored_px, Handedness.LEFT)
    assert np.allclose(f_left, f_right, atol=1e-5)
    # unknown handedness is not mirrored
    assert np.allclose(features(mirrored_px, Handedness.UNKNOWN), mirror_features(f_right), atol=1e-5)
    # per-row handedness in a batch
    batch = features(np.stack([right.landmarks_px, mirrored_px]), np.array(["right", "left"]))
    assert np.allclose(batch[0], batch[1], atol=1e-5)


def test_keypoint_rows_give_the_same_features(hands: np.ndarray) -> None:
    # a keypoint-csv row: wrist-relative, divided by the max absolute value (another project's normalisation)
    rel = hands - hands[:, :1]
    rows = (rel / np.abs(rel).reshape(len(rel), -1).max(axis=1)[:, None, None]).reshape(len(rel), 42)
    assert np.allclose(features(keypoint_rows_to_px(rows)), features(hands), atol=1e-5)


def test_bad_shape_is_rejected() -> None:
    with pytest.raises(ValueError, match="21, 2"):
        features(np.zeros((20, 2)))
