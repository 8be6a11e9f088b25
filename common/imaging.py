"""Camera frames as JPEG images for viewers (the dashboard's page, the Foxglove relay and export): a JPEG frame
narrow enough goes as it is; anything else is decoded (at a reduced scale where the decoder can), downscaled and
re-encoded. The size an image gets is `fit_width`'s, a pure function, so that whoever draws on the image (hand
landmarks) can scale to it without the image in hand.

OpenCV (the vision extra) is imported on first need only: without it, narrow JPEG frames still pass.
"""

from __future__ import annotations

import logging
import os
from typing import Any

from common.messages import ColorFormat, Frame, MessageError

# OpenCV's own guard, read when it is imported: a JPEG whose header claims more pixels (at the scale it is decoded
# at) is refused before any allocation. A frame is decoded at the smallest scale that keeps it at least as wide as
# asked, so a true one never needs more than twice the width asked across (or this, whichever is more).
MIN_DECODE_SIDE = 2048


def fit_width(width: int, height: int, max_width: int) -> tuple[int, int]:
    """The size of a `width` x `height` image made no wider than `max_width` (0 = any width), aspect kept."""
    if max_width <= 0 or width <= max_width:
        return width, height
    return max_width, max(1, round(height * max_width / width))


class ImageMaker:
    """A frame -> (jpeg, width, height) no wider than `max_width` (0 = as captured), at `fit_width`'s size."""

    def __init__(self, max_width: int, quality: int, log: logging.Logger):
        self.max_width = max_width
        self.quality = quality
        self.log = log
        self.decode_pixels = max(MIN_DECODE_SIDE, 2 * max_width) ** 2
        self._cv2: Any = None
        self._missing = False

    @property
    def available(self) -> bool:
        """Whether frames other than narrow JPEGs can be made (OpenCV is there)."""
        return self._opencv() is not None

    def _opencv(self) -> Any:
        if self._cv2 is None and not self._missing:
            os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(self.decode_pixels))
            try:
                import cv2
            except ImportError:
                self._missing = True
                self.log.warning("no OpenCV (install omnirace[vision]): only JPEG frames that need no downscaling "
                                 "are shown")
                return None
            self._cv2 = cv2
        return self._cv2

    def make(self, frame: Frame) -> tuple[bytes, int, int] | None:
        """(jpeg, width, height), or None when it cannot be made here. Raises `MessageError` for a JPEG frame
        that does not decode (bad input, not a bug)."""
        width, height = fit_width(frame.width, frame.height, self.max_width)
        if frame.color_format is ColorFormat.JPEG and width == frame.width and frame.jpeg is not None:
            return bytes(frame.jpeg), frame.width, frame.height
        cv2 = self._opencv()
        if cv2 is None:
            return None
        import numpy as np

        if frame.color_format is ColorFormat.JPEG:
            # the decoder scales by 1/2, 1/4 or 1/8 as it decodes: the largest that stays at least as wide as asked
            scale, mode = next(((f, flag) for f, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8),
                                                          (4, cv2.IMREAD_REDUCED_COLOR_4),
                                                          (2, cv2.IMREAD_REDUCED_COLOR_2))
                                if frame.width // f >= width), (1, cv2.IMREAD_COLOR))
            try:
                img = cv2.imdecode(np.frombuffer(frame.jpeg, dtype=np.uint8), mode)
            except cv2.error:  # OpenCV's pixel guard
                img = None
            if img is None:
                raise MessageError("a JPEG frame that does not decode, or claims more pixels than a frame has")
            expected = (-(-frame.height // scale), -(-frame.width // scale))
            if img.shape[:2] != expected:
                raise MessageError(f"a JPEG of {img.shape[1] * scale}x{img.shape[0] * scale} in a frame stating "
                                   f"{frame.width}x{frame.height}")
        elif frame.color is not None:
            img = frame.color.numpy()
        else:
            return None
        if img.shape[1] != width or img.shape[0] != height:
            img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return buf.tobytes(), width, height
