"""The pure capture core: source specs, pacing, drops, intrinsics, frame building."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from common.messages import ColorFormat, Frame, decode, encode
from services.capture.core import (
    Pacer,
    RateStats,
    SourceKind,
    SourceSpec,
    build_frame,
    gap_drops,
    parse_source,
    resolve_intrinsics,
)


@pytest.mark.parametrize(
    "text,spec",
    [
        ("auto", SourceSpec(SourceKind.AUTO)),
        ("realsense", SourceSpec(SourceKind.REALSENSE)),
        ("synthetic", SourceSpec(SourceKind.SYNTHETIC)),
        ("webcam", SourceSpec(SourceKind.WEBCAM, index=0)),
        ("webcam:2", SourceSpec(SourceKind.WEBCAM, index=2)),
        ("video:/tmp/a b.mp4", SourceSpec(SourceKind.VIDEO, path=Path("/tmp/a b.mp4"))),
        ("bag:rec.bag", SourceSpec(SourceKind.BAG, path=Path("rec.bag"))),
        ("IMAGES:/data/x", SourceSpec(SourceKind.IMAGES, path=Path("/data/x"))),
        ("video:C:/clips/x.mp4", SourceSpec(SourceKind.VIDEO, path=Path("C:/clips/x.mp4"))),
    ],
)
def test_parse_source(text: str, spec: SourceSpec) -> None:
    assert parse_source(text) == spec


@pytest.mark.parametrize("text", ["camera", "webcam:x", "video:", "video", "realsense:1", "", "images:"])
def test_parse_source_rejects_with_the_syntax(text: str) -> None:
    with pytest.raises(ValueError) as e:
        parse_source(text)
    assert text.split(":")[0].lower() in str(e.value) or "source" in str(e.value)


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_pacer_follows_media_time_and_flags_late_frames() -> None:
    clock = FakeClock()
    p = Pacer(clock=clock)
    assert p.due(5.0) == 100.0  # the first frame anchors
    assert p.due(5.04) == pytest.approx(100.04)
    clock.t = 100.03
    assert not p.late(5.04, 0.04)
    clock.t = 100.2
    assert p.late(5.08, 0.04)  # due 100.08, 120 ms late > one period
    p.restart()
    assert p.due(0.0) == 100.2
    fast = Pacer(speed=2.0, clock=clock)
    fast.due(0.0)
    assert fast.due(1.0) == pytest.approx(100.7)


def test_rates_and_gaps() -> None:
    s = RateStats(window_s=1.0)
    for i in range(31):
        s.tick(10.0 + i / 30)
    assert s.fps(11.0) == pytest.approx(30.0, rel=1e-6)
    assert s.frames == 31
    assert gap_drops(None, 1.0, 1 / 30) == 0
    assert gap_drops(1.0, 1.0 + 1 / 30, 1 / 30) == 0
    assert gap_drops(1.0, 1.0 + 4 / 30, 1 / 30) == 3


def test_intrinsics_explicit_or_from_fov() -> None:
    i = resolve_intrinsics(848, 480, fx=600.0)
    assert (i.fx, i.fy, i.cx, i.cy) == (600.0, 600.0, 424.0, 240.0)
    j = resolve_intrinsics(640, 480, hfov_deg=90.0)
    assert j.fx == pytest.approx(320.0) and j.cx == 320.0


def test_build_frame_raw_and_jpeg_round_trip() -> None:
    bgr = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    f = build_frame("synthetic", 7, bgr=bgr, depth=depth, intrinsics=resolve_intrinsics(64, 48), capture_time=12.5)
    back = decode(encode(f), Frame)
    assert back.color_format is ColorFormat.BGR8 and np.array_equal(back.color.numpy(), bgr)
    assert np.array_equal(back.depth.numpy(), depth) and back.header.capture_time == 12.5 and back.header.seq == 7
    assert "capture" in back.header.stamps
    j = build_frame("x", 1, jpeg=b"\xff\xd8fake", size=(64, 48))
    assert decode(encode(j), Frame).jpeg == b"\xff\xd8fake"
    with pytest.raises(ValueError):
        build_frame("x", 1, bgr=bgr, depth=depth[:10])
    with pytest.raises(ValueError):
        build_frame("x", 1, bgr=bgr[..., 0])


def test_a_recorded_frame_is_read_when_it_is_nearly_due_not_right_after_the_last_one() -> None:
    import threading
    import time
    from types import SimpleNamespace

    from services.capture.main import CaptureConfig, Capturer
    from services.capture.sources import Captured

    fps, n = 20.0, 8
    reads: list[float] = []
    puts: list[float] = []

    class Source:  # a recording whose reads take 5 ms
        name, recorded, nominal_fps = "fake", True, fps

        def __init__(self) -> None:
            self.i = 0

        def read(self) -> Captured | None:
            reads.append(time.monotonic())
            time.sleep(0.005)
            if self.i >= n:
                return None
            self.i += 1
            return Captured(bgr=np.zeros((48, 64, 3), np.uint8), media_time=(self.i - 1) / fps)

        def rewind(self) -> bool:
            return False

    stop = threading.Event()
    pub = SimpleNamespace(matching=True, put=lambda frame: puts.append(time.monotonic()))
    ctx = SimpleNamespace(stop=stop, log=logging.getLogger("test"))
    Capturer(ctx, CaptureConfig(wait_subscriber_s=0), Source(), pub).run()
    assert len(puts) == n
    period = 1 / fps
    # from the second frame on, the read starts about one read's time (plus margin) before the frame is due,
    # so the whole period after a publish is left to the frame's consumers
    for prev_put, read in zip(puts[:-1], reads[1:n], strict=True):
        assert read - prev_put > period - 0.025, (read - prev_put)
    assert all(b - a == pytest.approx(period, abs=0.01) for a, b in zip(puts[:-1], puts[1:], strict=True))
