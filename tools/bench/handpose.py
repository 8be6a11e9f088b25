"""`omnirace bench handpose`: per-frame latency in VIDEO mode at 848x480 on the real videos, and our share.

Each frame goes the way it goes in the service: the `Frame` payload bytes are decoded, the hand models run,
the operator's hand is chosen, its metric landmarks and pose computed, the `Hand` built and encoded. Both
backends (litert, tasks) run on each landmark model (full, and lite when it is cached or given). "models" is
the time inside the model runtime: the whole MediaPipe call for tasks, the two interpreters alone for litert
(whose region crop and decoding count as ours). "ours" is everything else. Targets on the project's 2-core
machine: <= 10 ms median per tracked frame, <= 2 ms ours.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.config import option
from common.messages import Frame, decode, encode
from common.stats import percentile
from services.capture.core import build_frame, resolve_intrinsics
from services.handpose.core import Backend
from services.handpose.main import HandposeConfig, HandTracker, open_landmarker
from services.handpose.models import ModelMissingError, cached_model_path, resolve_model_path
from tools.options import parse

DEFAULT_VIDEOS = ("samples_hand_landmarker_test_video.mp4", "samples_gesture_recognizer_test_video.mp4")


def default_video_dir() -> Path:
    env = os.environ.get("OMNIRACE_SHARED")
    root = Path(env) if env else Path(__file__).resolve().parents[3] / "shared"
    return root / "data" / "videos"


def load_frames(path: Path, size: tuple[int, int], limit: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    try:
        while len(out) < limit or limit <= 0:
            ok, img = cap.read()
            if not ok:
                break
            out.append(cv2.resize(img, size, interpolation=cv2.INTER_AREA) if img.shape[1::-1] != size else img)
    finally:
        cap.release()
    return out


def synthetic_depth(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    d = np.full((h, w), 600, np.uint16)  # the hand plane at 0.6 m, with the holes of a real sensor
    d[::5, ::7] = 0
    return d


def run_one(model: Path, frames: list[np.ndarray], fps: float, depth: bool, num_hands: int,
            backend: Backend = Backend.LITERT) -> dict[str, float]:
    h, w = frames[0].shape[:2]
    intr = resolve_intrinsics(w, h, hfov_deg=69.0)
    d = synthetic_depth((w, h)) if depth else None
    payloads = [encode(build_frame("bench", i + 1, bgr=img, depth=d, intrinsics=intr, capture_time=1000.0 + i / fps))
                for i, img in enumerate(frames)]
    total, mp, detected = [], [], 0
    cfg = HandposeConfig(num_hands=num_hands, model_backend=backend)
    with open_landmarker(cfg, model) as lm:
        tracker = HandTracker(cfg, lm)
        start = time.perf_counter()
        tracked = []  # a hand found in this frame and the last, with no detector run: tracking alone
        prev = False
        for data in payloads:
            runs = getattr(lm, "detector_runs", 0)
            t0 = time.perf_counter()
            hand = tracker.process(decode(data, Frame))
            encode(hand)
            total.append(time.perf_counter() - t0)
            mp.append(lm.last_call_s)
            detected += int(hand.detected)
            tracked.append(hand.detected and prev and getattr(lm, "detector_runs", 0) == runs)
            prev = hand.detected
        wall = time.perf_counter() - start
        detector_runs = getattr(lm, "detector_runs", -1)
    tot, mpa = np.array(total) * 1000, np.array(mp) * 1000
    ours = tot - mpa
    tr = tot[np.array(tracked, bool)]
    return {"frames": len(frames), "detected": detected, "detector_runs": detector_runs, "fps_sustained": len(frames) / wall,
            "ms_median": float(np.median(tot)), "ms_p95": float(percentile(tot, 0.95)),
            "tracked_frames": int(tr.size), "ms_tracked_median": float(np.median(tr)) if tr.size else float("nan"),
            "ms_mediapipe_median": float(np.median(mpa)), "ms_ours_median": float(np.median(ours)),
            "ms_ours_p95": float(percentile(ours, 0.95)), "ours_share": float(ours.sum() / tot.sum())}


@dataclass(frozen=True)
class HandposeBenchConfig:
    videos: tuple[Path, ...] = option((), "videos to use (none = the two real test videos)")
    hand_model: Path | None = option(None, "hand_landmarker.task (none = the cache)")
    lite_model: Path | None = option(None, "a lite bundle to run as well (none = the cache's "
                                           "hand_landmarker_lite.task if `omnirace models fetch --lite` made it)")
    model_backend: tuple[Backend, ...] = option((), "backend(s) to run, as handpose's --model-backend (none = both)",
                                                choices=[b.value for b in Backend])
    no_depth: bool = option(False, "skip the runs with a synthetic depth image")
    size: str = option("848x480", "frame size WxH the videos are resized to")
    frames: int = option(0, "frames per video (0 = all)")
    num_hands: int = option(1, "hands MediaPipe looks for")
    json: bool = option(False, "print JSON instead of a table")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["handpose"]:  # `omnirace bench handpose ...` may pass its own word on
        argv = argv[1:]
    p, args = parse(HandposeBenchConfig, "bench handpose", argv, __doc__, positional=("videos",), raw_description=True)
    try:
        model = resolve_model_path(args.hand_model)
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ModelMissingError as e:
        print(f"omnirace bench handpose: {e}", file=sys.stderr)
        return 1
    except ValueError:
        p.error(f"--size {args.size!r} must look like 848x480")
    videos = args.videos or [default_video_dir() / v for v in DEFAULT_VIDEOS]
    models = [("full", model)]
    lite = args.lite_model or cached_model_path("lite")
    if lite.is_file() and lite.resolve() != model.resolve():
        models.append(("lite", lite))
    elif args.lite_model:
        why = "is the --hand-model bundle itself" if lite.is_file() else "does not exist"
        print(f"omnirace bench handpose: --lite-model {args.lite_model} {why}", file=sys.stderr)
        return 1
    backends = list(args.model_backend) if args.model_backend else list(Backend)
    rows = []
    for v in videos:
        if not v.is_file():
            print(f"omnirace bench handpose: no video {v}", file=sys.stderr)
            return 1
        cap = cv2.VideoCapture(str(v))
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        cap.release()
        frames = load_frames(v, (w, h), args.frames)
        if not frames:
            print(f"omnirace bench handpose: {v} has no readable frame", file=sys.stderr)
            return 1
        for variant, path in models:
            for backend in backends:
                for depth in (False,) if args.no_depth else (False, True):
                    # progress for the user: the whole run takes a minute or two
                    print(f"{v.name}: {variant} on {backend.value}{', with depth' if depth else ''} ...",
                          file=sys.stderr, flush=True)
                    r = run_one(path, frames, fps, depth, args.num_hands, backend)
                    rows.append({"video": v.name, "size": f"{w}x{h}", "model": variant, "backend": backend.value,
                                 "depth": depth, **r})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"handpose, VIDEO mode (tracking), {w}x{h}, num_hands={args.num_hands}, {os.cpu_count()} cores; "
          "ms per frame from Frame payload received to Hand encoded")
    head = f"{'video':42s} {'model':5s} {'backend':7s} {'depth':5s} {'frames':>6s} {'hand':>5s} {'median':>7s} " \
           f"{'p95':>7s} {'tracked':>7s} {'models':>7s} {'ours':>6s} {'ours p95':>8s} {'share':>6s} {'fps':>6s}"
    print(head)
    for r in rows:
        print(f"{r['video'][:42]:42s} {r['model']:5s} {r['backend']:7s} {'yes' if r['depth'] else 'no':5s} "
              f"{r['frames']:6d} {r['detected']:5d} {r['ms_median']:7.2f} {r['ms_p95']:7.2f} "
              f"{r['ms_tracked_median']:7.2f} {r['ms_mediapipe_median']:7.2f} {r['ms_ours_median']:6.2f} "
              f"{r['ms_ours_p95']:8.2f} {100 * r['ours_share']:5.1f}% {r['fps_sustained']:6.1f}")
    print("tracked: median over frames whose hand was tracked from the previous frame (no detector run)")
    for variant, _ in models:
        for backend in backends:
            sel = [r["ms_tracked_median"] for r in rows if r["model"] == variant and r["backend"] == backend.value]
            print(f"  {variant:5s} on {backend.value:7s}: median of the tracked-frame medians {np.median(sel):6.2f} ms")
    print("targets: median <= 10 ms per tracked frame, ours <= 2 ms")
    return 0
