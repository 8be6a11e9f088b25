"""Frame sources behind one small protocol: RealSense (live or `.bag`), OpenCV webcam or video, image folder,
synthetic. Each `open_*` raises `StartupError` with one line when the device or file cannot be used.

RealSense needs `pyrealsense2` (PyPI), which needs Debian's `libusb-1.0-0` to import; it also plays `.bag`
recordings without a camera.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from common.messages import Intrinsics
from common.service import StartupError
from services.capture.core import DEFAULT_FPS, SourceKind, SourceSpec

log = logging.getLogger("omnirace.capture.sources")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")
REALSENSE_HINT = "install pyrealsense2 (pip) and Debian's libusb-1.0-0"


@dataclass
class Captured:
    bgr: np.ndarray  # uint8 HxWx3
    media_time: float  # seconds on the source's own clock (recordings are paced by it)
    depth: np.ndarray | None = None  # uint16 HxW aligned to colour, 0 = unknown
    depth_scale: float = 0.001
    intrinsics: Intrinsics | None = None  # None: the service's configured intrinsics apply


class FrameSource(Protocol):
    name: str
    nominal_fps: float
    recorded: bool  # frames come from storage: pace them by media_time (a live camera paces itself)

    def read(self) -> Captured | None:
        """The next frame; None at the end of a recording. Raises RuntimeError when a live device fails."""
        ...

    def rewind(self) -> bool:
        """Start a recording again; False if this source cannot."""
        ...

    def close(self) -> None: ...


# ---------------------------------------------------------------------------------------------------------
# OpenCV


class OpenCVSource:
    """A webcam (index) or a video file through cv2.VideoCapture; no depth."""

    def __init__(self, target: int | Path, width: int, height: int, fps: float):
        self.recorded = isinstance(target, Path)
        if self.recorded:
            path = Path(target)
            if not path.is_file():
                raise StartupError(f"video {path}: no such file")
            self.name = f"video:{path.name}"
            self._cap = cv2.VideoCapture(str(path))
        else:
            self.name = f"webcam:{target}"
            self._cap = cv2.VideoCapture(int(target))
            if self._cap.isOpened():
                self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
                self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
                if fps > 0:
                    self._cap.set(cv2.CAP_PROP_FPS, fps)
        if not self._cap.isOpened():
            self._cap.release()
            raise StartupError(f"{self.name}: cannot open (no such camera, or not a readable video)")
        own = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.nominal_fps = own if math.isfinite(own) and 1.0 <= own <= 1000.0 else DEFAULT_FPS
        self._index = 0
        self._first = self._read_raw()
        if self._first is None:
            self._cap.release()
            raise StartupError(f"{self.name}: opened but delivers no frame")

    def _read_raw(self) -> np.ndarray | None:
        ok, img = self._cap.read()
        if not ok or img is None:
            return None
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return img

    def read(self) -> Captured | None:
        if self._first is not None:
            img, self._first = self._first, None
        else:
            img = self._read_raw()
            if img is None:
                if self.recorded:
                    return None
                raise RuntimeError(f"{self.name} stopped delivering frames")
        t = self._index / self.nominal_fps
        self._index += 1
        return Captured(bgr=img, media_time=t)

    def rewind(self) -> bool:
        if not self.recorded:
            return False
        ok = bool(self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0))
        self._index = 0
        return ok

    def close(self) -> None:
        self._cap.release()


# ---------------------------------------------------------------------------------------------------------


class ImageFolderSource:
    """The images of a folder in name order, as frames at `fps`; unreadable files are skipped with a warning."""

    recorded = True

    def __init__(self, folder: Path, fps: float):
        if not folder.is_dir():
            raise StartupError(f"images {folder}: no such folder")
        self.files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        if not self.files:
            raise StartupError(f"images {folder}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        self.name = f"images:{folder.name}"
        self.nominal_fps = fps if fps > 0 else DEFAULT_FPS
        self._i = 0
        self._n = 0
        self.unreadable = 0

    def read(self) -> Captured | None:
        while self._i < len(self.files):
            path = self.files[self._i]
            self._i += 1
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                self.unreadable += 1
                log.warning("skipping unreadable image %s", path)
                continue
            t = self._n / self.nominal_fps
            self._n += 1
            return Captured(bgr=img, media_time=t)
        return None

    def rewind(self) -> bool:
        self._i = 0
        self._n = 0
        return True

    def close(self) -> None:
        pass


class SyntheticSource:
    """A moving test pattern with aligned depth: lets the pipeline start with no camera (no hand in it)."""

    recorded = True
    name = "synthetic"

    def __init__(self, width: int, height: int, fps: float, intrinsics: Intrinsics):
        self.width, self.height = width, height
        self.nominal_fps = fps if fps > 0 else DEFAULT_FPS
        self.intrinsics = intrinsics
        yy, xx = np.mgrid[0:height, 0:width]
        self._xx, self._yy = xx.astype(np.float32), yy.astype(np.float32)
        base = np.zeros((height, width, 3), np.uint8)
        base[..., 0] = (xx * 255 // max(1, width - 1)).astype(np.uint8)
        base[..., 1] = (yy * 255 // max(1, height - 1)).astype(np.uint8)
        base[..., 2] = 96
        self._base = base
        self._n = 0

    def read(self) -> Captured:
        t = self._n / self.nominal_fps
        self._n += 1
        cx = self.width * (0.5 + 0.3 * math.sin(2 * math.pi * 0.2 * t))
        cy = self.height * 0.5
        r = self.height / 6
        disc = (self._xx - cx) ** 2 + (self._yy - cy) ** 2 < r * r
        img = self._base.copy()
        img[disc] = (230, 230, 230)
        depth = np.full((self.height, self.width), 1500, np.uint16)  # a wall at 1.5 m
        depth[disc] = 600  # a disc at 0.6 m
        depth[:: 7, :: 11] = 0  # holes, like a real depth camera's
        return Captured(bgr=img, media_time=t, depth=depth, depth_scale=0.001, intrinsics=self.intrinsics)

    def rewind(self) -> bool:
        self._n = 0
        return True

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------------------
# RealSense


def _import_rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise StartupError(f"RealSense support is not available ({e}): {REALSENSE_HINT}") from None
    return rs


def realsense_attached() -> bool:
    try:
        rs = _import_rs()
        return len(rs.context().query_devices()) > 0
    except (StartupError, RuntimeError):
        return False


class RealSenseSource:
    """A RealSense camera (colour + depth aligned to colour) or a `.bag` recording played without real time."""

    def __init__(self, width: int, height: int, fps: float, bag: Path | None = None):
        rs = _import_rs()
        self._rs = rs
        self.recorded = bag is not None
        self.name = f"bag:{bag.name}" if bag is not None else "realsense"
        if bag is not None and not bag.is_file():
            raise StartupError(f"bag {bag}: no such file")
        self._pipe = rs.pipeline()
        self._conf = rs.config()
        if bag is not None:
            self._conf.enable_device_from_file(str(bag), repeat_playback=False)
        else:
            rate = int(fps) if fps > 0 else 30
            self._conf.enable_stream(rs.stream.color, width, height, rs.format.bgr8, rate)
            self._conf.enable_stream(rs.stream.depth, width, height, rs.format.z16, rate)
        profile = self._start()
        try:
            self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        except RuntimeError:  # a recording without depth
            self.depth_scale = 0.001
        cprof = profile.get_stream(rs.stream.color).as_video_stream_profile()
        i = cprof.get_intrinsics()
        self.intrinsics = Intrinsics(width=i.width, height=i.height, fx=i.fx, fy=i.fy, cx=i.ppx, cy=i.ppy)
        self.nominal_fps = float(cprof.fps())
        self._align = rs.align(rs.stream.color)
        self._t0: float | None = None

    def _start(self) -> Any:
        try:
            profile = self._pipe.start(self._conf)
        except RuntimeError as e:
            raise StartupError(f"{self.name}: cannot start ({e})") from None
        if self.recorded:
            # we pace by the recording's own timestamps; real-time playback would drop frames when we are slow
            profile.get_device().as_playback().set_real_time(False)
        return profile

    def read(self) -> Captured | None:
        while True:
            try:
                frames = self._pipe.wait_for_frames(5000)
            except RuntimeError as e:
                if self.recorded:
                    return None  # the recording ended
                raise RuntimeError(f"{self.name}: no frames ({e})") from None
            frames = self._align.process(frames)
            color, depth = frames.get_color_frame(), frames.get_depth_frame()
            if color:
                break
        t_ms = float(color.get_timestamp())
        if self._t0 is None:
            self._t0 = t_ms
        bgr = np.asanyarray(color.get_data()).copy()
        if bgr.ndim == 3 and color.get_profile().format() == self._rs.format.rgb8:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_RGB2BGR)
        d = np.asanyarray(depth.get_data()).copy() if depth else None
        return Captured(bgr=bgr, media_time=(t_ms - self._t0) / 1000.0, depth=d, depth_scale=self.depth_scale,
                        intrinsics=self.intrinsics)

    def rewind(self) -> bool:
        if not self.recorded:
            return False
        self.close()
        self._start()  # a fresh start plays the file from its beginning
        self._t0 = None
        return True

    def close(self) -> None:
        try:
            self._pipe.stop()
        except RuntimeError:
            pass


# ---------------------------------------------------------------------------------------------------------


def webcam_available(index: int = 0) -> bool:
    cap = cv2.VideoCapture(index)
    try:
        return bool(cap.isOpened() and cap.read()[0])
    finally:
        cap.release()


def open_source(spec: SourceSpec, width: int, height: int, fps: float, intrinsics: Intrinsics) -> FrameSource:
    """Open the source `spec` names; AUTO: a RealSense if attached, else webcam 0, else synthetic (warned)."""
    kind = spec.kind
    if kind is SourceKind.AUTO:
        if realsense_attached():
            kind = SourceKind.REALSENSE
        elif webcam_available(0):
            return OpenCVSource(0, width, height, fps)
        else:
            log.warning("no RealSense and no webcam found: using the SYNTHETIC source (no hand in it); "
                        "pass --source to choose a camera or a recording")
            kind = SourceKind.SYNTHETIC
    if kind is SourceKind.REALSENSE:
        return RealSenseSource(width, height, fps)
    if kind is SourceKind.BAG:
        return RealSenseSource(width, height, fps, bag=spec.path)
    if kind is SourceKind.WEBCAM:
        return OpenCVSource(spec.index, width, height, fps)
    if kind is SourceKind.VIDEO:
        assert spec.path is not None
        return OpenCVSource(spec.path, width, height, fps)
    if kind is SourceKind.IMAGES:
        assert spec.path is not None
        return ImageFolderSource(spec.path, fps)
    return SyntheticSource(width, height, fps, intrinsics)
