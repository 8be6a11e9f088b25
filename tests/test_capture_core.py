"""The pure capture core: source specs, pacing, drops, intrinsics, frame building."""

from __future__ import annotations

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
