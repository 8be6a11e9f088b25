"""The capture service as a real process on a private Zenoh mesh: synthetic, image folder, JPEG, loop, errors."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import zenoh

from common.keys import Stream
from common.messages import ColorFormat, Frame, ServiceStatus, decode
from tests.support import REPO, Mesh


class Collector:
    """Decodes every Frame of the mesh; `wait(n)` blocks until n have arrived."""

    def __init__(self) -> None:
        self.frames: list[Frame] = []
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        f = decode(sample.payload.to_bytes(), Frame)
        with self._cond:
            self.frames.append(f)
            self._cond.notify_all()

    def wait(self, n: int, timeout: float = 30.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.frames) >= n, timeout)


def status(session: zenoh.Session, mesh: Mesh, service: str) -> ServiceStatus:
    for reply in session.get(mesh.cfg.keys.status(service), timeout=5.0):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), ServiceStatus)
    raise AssertionError(f"no status from {service}")


def test_synthetic_source_publishes_frames_with_depth(mesh: Mesh) -> None:
    col = Collector()
    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), col)
        proc = mesh.start("capture", "--source", "synthetic", "--fps", "30", "--width", "320", "--height", "240")
        assert col.wait(6), proc.output
        status(s, mesh, "capture")  # a status reply in between must not make a gap in the frame numbers
        assert col.wait(12), proc.output
        st = status(s, mesh, "capture")  # counted after each put: it may lag the frames seen by one
    f = col.frames[-1]
    assert f.source == "synthetic" and (f.width, f.height) == (320, 240) and f.color_format is ColorFormat.BGR8
    assert f.depth is not None and f.depth.numpy().shape == (240, 320) and (f.depth.numpy() == 0).any()
    assert f.intrinsics is not None and f.intrinsics.width == 320
    seqs = [x.header.seq for x in col.frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "frames numbered with gaps or out of order"
    assert st.details["source"] == "synthetic" and st.details["frames"] >= 10 and st.details["fps"] > 0
    assert "drops" in st.details and st.published >= 10
    assert proc.terminate() == 0


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))


def test_image_folder_plays_every_image_in_order_then_stops(mesh: Mesh, shared: Path) -> None:
    folder = shared / "hands" / "four"
    files = _images(folder)
    col = Collector()
    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), col)
        # a slow rate: frames are latest-only (congestion DROP), so a loaded machine may drop a 20 fps burst
        proc = mesh.start("capture", "--source", f"images:{folder}", "--fps", "4")
        assert proc.proc.wait(30) == 0, proc.output
        assert col.wait(len(files), 5.0), f"{len(col.frames)} of {len(files)} frames"
    assert len(col.frames) == len(files)
    for f, p in zip(col.frames, files, strict=True):
        assert np.array_equal(f.color.numpy(), cv2.imread(str(p))), p.name
        assert f.depth is None and f.intrinsics is not None and f.intrinsics.width == f.width
    assert "end of images:four" in proc.output


def test_mirror_flips_colour_and_depth(mesh: Mesh) -> None:
    plain, mirrored = Collector(), Collector()
    with mesh.session() as s:
        sub = s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), plain)
        proc = mesh.start("capture", "--source", "synthetic", "--fps", "10", "--width", "96", "--height", "64")
        assert plain.wait(3), proc.output
        assert proc.terminate() == 0
        sub.undeclare()
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), mirrored)
        proc = mesh.start("capture", "--source", "synthetic", "--fps", "10", "--width", "96", "--height", "64",
                          "--mirror")
        assert mirrored.wait(1), proc.output
        assert proc.terminate() == 0
    b = mirrored.frames[0]
    # the synthetic source is deterministic: the mirrored run's first frame is one of the plain run's, flipped
    a = next((f for f in plain.frames if np.array_equal(b.color.numpy(), f.color.numpy()[:, ::-1])), None)
    assert a is not None and not np.array_equal(b.color.numpy(), a.color.numpy())
    assert np.array_equal(b.depth.numpy(), a.depth.numpy()[:, ::-1])
    assert b.intrinsics.cx == 95 - a.intrinsics.cx


def test_jpeg_and_loop(mesh: Mesh, shared: Path) -> None:
    folder = shared / "hands" / "five"
    files = _images(folder)
    col = Collector()
    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), col)
        proc = mesh.start("capture", "--source", f"images:{folder}", "--fps", "30", "--loop", "--jpeg",
                          "--jpeg-quality", "90")
        assert col.wait(2 * len(files) + 1), proc.output
        st = status(s, mesh, "capture")
    assert st.details["loops"] >= 2 and st.details["jpeg"] is True
    for f in col.frames[: 2 * len(files)]:
        assert f.color_format is ColorFormat.JPEG and f.color is None
    for k, p in enumerate(files * 2):
        img = cv2.imdecode(np.frombuffer(col.frames[k].jpeg, np.uint8), cv2.IMREAD_COLOR)
        ref = cv2.imread(str(p))
        assert img.shape == ref.shape and np.abs(img.astype(int) - ref).mean() < 8, p.name
    assert proc.terminate() == 0


def _run(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.capture", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=60)


def test_missing_or_unreadable_sources_fail_with_one_line(mesh: Mesh, tmp_path: Path) -> None:
    env = mesh.env()
    r = _run("--source", f"video:{tmp_path / 'nope.mp4'}", env=env)
    errors = [line for line in r.stderr.splitlines() if " ERROR " in line]  # said once, in the log
    assert r.returncode == 1 and len(errors) == 1
    assert errors[0].endswith(f"omnirace.capture: video {tmp_path / 'nope.mp4'}: no such file"), r.stderr
    fake = tmp_path / "fake.mp4"
    fake.write_text("not a video")
    r = _run("--source", f"video:{fake}", env=env)
    errors = [line for line in r.stderr.splitlines() if " ERROR " in line]
    assert r.returncode == 1 and len(errors) == 1 and "omnirace.capture: video:fake.mp4:" in errors[0], r.stderr
    r = _run("--source", f"images:{tmp_path}", env=env)
    assert r.returncode == 1 and "no image files" in r.stderr
    r = _run("--source", "webcam:17", env=env)
    assert r.returncode == 1 and "capture: webcam:17: cannot open" in r.stderr
    r = _run("--source", "tape:x", env=env)
    assert r.returncode == 2 and "--source" in r.stderr and "webcam:N" in r.stderr


def test_auto_without_a_camera_falls_back_to_synthetic_with_a_warning(mesh: Mesh) -> None:
    from services.capture.sources import realsense_attached, webcam_available

    if realsense_attached() or webcam_available(0):
        import pytest

        pytest.skip("a camera is attached: auto would pick it")
    col = Collector()
    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), col)
        proc = mesh.start("capture", "--width", "160", "--height", "120")
        assert col.wait(3), proc.output
    assert col.frames[0].source == "synthetic" and "SYNTHETIC" in proc.output
    assert proc.terminate() == 0


def test_realsense_needs_its_package_or_a_camera(mesh: Mesh, tmp_path: Path) -> None:
    import importlib.util

    import pytest

    env = mesh.env()
    if importlib.util.find_spec("pyrealsense2") is None:
        r = _run("--source", "realsense", env=env)
        assert r.returncode == 1 and "capture: RealSense support is not available" in r.stderr
        assert "libusb-1.0-0" in r.stderr
        pytest.skip("pyrealsense2 is not installed: live RealSense and .bag playback not exercised")
    from services.capture.sources import realsense_attached

    r = _run("--source", f"bag:{tmp_path / 'none.bag'}", env=env)
    assert r.returncode == 1 and "no such file" in r.stderr
    if not realsense_attached():
        pytest.skip("no RealSense camera attached")
    col = Collector()
    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), col)
        proc = mesh.start("capture", "--source", "realsense")
        assert col.wait(10), proc.output
    f = col.frames[-1]
    assert f.depth is not None and f.intrinsics is not None and (f.width, f.height) == (848, 480)
    proc.terminate()


def test_realtime_paces_a_recording_and_no_realtime_does_not(mesh: Mesh, shared: Path) -> None:
    folder = shared / "hands" / "rock"
    n = len(_images(folder))
    spans = {}
    with mesh.session() as s:
        for flag in ("--realtime", "--no-realtime"):
            col = Collector()
            sub = s.declare_subscriber(mesh.cfg.keys.stream(Stream.FRAME), col)
            proc = mesh.start("capture", "--source", f"images:{folder}", "--fps", "4", flag)
            assert proc.proc.wait(30) == 0, proc.output
            assert col.wait(n, 5.0)
            sub.undeclare()
            spans[flag] = col.frames[-1].header.capture_time - col.frames[0].header.capture_time
    assert spans["--realtime"] >= 0.9 * (n - 1) / 4  # 4 frames/s of media time
    assert spans["--no-realtime"] < 0.5 * (n - 1) / 4
