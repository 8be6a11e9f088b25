"""The LiteRT backend: the region geometry on its own, then against MediaPipe Tasks on the real videos."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.handpose import roi

VIDEOS = "videos"


def upright_hand(cx: float = 400.0, cy: float = 300.0, s: float = 40.0) -> np.ndarray:
    """21 landmarks of an open hand in pixels, wrist at the bottom, fingers pointing up the image."""
    pts = [(0.0, 0.0)]
    for i, x in enumerate((-1.2, -0.6, 0.0, 0.6, 1.2)):  # thumb, index, middle, ring, little
        base = 0.6 if i == 0 else 1.8
        for k in range(4):
            pts.append((x * (1 + 0.1 * k), -(base + 0.7 * k)))
    return np.array(pts) * s + (cx, cy)


def rotate(pts: np.ndarray, angle: float, about: tuple[float, float]) -> np.ndarray:
    """Rotate image points by `angle` with MediaPipe's matrix (image y down)."""
    c, s = math.cos(angle), math.sin(angle)
    return (pts - about) @ np.array([[c, -s], [s, c]]).T + about


# --------------------------------------------------------------------------------------------- geometry


def test_anchors_of_the_palm_detector() -> None:
    a = roi.ssd_anchors()
    assert a.shape == (2016, 2)
    assert np.allclose(a[0], (0.5 / 24, 0.5 / 24)) and np.allclose(a[1], a[0])  # two per cell at stride 8
    assert np.allclose(a[1151], (23.5 / 24, 23.5 / 24))
    assert np.allclose(a[1152:1158], (0.5 / 12, 0.5 / 12))  # six per cell at stride 16 (three layers)
    assert np.allclose(a[-1], (11.5 / 12, 11.5 / 12))


def test_rotation_points_the_hand_up() -> None:
    assert roi.vector_rotation(0, 0, 0, -1) == pytest.approx(0.0)
    assert roi.vector_rotation(0, 0, 1, 0) == pytest.approx(math.pi / 2)  # fingers to the right
    assert roi.vector_rotation(0, 0, 0, 1) == pytest.approx(-math.pi)  # upside down, normalised


@pytest.mark.parametrize("angle_deg", [0, 30, 90, -75, 160])
def test_landmarks_region_follows_the_hand(angle_deg: float) -> None:
    angle = math.radians(angle_deg)
    hand = rotate(upright_hand(), angle, (400.0, 300.0))
    r = roi.landmarks_roi(hand)
    assert math.cos(r.rotation - angle) == pytest.approx(1.0, abs=1e-6)
    assert r.w == pytest.approx(r.h)
    # every landmark inside the region, seen in the region's own upright crop
    inv = roi.Roi(r.cx, r.cy, r.w, r.h, r.rotation).crop_matrix(224)
    crop = hand @ inv[:, :2].T + inv[:, 2]
    assert crop.min() > 0 and crop.max() < 224
    # the fingers point up in the crop, as the landmark model expects
    assert crop[12, 1] < crop[0, 1] - 50


def test_crop_and_back_are_inverses() -> None:
    r = roi.Roi(321.0, 210.0, 180.0, 180.0, math.radians(37))
    m = r.crop_matrix(224)
    pts = np.array([[0.0, 0.0], [112.0, 112.0], [224.0, 10.0], [57.5, 200.25]])
    img = r.to_image(pts, 224)
    back = img @ m[:, :2].T + m[:, 2]
    assert np.allclose(back, pts, atol=1e-9)
    assert np.allclose(r.to_image(np.array([[112.0, 112.0]]), 224), [[321.0, 210.0]])


def test_shift_moves_along_the_regions_own_up() -> None:
    up = roi.transform(100, 100, 50, 50, 0.0, 1.0, -0.5)
    assert (up.cx, up.cy) == pytest.approx((100, 75))
    right = roi.transform(100, 100, 50, 50, math.pi / 2, 1.0, -0.5)  # "up" of the region is the image's right
    assert (right.cx, right.cy) == pytest.approx((125, 100))
    square = roi.transform(0, 0, 40, 20, 0.0, 2.0, 0.0)
    assert (square.w, square.h) == (80, 80)


def raw_detector(cands: list[tuple[int, float, tuple[float, float, float, float]]]) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.zeros((2016, 18), np.float32)
    scores = np.full(2016, -20.0, np.float32)
    for i, logit, (dx, dy, w, h) in cands:
        boxes[i, :4] = (dx, dy, w, h)
        boxes[i, 4:] = np.tile((dx, dy), 7)
        boxes[i, 8:10] = (dx, dy - h / 2)  # keypoint 2 (middle knuckle) above the centre
        scores[i] = logit
    return boxes, scores


