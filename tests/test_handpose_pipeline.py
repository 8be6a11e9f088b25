"""The two real videos through the real capture and handpose processes over Zenoh."""

from __future__ import annotations

import re
import statistics
import threading
import time
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest
import zenoh

from common.keys import Stream
from common.messages import DepthSource, Hand, Header, ServiceStatus, decode
from tests.support import Mesh


class _FrameHead(msgspec.Struct):
    header: Header
    width: int
    height: int


_frame_head = msgspec.msgpack.Decoder(_FrameHead)


class Recorder:
    def __init__(self) -> None:
        self.frames: list[_FrameHead] = []
        self.hands: list[Hand] = []
        self.lock = threading.Lock()
        self.last_hand = threading.Event()
        self.final_capture_time: float | None = None

    def on_frame(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.frames.append(_frame_head.decode(sample.payload.to_bytes()))

    def on_hand(self, sample: zenoh.Sample) -> None:
        h = decode(sample.payload.to_bytes(), Hand)
        with self.lock:
            self.hands.append(h)
            if self.final_capture_time is not None and h.header.capture_time >= self.final_capture_time:
                self.last_hand.set()

    def expect_last(self) -> None:
        with self.lock:
            self.final_capture_time = self.frames[-1].header.capture_time
            if self.hands and self.hands[-1].header.capture_time >= self.final_capture_time:
                self.last_hand.set()


VIDEOS = {
    "samples_hand_landmarker_test_video.mp4": 0.9,  # one open hand throughout
    "samples_gesture_recognizer_test_video.mp4": 0.7,  # fist to thumbs up; the hand enters the view
}


@pytest.mark.parametrize("video, backend", [(v, "litert") for v in sorted(VIDEOS)]
                         + [("samples_gesture_recognizer_test_video.mp4", "tasks")])
def test_video_through_capture_and_handpose(video: str, backend: str, mesh: Mesh, shared: Path,
                                            hand_model: Path) -> None:
    path = shared / "videos" / video
    cap = cv2.VideoCapture(str(path))
    n_frames, fps = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    rec = Recorder()
    keys = mesh.cfg.keys
    env = mesh.env(OMNIRACE_HAND_MODEL=str(hand_model))
    with mesh.session() as s:
        s.declare_subscriber(keys.stream(Stream.FRAME), rec.on_frame)
        s.declare_subscriber(keys.stream(Stream.HAND), rec.on_hand)
        handpose = mesh.start("handpose", "--model-backend", backend, env=env)
        capture = mesh.start("capture", "--source", f"video:{path}", env=env)
        assert capture.proc.wait(120) == 0, capture.output
        rec.expect_last()
        assert rec.last_hand.wait(20), f"no Hand for the last frame; {len(rec.hands)} hands\n{handpose.output}"
        st = None
        for reply in s.get(keys.status("handpose"), timeout=5.0):
            if reply.ok is not None:
                st = decode(reply.ok.payload.to_bytes(), ServiceStatus)
    frames, hands = rec.frames, rec.hands
    print(f"{video}: {len(frames)}/{n_frames} frames, {len(hands)} hands, "
          f"{sum(h.detected for h in hands)} detected; handpose status {st.details if st else None}")
    # paced in real time, capture skips the frames it is late for on a loaded machine, as a live camera would;
    # what it says it published must all arrive
    published = int(re.search(r"after (\d+) frames", capture.output).group(1))
    assert published >= 0.6 * n_frames, f"{published} of {n_frames} frames published\n{capture.output}"
    assert len(frames) >= 0.95 * published, f"{len(frames)} of {published} published frames arrived"
    # published at the video's own rate, not as fast as possible
    span = frames[-1].header.capture_time - frames[0].header.capture_time
    assert 0.8 * (n_frames - 1) / fps < span < 2.0 * (n_frames - 1) / fps, span
    # latest-only: a frame that arrives while the models still work on the last one replaces it. MediaPipe Tasks
    # runs on one thread, ~30 ms per 1280x720 frame here against a 33 ms period, so under load it skips more
    keeps_up = 0.8 if backend == "litert" else 0.5
    assert len(hands) >= keeps_up * len(frames), f"{len(hands)} hands for {len(frames)} frames"
    seqs = [h.header.seq for h in hands]
    times = [h.header.capture_time for h in hands]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False)), "hands out of order"
    assert all(b > a for a, b in zip(times, times[1:], strict=False)), "frames out of order"
    frame_times = {f.header.capture_time for f in frames}
    assert all(t in frame_times for t in times), "a Hand whose capture time is no published frame's"
    lat = []
    for h in hands:
        c, hp = h.header.stamps["capture"], h.header.stamps["handpose"]
        assert h.header.capture_time <= c <= hp and hp - c < 2.0, h.header
        lat.append(hp - c)
    assert statistics.median(lat) < 0.25, f"median capture->hand {statistics.median(lat):.3f} s"
    detected = [h for h in hands if h.detected]
    assert len(detected) >= VIDEOS[video] * len(hands), f"{len(detected)} of {len(hands)} with a hand"
    for h in detected:
        px = h.landmarks_px.numpy()
        assert (px[:, 0] > -0.05 * h.image_width).all() and (px[:, 0] < 1.05 * h.image_width).all()
        assert (px[:, 1] > -0.05 * h.image_height).all() and (px[:, 1] < 1.05 * h.image_height).all()
        assert (h.image_width, h.image_height) == (frames[0].width, frames[0].height)
    with_pose = [h for h in detected if h.pose is not None and h.pose.valid]
    assert len(with_pose) >= 0.9 * len(detected)
    assert all(h.depth_source is DepthSource.PALM_SIZE for h in with_pose)  # a video has no depth
    z = np.array([h.pose.position[2] for h in with_pose])
    assert np.isfinite(z).all() and (z > 0.05).all() and (z < 5).all()
    # the service counts a frame after publishing its Hand, so its count may lag ours by the last one
    assert st is not None and st.details["frames"] >= len(hands) - 1 and st.details["detected"] >= len(detected) - 1
    assert f"on {backend}" in handpose.output, "the service does not say which backend runs the models"
    assert handpose.terminate() == 0


