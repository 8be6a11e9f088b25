"""A JPEG's dimensions from its header, read before anything decodes it.

A JPEG states its size in its start-of-frame segment, and a decoder allocates for what it states: a few hundred
bytes claiming 16000x16000 cost seconds and gigabytes. Walking the marker segments up to the first SOF is a few
microseconds of pure Python, so the size is checked against a budget (and the Frame's own size) first.
"""

from __future__ import annotations

import struct

SOI = 0xD8
SOS = 0xDA
EOI = 0xD9
# Start-of-frame markers C0..CF carry the size, except C4 (Huffman tables), C8 (reserved) and CC (arithmetic
# conditioning), which share the range.
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM and the restart markers RST0..RST7.
_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})


class JpegError(ValueError):
    """Bytes that are not a JPEG whose size can be read."""


def jpeg_size(data: bytes | memoryview) -> tuple[int, int]:
    """(width, height) from the first start-of-frame segment; `JpegError` if there is none before the scan."""
    buf = memoryview(data)
    n = len(buf)
    if n < 4 or buf[0] != 0xFF or buf[1] != SOI:
        raise JpegError("not a JPEG (no start-of-image marker)")
    i = 2
    while i < n:
        if buf[i] != 0xFF:
            raise JpegError(f"JPEG marker expected at byte {i}")
        while i < n and buf[i] == 0xFF:  # any number of fill bytes may precede a marker
            i += 1
        if i >= n:
            break
        marker = buf[i]
        i += 1
        if marker in _STANDALONE:
            continue
        if marker in (SOS, EOI):
            raise JpegError("JPEG without a frame header before its scan")
        if i + 2 > n:
            break
        (length,) = struct.unpack_from(">H", buf, i)
        if length < 2:
            raise JpegError(f"JPEG segment of length {length} at byte {i}")
        if marker in _SOF:
            if i + 7 > n:
                break
            height, width = struct.unpack_from(">HH", buf, i + 3)  # after the length and the sample precision
            if width == 0 or height == 0:
                raise JpegError(f"JPEG frame header states {width}x{height}")
            return width, height
        i += length
    raise JpegError("truncated JPEG header")


def check_jpeg(data: bytes | memoryview, width: int, height: int, max_pixels: int) -> None:
    """Refuse (`JpegError`) a JPEG whose stated size is not the frame's (`width` x `height`) or above the budget."""
    w, h = jpeg_size(data)
    if w * h > max_pixels:
        raise JpegError(f"JPEG of {w}x{h} exceeds the {max_pixels}-pixel budget")
    if (w, h) != (width, height):
        raise JpegError(f"JPEG of {w}x{h} in a {width}x{height} frame")
