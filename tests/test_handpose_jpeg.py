"""A JPEG frame's size is read from its header and checked before the decoder allocates for it."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from common.messages import ColorFormat, Frame, new_header
from services.handpose import main as handpose_main
from services.handpose.jpeg import JpegError, check_jpeg, jpeg_size
from services.handpose.main import HandposeConfig, decode_color


def _jpeg(w: int, h: int, *flags: int) -> bytes:
    img = (np.arange(h * w * 3) % 253).astype(np.uint8).reshape(h, w, 3)
    ok, buf = cv2.imencode(".jpg", img, list(flags))
    assert ok
    return buf.tobytes()


def _claiming(data: bytes, w: int, h: int) -> bytes:
    """The same bytes with the start-of-frame segment's size replaced: what a decoder bomb looks like."""
    for sof in (b"\xff\xc0", b"\xff\xc2"):
        at = data.find(sof)
        if at > 0:
            b = bytearray(data)
            struct.pack_into(">HH", b, at + 5, h, w)
            return bytes(b)
    raise AssertionError("no SOF in the test JPEG")


def _frame(data: bytes, w: int, h: int) -> Frame:
    return Frame(header=new_header("test", 1), source="test", width=w, height=h, color_format=ColorFormat.JPEG,
                 jpeg=data)


@pytest.mark.parametrize("w, h", [(64, 48), (848, 480), (1, 1), (4095, 3)])
def test_the_size_comes_from_the_header_as_opencv_wrote_it(w, h):
    assert jpeg_size(_jpeg(w, h)) == (w, h)
    assert jpeg_size(_jpeg(w, h, cv2.IMWRITE_JPEG_PROGRESSIVE, 1)) == (w, h)


def test_fill_bytes_and_segments_before_the_frame_header_are_skipped():
    data = _jpeg(32, 16)
    app = b"\xff\xe1" + struct.pack(">H", 2 + 20) + b"\xff\xc0" + b"\x00" * 18  # an APP1 holding a fake SOF
    padded = data[:2] + app + b"\xff\xff\xff" + data[2:]
    assert jpeg_size(padded) == (32, 16)


@pytest.mark.parametrize("data", [b"", b"\xff\xd8", b"not a jpeg at all", b"\xff\xd8\xff\xda\x00\x02",
                                  b"\xff\xd8\xff\xe0\x00", b"\xff\xd8\xff\xe0\x00\x01", b"\xff\xd8\x00\x00"])
def test_bytes_without_a_readable_size_are_refused(data):
    with pytest.raises(JpegError):
        jpeg_size(data)


def test_every_truncation_of_a_jpeg_gives_its_size_or_a_jpeg_error():
    data = _jpeg(8, 8)
    for cut in range(len(data)):
        try:
            assert jpeg_size(data[:cut]) == (8, 8)
        except JpegError:
            pass


def test_a_631_byte_jpeg_claiming_16000x16000_never_reaches_the_decoder(monkeypatch):
    bomb = _claiming(_jpeg(16, 16), 16000, 16000)
    assert len(bomb) < 1000
    calls: list[int] = []
    real = cv2.imdecode

    def spy(buf, flags):
        calls.append(len(buf))
        return real(buf, flags)

    monkeypatch.setattr(handpose_main.cv2, "imdecode", spy)
    budget = HandposeConfig().max_jpeg_pixels
    with pytest.raises(ValueError, match="16000x16000"):
        decode_color(_frame(bomb, 16, 16), budget)
    # a frame that claims the same size as its JPEG, above the budget
    big = _claiming(_jpeg(16, 16), 8192, 8192)
    with pytest.raises(ValueError, match="budget"):
        decode_color(_frame(big, 8192, 8192), budget)
    assert calls == []
    good = _jpeg(64, 48)
    assert decode_color(_frame(good, 64, 48), budget).shape == (48, 64, 3)
    assert calls == [len(good)]


def test_the_frame_size_must_be_the_jpegs():
    with pytest.raises(JpegError, match="64x48 in a 48x64"):
        check_jpeg(_jpeg(64, 48), 48, 64, 4096 * 4096)
    check_jpeg(_jpeg(64, 48), 64, 48, 64 * 48)
    with pytest.raises(JpegError, match="budget"):
        check_jpeg(_jpeg(64, 48), 64, 48, 64 * 48 - 1)