def test_palms_decode_through_the_letterbox_and_merge() -> None:
    anchors = roi.ssd_anchors()
    lb = roi.Letterbox.fit(848, 480)
    # anchor 600 (stride 8), two overlapping candidates, and one far away below the threshold
    boxes, scores = raw_detector([(600, 4.0, (2.0, 0.0, 40.0, 40.0)), (601, 2.0, (6.0, 0.0, 40.0, 40.0)),
                                  (1500, -3.0, (0.0, 0.0, 30.0, 30.0))])
    palms = roi.decode_palms(boxes, scores, anchors, lb, min_score=0.5, max_palms=2)
    assert len(palms) == 1
    p = palms[0]
    w1, w2 = 1 / (1 + math.exp(-4.0)), 1 / (1 + math.exp(-2.0))
    dx = (2.0 * w1 + 6.0 * w2) / (w1 + w2)
    centre_in = anchors[600] * 192 + (dx, 0.0)
    expect = (centre_in - (lb.pad_x, lb.pad_y)) / lb.scale
    assert (p.cx, p.cy) == pytest.approx(tuple(expect), abs=1e-3)
    assert p.w == pytest.approx(40.0 / lb.scale) and p.score == pytest.approx(w1)
    # the palm's region points from the wrist keypoint to the knuckle above it: upright
    assert roi.palm_roi(p).rotation == pytest.approx(0.0, abs=1e-6)


def test_palms_ignore_nan_and_weak_scores() -> None:
    boxes, scores = raw_detector([(10, float("nan"), (0, 0, 20, 20)), (20, -1.0, (0, 0, 20, 20))])
    assert roi.decode_palms(boxes, scores, roi.ssd_anchors(), roi.Letterbox.fit(640, 480), 0.5, 1) == []


def test_degenerate_regions_are_invalid() -> None:
    assert roi.Roi(10, 10, 50, 50, 0.1).valid()
    assert not roi.Roi(10, 10, 0.0, 0.0, 0.0).valid()
    assert not roi.Roi(float("nan"), 10, 50, 50, 0.0).valid()
    collapsed = roi.landmarks_roi(np.full((21, 2), 100.0))
    assert not collapsed.valid()


# --------------------------------------------------------------------------------------------- the models


@pytest.fixture(scope="module")
def both(hand_model: Path):
    pytest.importorskip("ai_edge_litert")
    from services.handpose.landmarker import Landmarker
    from services.handpose.litert import LiteRTLandmarker

    return Landmarker, LiteRTLandmarker


def video_frames(shared: Path, name: str) -> list[np.ndarray]:
    from tools.bench.handpose import load_frames

    path = shared / VIDEOS / name
    if not path.is_file():
        pytest.skip(f"no video {path}")
    return load_frames(path, (848, 480), 0)


@pytest.mark.parametrize("video, max_err, max_detector_runs", [
    ("samples_hand_landmarker_test_video.mp4", 0.02, 3),  # one steady open hand: tracked from the first frame
    ("samples_gesture_recognizer_test_video.mp4", 0.08, 60),  # the hand enters late and moves
])
def test_litert_tracks_like_mediapipe_tasks(both, hand_model: Path, shared: Path, video: str, max_err: float,
                                            max_detector_runs: int) -> None:
    tasks_cls, litert_cls = both
    frames = video_frames(shared, video)
    errs, sizes, same_side, found_t, found_l = [], [], 0, 0, 0
    with tasks_cls(hand_model, video=True) as tasks, litert_cls(hand_model, video=True, threads=2) as lite:
        for i, img in enumerate(frames):
            a, b = tasks.detect(img, i * 33), lite.detect(img, i * 33)
            found_t += bool(a)
            found_l += bool(b)
            if a and b:
                palm = np.linalg.norm(a[0].landmarks_px[0] - a[0].landmarks_px[9])
                errs.append(float(np.median(np.linalg.norm(a[0].landmarks_px - b[0].landmarks_px, axis=1))) / palm)
                same_side += a[0].handedness == b[0].handedness
                assert np.all(np.isfinite(b[0].world_m)) and 0.0 <= b[0].score <= 1.0
                # metric landmarks: the same hand size (wrist to middle knuckle)
                sizes.append(np.linalg.norm(b[0].world_m[0] - b[0].world_m[9])
                             / np.linalg.norm(a[0].world_m[0] - a[0].world_m[9]))
        runs = lite.detector_runs
    assert found_t > 0.5 * len(frames)
    assert abs(found_l - found_t) <= 0.05 * found_t
    assert np.median(errs) < max_err, f"median landmark distance {np.median(errs):.3f} of the palm length"
    assert same_side >= 0.95 * len(errs)
    assert np.median(sizes) == pytest.approx(1.0, abs=0.05)
    assert runs <= max_detector_runs, f"the detector ran {runs} times: tracking does not hold the hand"


def test_litert_without_a_hand_runs_the_detector_each_frame(both, hand_model: Path) -> None:
    _, litert_cls = both
    with litert_cls(hand_model, video=True, threads=1) as lm:
        assert lm.threads == 1
        for i in range(3):
            assert lm.detect(np.zeros((480, 848, 3), np.uint8), i) == []
        assert lm.detector_runs == 3 and lm.last_call_s > 0
        with pytest.raises(ValueError, match="uint8 HxWx3"):
            lm.detect(np.zeros((480, 848), np.uint8))
    with pytest.raises(RuntimeError, match="closed"):
        lm.detect(np.zeros((480, 848, 3), np.uint8))