def test_jpeg_frames_and_a_broken_frame(mesh: Mesh, shared: Path, hand_model: Path) -> None:
    """JPEG colour is decoded; a frame whose JPEG is broken is counted and dropped, and the stream goes on."""
    from common.bus import Bus
    from services.capture.core import build_frame, resolve_intrinsics

    got = threading.Condition()
    hands: list[Hand] = []

    def on_hand(sample: zenoh.Sample) -> None:
        with got:
            hands.append(decode(sample.payload.to_bytes(), Hand))
            got.notify_all()

    def status(session: zenoh.Session) -> ServiceStatus:
        for reply in session.get(mesh.cfg.keys.status("handpose"), timeout=5.0):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), ServiceStatus)
        raise AssertionError("no status from handpose")

    img = cv2.imread(str(shared / "hands" / "five" / "hagrid_palm.png"))
    h, w = img.shape[:2]
    ok, jpeg = cv2.imencode(".jpg", img)
    assert ok
    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.HAND), on_hand)
        handpose = mesh.start("handpose", "--no-video-mode", env=mesh.env(OMNIRACE_HAND_MODEL=str(hand_model)))
        pub = Bus(s, mesh.cfg).publisher(Stream.FRAME)
        intr = resolve_intrinsics(w, h)

        def answered(frame) -> Hand:
            # the first publications may race the discovery of the new subscriber: resend until answered
            end = time.monotonic() + 30.0
            with got:
                while True:
                    match = [x for x in hands if x.header.capture_time == frame.header.capture_time]
                    if match:
                        return match[0]
                    assert time.monotonic() < end, handpose.output
                    pub.put(frame)
                    got.wait(1.0)

        first = answered(build_frame("test", 1, jpeg=jpeg.tobytes(), size=(w, h), intrinsics=intr))
        pub.put(build_frame("test", 2, jpeg=b"\xff\xd8 broken", size=(w, h), intrinsics=intr))
        end = time.monotonic() + 15.0
        while (st := status(s)).rejected < 1:
            assert time.monotonic() < end, f"the broken frame was not counted: {st}"
            with got:
                got.wait(0.1)
        second = answered(build_frame("test", 3, jpeg=jpeg.tobytes(), size=(w, h), intrinsics=intr))
        st = status(s)
    for hand in (first, second):
        assert hand.detected and hand.pose is not None and hand.pose.valid
        assert (hand.image_width, hand.image_height) == (w, h)
    assert st.rejected == 1 and st.details["bad_frames"] == 1 and "JPEG" in st.last_error
    assert handpose.terminate() == 0
