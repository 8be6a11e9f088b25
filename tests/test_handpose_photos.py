"""Real MediaPipe on the real photos of ../shared/data/hands: detection rate, landmark sanity, handedness."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.messages import DepthSource, Handedness, HandLandmark, Intrinsics
from services.handpose.core import metric_landmarks, pose_from_points
from services.handpose.landmarker import Landmarker

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")



def photos(shared: Path, scored: bool) -> list[Path]:
    root = shared / "hands"
    files = sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
    return [p for p in files if (p.parent.name != "unscored") == scored]


@pytest.fixture(scope="module")
def detections(shared: Path, hand_model: Path) -> dict[Path, list]:
    out = {}
    with Landmarker(hand_model, video=False, num_hands=2) as lm:
        for p in photos(shared, True) + photos(shared, False):
            img = cv2.imread(str(p))
            assert img is not None, p
            out[p] = (img.shape, lm.detect(img))
    return out


def test_a_hand_is_found_in_nine_of_ten_scored_photos(shared: Path, detections: dict) -> None:
    scored = photos(shared, True)
    assert len(scored) >= 20
    found = [p for p in scored if detections[p][1]]
    missed = sorted(p.name for p in scored if not detections[p][1])
    assert len(found) >= 0.9 * len(scored), f"found {len(found)}/{len(scored)}; missed {missed}"


def test_landmarks_lie_in_the_image_with_a_hands_proportions(shared: Path, detections: dict) -> None:
    for p in photos(shared, True):
        shape, dets = detections[p]
        h, w = shape[:2]
        for d in dets:
            px = d.landmarks_px
            assert px.shape == (21, 2) and px.dtype == np.float32 and d.world_m.shape == (21, 3)
            assert (px[:, 0] >= -0.02 * w).all() and (px[:, 0] <= 1.02 * w).all(), p.name
            assert (px[:, 1] >= -0.02 * h).all() and (px[:, 1] <= 1.02 * h).all(), p.name
            assert np.allclose(d.landmarks_norm[:, :2] * [w, h], px, atol=1e-3)
            assert 0.0 < d.score <= 1.0 and d.handedness in (Handedness.LEFT, Handedness.RIGHT)
            wm = d.world_m.astype(np.float64)
            palm = np.linalg.norm(wm[HandLandmark.MIDDLE_MCP] - wm[HandLandmark.WRIST])
            assert 0.05 <= palm <= 0.13, f"{p.name}: palm length {palm:.3f} m"
            knuckles = np.linalg.norm(wm[HandLandmark.INDEX_MCP] - wm[HandLandmark.PINKY_MCP])
            assert 0.2 <= knuckles / palm <= 1.0, f"{p.name}: knuckle width {knuckles / palm:.2f} palms"
            for base in (HandLandmark.INDEX_MCP, HandLandmark.MIDDLE_MCP, HandLandmark.RING_MCP, HandLandmark.PINKY_MCP):
                bones = sum(np.linalg.norm(wm[base + j + 1] - wm[base + j]) for j in range(3))
                assert 0.4 <= bones / palm <= 1.5, f"{p.name}: finger from {base.name} is {bones / palm:.2f} palms"
            # in pixels too: the hand is not bigger than the image, nor a speck
            span = px.max(axis=0) - px.min(axis=0)
            assert span.max() > 10 and (span <= [w * 1.02, h * 1.02]).all()


def test_handedness_matches_the_chirality_of_the_world_landmarks(shared: Path, detections: dict) -> None:
    """For a right hand AB x AC (wrist, index MCP, pinky MCP) points out of the palm, where the fingers curl.

    MediaPipe's world landmarks are metric 3D with the image's axes (x right, y down, z away), so the side the
    fingertips lie on tells the anatomical hand independently of MediaPipe's handedness head.
    """
    checked = 0
    for p, (_shape, dets) in detections.items():
        for d in dets:
            wm = d.world_m.astype(np.float64)
            n = np.cross(wm[HandLandmark.INDEX_MCP] - wm[HandLandmark.WRIST], wm[HandLandmark.PINKY_MCP] - wm[HandLandmark.WRIST])
            n /= np.linalg.norm(n)
            centre = wm[[0, 5, 9, 13, 17]].mean(axis=0)
            side = np.mean([np.dot(wm[i] - centre, n) for i in (4, 8, 12, 16, 20)])
            if abs(side) < 0.01:
                continue  # a flat hand says little
            checked += 1
            expected = Handedness.RIGHT if side > 0 else Handedness.LEFT
            assert d.handedness is expected, f"{p.name}: labelled {d.handedness}, fingertips say {expected}"
    assert checked >= 20


def test_both_hands_of_one_photo_get_opposite_labels(shared: Path, detections: dict) -> None:
    two = [(p, dets) for p, (_s, dets) in detections.items() if len(dets) == 2]
    assert two, "expected a photo with two hands (hagrid_heart)"
    for p, dets in two:
        assert {d.handedness for d in dets} == {Handedness.LEFT, Handedness.RIGHT}, p.name
        # the subject faces the camera: the right hand is on the image's left
        right = next(d for d in dets if d.handedness is Handedness.RIGHT)
        left = next(d for d in dets if d.handedness is Handedness.LEFT)
        assert right.landmarks_px[0, 0] < left.landmarks_px[0, 0], p.name


def test_pose_from_photos_is_valid_and_plausible(shared: Path, detections: dict) -> None:
    for p in photos(shared, True):
        shape, dets = detections[p]
        h, w = shape[:2]
        intr = Intrinsics.from_fov(w, h, 60.0)
        for d in dets:
            m = metric_landmarks(d, intr, None, 0.001)
            assert m.source is DepthSource.PALM_SIZE, f"{p.name}: {m.reason}"
            pose = pose_from_points(m.points_m, m.valid, d.handedness)
            assert pose.valid, f"{p.name}: {pose.reason}"
            assert 0.05 < pose.position[2] < 5.0


def test_hand_detect_cli_writes_json_and_annotations(shared: Path, hand_model: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from services.handpose.tools import main

    imgs = [shared / "hands" / "five" / "hagrid_palm.png", shared / "hands" / "none" / "hagrid_heart.png"]
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((120, 160, 3), np.uint8))
    rc = main(["detect", *map(str, imgs), str(blank), "--annotate", str(tmp_path / "ann"), "--hand-model", str(hand_model)])
    assert rc == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]
    assert [r["image"] for r in rows] == [str(p) for p in [*imgs, blank]]
    assert rows[0]["detected"] and len(rows[0]["landmarks_px"]) == 21 and rows[0]["pose"]["valid"]
    assert rows[0]["handedness"] in ("left", "right") and 0 < rows[0]["score"] <= 1
    assert len(rows[1]["hands"]) == 2
    assert rows[2]["detected"] is False
    for p in [*imgs, blank]:
        ann = cv2.imread(str(tmp_path / "ann" / (p.stem + ".png")))
        src = cv2.imread(str(p))
        assert ann is not None and ann.shape == src.shape
    assert not np.array_equal(cv2.imread(str(tmp_path / "ann" / "hagrid_palm.png")), cv2.imread(str(imgs[0])))


def test_hand_detect_cli_unreadable_image(tmp_path: Path, hand_model: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from services.handpose.tools import main

    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    rc = main(["detect", str(bad), "--hand-model", str(hand_model)])
    captured = capsys.readouterr()
    assert rc == 1
    row = json.loads(captured.out.strip())
    assert row["image"] == str(bad) and "error" in row
