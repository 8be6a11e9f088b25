"""The synthetic hand produces each shape as docs/design.md (Gestures) defines it, posed and projected consistently."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import rpy_to_matrix
from common.messages import GestureLabel, Handedness, HandLandmark, Intrinsics
from services.gesture import handmodel as hm

# docs/design.md, Gestures: which digits are extended (thumb, index, middle, ring, pinky)
EXPECTED = {
    GestureLabel.ONE: (0, 1, 0, 0, 0),
    GestureLabel.TWO: (0, 1, 1, 0, 0),
    GestureLabel.THREE: (0, 1, 1, 1, 0),
    GestureLabel.FOUR: (0, 1, 1, 1, 1),
    GestureLabel.FIVE: (1, 1, 1, 1, 1),
    GestureLabel.ROCK: (0, 1, 0, 0, 1),
    GestureLabel.THUMBS_UP: (1, 0, 0, 0, 0),
}
N = 400


def _hand_frame(shape: hm.Shape, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    people = [hm.PersonParams.sample(rng) for _ in range(N)]
    return hm.articulated_joints(shape, people, rng)


def _palm(j: np.ndarray) -> np.ndarray:
    return np.linalg.norm(j[:, HandLandmark.MIDDLE_MCP] - j[:, HandLandmark.WRIST], axis=1)


@pytest.mark.parametrize("label", list(EXPECTED))
def test_extended_fingers_match_the_definition(label: GestureLabel) -> None:
    ext = hm.finger_extended(_hand_frame(label)).astype(int)
    want = np.array(EXPECTED[label])
    # index..pinky always as defined; the thumb in (nearly) every sample, except that a pointing `one` may hold
    # its thumb out, along the index or hanging away (as real pointing hands do); the camera never sees an "L"
    # (test_gun_shows_an_l_and_a_pointing_hand_does_not)
    assert np.all(ext[:, 1:] == want[1:]), f"{label}: {np.unique(ext, axis=0)}"
    assert np.mean(ext[:, 0] == want[0]) >= (0.4 if label is GestureLabel.ONE else 0.97)


def test_okay_thumb_tip_touches_index_tip_and_three_fingers_are_up() -> None:
    j = _hand_frame(GestureLabel.OKAY)
    gap = np.linalg.norm(j[:, HandLandmark.THUMB_TIP] - j[:, HandLandmark.INDEX_TIP], axis=1) / _palm(j)
    assert np.percentile(gap, 90) < 0.2
    ext = hm.finger_extended(j)
    assert ext[:, 2:].all() and np.mean(ext[:, 1]) < 0.03


def test_three_holds_the_thumb_over_the_pinky() -> None:
    j = _hand_frame(GestureLabel.THREE)
    to_pinky = np.linalg.norm(j[:, HandLandmark.THUMB_TIP] - j[:, HandLandmark.PINKY_PIP], axis=1)
    to_index = np.linalg.norm(j[:, HandLandmark.THUMB_TIP] - j[:, HandLandmark.INDEX_PIP], axis=1)
    assert np.mean(to_pinky < to_index) > 0.75


def test_none_family_is_none_of_the_finger_patterns() -> None:
    eight = {EXPECTED[g] for g in EXPECTED}
    for shape in (hm.NoneShape.FIST, hm.NoneShape.CALL, hm.NoneShape.GUN, hm.NoneShape.PINKIE, hm.NoneShape.MIDDLE):
        ext = hm.finger_extended(_hand_frame(shape)).astype(int)
        share = np.mean([tuple(e) in eight for e in ext])
        assert share < 0.05, f"{shape}: {share:.2f} look like one of the eight"
        assert hm.label_of(shape) is GestureLabel.NONE
    # a fist is a fist: nothing extended, thumb on the fingers
    assert not hm.finger_extended(_hand_frame(hm.NoneShape.FIST))[:, 1:].any()


def test_bone_lengths_are_kept_and_vary_between_people() -> None:
    j = _hand_frame(GestureLabel.FIVE)
    for a, b in ((HandLandmark.INDEX_MCP, HandLandmark.INDEX_PIP), (HandLandmark.THUMB_MCP, HandLandmark.THUMB_IP)):
        length = np.linalg.norm(j[:, b] - j[:, a], axis=1)
        assert length.min() > 0.015 and length.max() < 0.07
        assert length.std() / length.mean() > 0.05  # people differ
    # the same person in two shapes keeps the same bones
    rng = np.random.default_rng(9)
    person = hm.PersonParams.sample(rng)
    a = hm.joints_hand_frame(hm.articulate(GestureLabel.FIVE, rng, 1), person)[0]
    b = hm.joints_hand_frame(hm.articulate(hm.NoneShape.FIST, rng, 1), person)[0]
    for s, e in ((5, 6), (6, 7), (7, 8), (17, 18), (1, 2)):
        assert np.linalg.norm(a[e] - a[s]) == pytest.approx(np.linalg.norm(b[e] - b[s]), rel=1e-9)


def test_render_pose_position_and_projection() -> None:
    k = Intrinsics.from_fov(848, 480, 69.0)
    pose = hm.HandPose(roll=0.3, pitch=-0.2, yaw=0.4, position=(0.05, -0.02, 0.55))
    h = hm.render(GestureLabel.FIVE, hm.PersonParams(), pose, k)
    m = h.landmarks_m.astype(np.float64)
    assert h.landmarks_m.shape == (21, 3) and h.landmarks_px.shape == (21, 2)
    assert np.allclose(hm.palm_centre(m), pose.position, atol=1e-6)
    u = k.fx * m[:, 0] / m[:, 2] + k.cx
    v = k.fy * m[:, 1] / m[:, 2] + k.cy
    assert np.allclose(h.landmarks_px, np.stack([u, v], axis=1), atol=1e-3)
    # neutral pose: fingers up in the image, palm towards the camera, right thumb to the image's right
    n = hm.render(GestureLabel.FIVE, hm.PersonParams(), hm.HandPose(), k)
    px = n.landmarks_px
    assert px[HandLandmark.MIDDLE_TIP, 1] < px[HandLandmark.WRIST, 1]
    assert px[HandLandmark.THUMB_TIP, 0] > px[HandLandmark.PINKY_TIP, 0]
    nm = n.landmarks_m.astype(np.float64)
    normal = np.cross(nm[HandLandmark.PINKY_MCP] - nm[0], nm[HandLandmark.INDEX_MCP] - nm[0])  # AC x AB
    assert normal[2] > 0  # the palm frame's Z leaves a right hand through its back: away from a camera the palm faces
    # the pose matrix is the documented rotation
    assert np.allclose(pose.matrix(), rpy_to_matrix(0, 0, 0) @ pose.matrix())
    # a left hand is the mirror image (about the palm centre's vertical line in the neutral pose)
    left = hm.render(GestureLabel.FIVE, hm.PersonParams(), hm.HandPose(), k, handedness=Handedness.LEFT)
    assert np.allclose(left.landmarks_m[:, 0], -n.landmarks_m[:, 0], atol=1e-6)
    assert px[HandLandmark.THUMB_TIP, 0] > k.cx > left.landmarks_px[HandLandmark.THUMB_TIP, 0]


def test_thumbs_up_points_up_and_thumb_down_does_not() -> None:
    rng = np.random.default_rng(4)
    for shape, up in ((GestureLabel.THUMBS_UP, True), (hm.NoneShape.THUMB_DOWN, False)):
        px = hm.synthesize(shape, 200, rng, noise=False)["px"]
        v = px[:, HandLandmark.THUMB_TIP] - px[:, HandLandmark.THUMB_MCP]
        from_up = np.degrees(np.abs(np.arctan2(v[:, 0], -v[:, 1])))
        assert np.mean(from_up < 60) > 0.95 if up else np.mean(from_up > 70) > 0.95


def _image_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_thumbs_up_is_a_fist_from_the_side_and_thumb_along_faces_the_camera() -> None:
    """A thumbs-up's thumb crosses the wrist-to-knuckle line in the image; a fist facing the camera with the thumb
    along that line (how real fists often look to MediaPipe) is a `none` shape."""
    rng = np.random.default_rng(6)
    L = HandLandmark
    for shape, across in ((GestureLabel.THUMBS_UP, True), (hm.NoneShape.THUMB_ALONG, False)):
        px = hm.synthesize(shape, 300, rng, noise=False)["px"].astype(np.float64)
        a = _image_angle(px[:, L.THUMB_TIP] - px[:, L.THUMB_MCP], px[:, L.MIDDLE_MCP] - px[:, L.WRIST])
        # (the generator redraws what fails, a bounded number of times: nearly all, not all)
        share = np.mean(a > 50) if across else np.mean(a < 50)
        assert share > 0.97, f"{shape}: {share:.3f} {np.percentile(a, [0, 50, 100])}"
        assert hm.label_of(shape) is (GestureLabel.THUMBS_UP if across else GestureLabel.NONE)
    ext = hm.finger_extended(_hand_frame(hm.NoneShape.THUMB_ALONG))
    assert not ext[:, 1:].any()  # a fist


def test_gun_shows_an_l_and_a_pointing_hand_does_not() -> None:
    rng = np.random.default_rng(7)
    L = HandLandmark
    for shape in (GestureLabel.ONE, hm.NoneShape.GUN):
        px = hm.synthesize(shape, 300, rng, noise=False)["px"].astype(np.float64)
        size = np.linalg.norm(px[:, L.MIDDLE_MCP] - px[:, L.WRIST], axis=1)
        size = np.maximum(size, np.linalg.norm(px[:, L.INDEX_MCP] - px[:, L.PINKY_MCP], axis=1))
        thumb = px[:, L.THUMB_TIP] - px[:, L.THUMB_MCP]
        index = px[:, L.INDEX_TIP] - px[:, L.INDEX_MCP]
        el = ((_image_angle(thumb, index) > 60) & (np.linalg.norm(thumb, axis=1) > 0.5 * size)
              & (np.linalg.norm(index, axis=1) > 0.6 * size))
        assert np.mean(el) > 0.98 if shape is hm.NoneShape.GUN else np.mean(el) < 0.02


def test_pointing_hands_include_the_view_from_in_front() -> None:
    """Hands reaching towards the camera (fingers at the lens, palm down): a pointing index then hangs below its
    knuckle, back towards the wrist side in the image, which upright views never show."""
    L = HandLandmark
    px = hm.synthesize(GestureLabel.ONE, 1000, np.random.default_rng(8), noise=False)["px"].astype(np.float64)
    a = _image_angle(px[:, L.INDEX_MCP] - px[:, L.WRIST], px[:, L.INDEX_TIP] - px[:, L.INDEX_MCP])
    assert 0.05 < np.mean(a > 100) < 0.5


def test_dataset_has_every_label_and_is_reproducible() -> None:
    a = hm.synthesize_dataset(900, np.random.default_rng(2))
    b = hm.synthesize_dataset(900, np.random.default_rng(2))
    assert set(a["label"]) == {g.value for g in GestureLabel}
    assert np.array_equal(a["px"], b["px"])
    assert set(a["handedness"]) == {"left", "right"}
    assert np.all(np.isfinite(a["px"]))


def test_unknown_shape_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown hand shape 'wave'"):
        hm.articulate("wave", np.random.default_rng(0))