def test_litert_image_mode_detects_every_frame(both, hand_model: Path, shared: Path) -> None:
    _, litert_cls = both
    img = video_frames(shared, "samples_hand_landmarker_test_video.mp4")[10]
    with litert_cls(hand_model, video=False) as lm:
        assert lm.detect(img) and lm.detect(img)
        assert lm.detector_runs == 2


def test_the_runtimes_own_stderr_lines_go_to_the_log(both, hand_model: Path) -> None:
    """LiteRT's C++ side writes an INFO line to fd 2 when a process makes its first interpreter; a service's
    stderr is its log. A fresh process, since later interpreters print nothing."""
    import subprocess
    import sys

    code = ("import logging, sys; logging.basicConfig(stream=sys.stdout, level=logging.DEBUG, format='%(levelname)s %(message)s')\n"
            "from services.handpose.litert import LiteRTLandmarker\n"
            f"LiteRTLandmarker({str(hand_model)!r}, video=True, threads=1).close()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert "XNNPACK" not in out.stderr
    assert "DEBUG LiteRT: INFO: Created TensorFlow Lite XNNPACK delegate" in out.stdout, out.stdout


def test_what_the_runtime_writes_to_stderr_that_is_not_info_is_a_warning(capfd: pytest.CaptureFixture[str],
                                                                           caplog: pytest.LogCaptureFixture) -> None:
    import logging
    import os

    from services.handpose.litert import _native_stderr_logged

    log = logging.getLogger("omnirace.handpose.litert")
    with caplog.at_level(logging.DEBUG, logger=log.name), _native_stderr_logged(log):
        os.write(2, b"ERROR: something native went wrong\n")
    assert "something native" not in capfd.readouterr().err
    assert [(r.levelno, r.getMessage()) for r in caplog.records] == [
        (logging.WARNING, "LiteRT: ERROR: something native went wrong")]
    os.write(2, b"after\n")  # fd 2 is back
    assert capfd.readouterr().err == "after\n"


def test_not_a_bundle_is_a_clear_error(both, tmp_path: Path) -> None:
    _, litert_cls = both
    bogus = tmp_path / "hand_landmarker.task"
    bogus.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a hand landmarker bundle"):
        litert_cls(bogus, video=True)


# --------------------------------------------------------------------------------------------- configuration


def test_config_names_backend_threads_and_variant(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from common.config import ConfigError, load
    from services.handpose.core import Backend, LandmarkModel
    from services.handpose.main import HandposeConfig
    from services.handpose.models import ModelMissingError, resolve_model_path

    cfg = load(HandposeConfig, ["--model-backend", "tasks", "--model-threads", "1", "--landmark-model", "lite"],
               "t", "t")
    assert (cfg.model_backend, cfg.model_threads, cfg.landmark_model) == (Backend.TASKS, 1, LandmarkModel.LITE)
    assert load(HandposeConfig, [], "t", "t").model_backend is Backend.LITERT
    with pytest.raises((ConfigError, SystemExit)):
        load(HandposeConfig, ["--model-threads", "-1"], "t", "t")
    monkeypatch.setenv("OMNIRACE_MODEL_DIR", str(tmp_path))
    monkeypatch.delenv("OMNIRACE_HAND_MODEL", raising=False)
    with pytest.raises(ModelMissingError, match="models fetch --lite"):
        resolve_model_path(None, "lite")
    with pytest.raises(ModelMissingError, match=r"models fetch\` \(downloads"):
        resolve_model_path(None, "full")


def test_bench_prints_a_row_per_video_model_and_backend(both, hand_model: Path, shared: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    from tools.bench import handpose as bench

    video = shared / VIDEOS / "samples_hand_landmarker_test_video.mp4"
    assert bench.main(["handpose", str(video), "--hand-model", str(hand_model), "--lite-model", str(hand_model),
                       "--frames", "8", "--no-depth", "--json"]) == 1
    assert "is the --hand-model bundle itself" in capsys.readouterr().err
    assert bench.main([str(video), "--hand-model", str(hand_model), "--frames", "8", "--no-depth", "--json"]) == 0
    rows = __import__("json").loads(capsys.readouterr().out)
    by = {(r["model"], r["backend"]) for r in rows}
    assert ("full", "litert") in by and ("full", "tasks") in by
    for r in rows:
        assert r["frames"] == 8 and r["detected"] >= 6
        assert 0 < r["ms_mediapipe_median"] < r["ms_median"]  # the model time is part of the frame's
    litert = next(r for r in rows if r["backend"] == "litert")
    assert litert["detector_runs"] <= 2  # one steady hand: found once, then tracked
