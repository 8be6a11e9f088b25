"""Geometry of MediaPipe's two-stage hand pipeline, as plain numpy (no runtime, no OpenCV).

The palm detector sees the whole image letterboxed to a square; each palm becomes a rotated square region of
interest (ROI) that the landmark model sees at 224x224; on the next frame the ROI comes from the previous
landmarks, so the detector only runs when a hand is lost. The constants are those of the MediaPipe hand graphs
the models were trained for (SSD anchors of palm_detection_full, the palm->hand and landmarks->hand ROI
transformations); changing them changes what the models are shown.

Rectangles are `Roi`s in pixels of the source image. Rotations are radians, positive = counter-clockwise on the
screen as MediaPipe defines them (image y points down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DETECTOR_SIZE = 192
LANDMARK_SIZE = 224
NUM_KEYPOINTS = 7  # palm keypoints: 0 wrist centre, 2 middle-finger knuckle (the rotation vector)
DETECTOR_STRIDES = (8, 16, 16, 16)
# palm box -> hand ROI, and previous landmarks -> next ROI (MediaPipe's hand graph transformations)
PALM_TO_HAND = (2.6, -0.5)
LANDMARKS_TO_HAND = (2.0, -0.1)
# the landmarks that span the palm, used for the tracking ROI (wrist, thumb base and the finger bases and PIPs)
ROI_LANDMARKS = (0, 1, 2, 3, 5, 6, 9, 10, 13, 14, 17, 18)


@dataclass(frozen=True)
class Roi:
    """A rotated rectangle in pixels: centre, width, height, rotation (radians)."""

    cx: float
    cy: float
    w: float
    h: float
    rotation: float

    def corners(self) -> np.ndarray:
        """(4, 2) pixel corners: top-left, top-right, bottom-right, bottom-left of the rotated rectangle."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        local = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * (self.w, self.h)
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + (self.cx, self.cy)

    def valid(self) -> bool:
        return all(math.isfinite(v) for v in (self.cx, self.cy, self.w, self.h, self.rotation)) and \
            self.w > 1.0 and self.h > 1.0

    def crop_matrix(self, size: int) -> np.ndarray:
        """2x3 affine map from source pixels to a size x size crop of this ROI (for cv2.warpAffine)."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        sx, sy = size / self.w, size / self.h
        # inverse rotation about the centre, then scale, then move the centre to the crop's middle
        a = np.array([[c * sx, s * sx], [-s * sy, c * sy]])
        t = np.array([size / 2, size / 2]) - a @ np.array([self.cx, self.cy])
        return np.hstack([a, t[:, None]]).astype(np.float64)

    def to_image(self, pts: np.ndarray, size: int) -> np.ndarray:
        """Points (N, 2) in crop pixels (0..size) back to source pixels."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        local = (np.asarray(pts, np.float64) / size - 0.5) * (self.w, self.h)
        return local @ np.array([[c, -s], [s, c]]).T + (self.cx, self.cy)

    def iou(self, other: Roi) -> float:
        """Overlap of the axis-aligned bounds of two ROIs (cheap; enough to tell one hand from another)."""
        a, b = self.corners(), other.corners()
        lo, hi = np.maximum(a.min(0), b.min(0)), np.minimum(a.max(0), b.max(0))
        inter = float(np.prod(np.maximum(hi - lo, 0)))
        area = float(np.prod(a.max(0) - a.min(0)) + np.prod(b.max(0) - b.min(0))) - inter
        return inter / area if area > 0 else 0.0


def normalize_angle(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def vector_rotation(x0: float, y0: float, x1: float, y1: float) -> float:
    """Rotation that turns the image vector (x0,y0)->(x1,y1) to point straight up (MediaPipe's target 90 deg)."""
    return normalize_angle(math.pi / 2 - math.atan2(-(y1 - y0), x1 - x0))


def ssd_anchors(size: int = DETECTOR_SIZE, strides: tuple[int, ...] = DETECTOR_STRIDES) -> np.ndarray:
    """(N, 2) anchor centres in [0, 1] of the palm detector's square input, in its output order.

    Layers that share a stride are one feature map with two anchors per cell per layer (aspect ratio 1 and its
    interpolated scale, both of fixed size), so 192 px gives 24*24*2 + 12*12*6 = 2016 anchors.
    """
    out = []
    i = 0
    while i < len(strides):
        j = i
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
        fm = math.ceil(size / strides[i])
        per_cell = 2 * (j - i)
        ys, xs = np.mgrid[0:fm, 0:fm]
        centres = np.stack([(xs + 0.5) / fm, (ys + 0.5) / fm], axis=-1).reshape(-1, 1, 2)
        out.append(np.repeat(centres, per_cell, axis=1).reshape(-1, 2))
        i = j
    return np.concatenate(out).astype(np.float32)


@dataclass(frozen=True)
class Letterbox:
    """How an image of w x h sits centred in the detector's square input (scale, padding in pixels)."""

    scale: float
    pad_x: float
    pad_y: float

    @classmethod
    def fit(cls, w: int, h: int, size: int = DETECTOR_SIZE) -> Letterbox:
        scale = size / max(w, h)
        return cls(scale, (size - w * scale) / 2, (size - h * scale) / 2)

    def matrix(self) -> np.ndarray:
        return np.array([[self.scale, 0, self.pad_x], [0, self.scale, self.pad_y]], np.float64)

    def to_image(self, pts: np.ndarray) -> np.ndarray:
        """Points in detector-input pixels back to source pixels."""
        return (np.asarray(pts, np.float64) - (self.pad_x, self.pad_y)) / self.scale


@dataclass(frozen=True)
class Palm:
    """One palm detection in source pixels: box centre and size, the seven keypoints, score."""

    cx: float
    cy: float
    w: float
    h: float
    keypoints: np.ndarray
    score: float


def decode_palms(boxes: np.ndarray, scores: np.ndarray, anchors: np.ndarray, letterbox: Letterbox,
                 min_score: float, max_palms: int, size: int = DETECTOR_SIZE, iou_merge: float = 0.3) -> list[Palm]:
    """The detector's raw output ((N, 18) boxes, (N,) logits) -> palms in source pixels, best first.

    Overlapping boxes are merged by score-weighted average (MediaPipe's weighted non-maximum suppression), which
    steadies the box from frame to frame more than keeping the single best would.
    """
    logits = np.clip(np.asarray(scores, np.float64).reshape(-1), -100.0, 100.0)
    prob = 1.0 / (1.0 + np.exp(-logits))
    keep = np.flatnonzero(prob >= min_score)
    if keep.size == 0:
        return []
    raw = np.asarray(boxes, np.float64).reshape(-1, 4 + 2 * NUM_KEYPOINTS)[keep]
    anc = anchors[keep].astype(np.float64) * size
    centre = raw[:, 0:2] + anc
    wh = raw[:, 2:4]
    kps = raw[:, 4:].reshape(-1, NUM_KEYPOINTS, 2) + anc[:, None, :]
    p = prob[keep]
    lo, hi = centre - wh / 2, centre + wh / 2
    order = list(np.argsort(-p))
    palms: list[Palm] = []
    while order and len(palms) < max_palms:
        top = order[0]
        ilo, ihi = np.maximum(lo[top], lo[order]), np.minimum(hi[top], hi[order])
        inter = np.prod(np.maximum(ihi - ilo, 0), axis=1)
        union = np.prod(wh[top]) + np.prod(wh[order], axis=1) - inter
        iou = np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)
        group = [order[k] for k in np.flatnonzero(iou > iou_merge)]
        wgt = p[group] / p[group].sum()
        c = (centre[group] * wgt[:, None]).sum(0)
        s = (wh[group] * wgt[:, None]).sum(0)
        k = (kps[group] * wgt[:, None, None]).sum(0)
        c_img = letterbox.to_image(c[None])[0]
        palms.append(Palm(cx=float(c_img[0]), cy=float(c_img[1]), w=float(s[0] / letterbox.scale),
                          h=float(s[1] / letterbox.scale), keypoints=letterbox.to_image(k), score=float(p[top])))
        gset = set(group)
        order = [o for o in order if o not in gset]
    return palms


def transform(cx: float, cy: float, w: float, h: float, rotation: float, scale: float, shift_y: float) -> Roi:
    """Shift along the ROI's own up axis by shift_y of its height, make it square on its long side, scale."""
    dx = -h * shift_y * math.sin(rotation)
    dy = h * shift_y * math.cos(rotation)
    side = max(w, h) * scale
    return Roi(cx + dx, cy + dy, side, side, rotation)


def palm_roi(palm: Palm) -> Roi:
    """The hand ROI a palm detection implies: upright along wrist -> middle knuckle, grown to hold the fingers."""
    (x0, y0), (x1, y1) = palm.keypoints[0], palm.keypoints[2]
    return transform(palm.cx, palm.cy, palm.w, palm.h, vector_rotation(x0, y0, x1, y1), *PALM_TO_HAND)


def landmarks_roi(px: np.ndarray) -> Roi:
    """The next frame's ROI from this frame's 21 landmarks (pixels): their rotated bounds, grown."""
    pts = np.asarray(px, np.float64)[list(ROI_LANDMARKS)]
    x0, y0 = pts[0]
    # index (5), middle (9) and ring (13) knuckles: the middle counted twice, as MediaPipe's graph does
    mid = (pts[4] + pts[8]) / 2
    x1, y1 = (mid + pts[6]) / 2
    rot = vector_rotation(x0, y0, x1, y1)
    centre = (pts.max(0) + pts.min(0)) / 2
    c, s = math.cos(-rot), math.sin(-rot)
    local = (pts - centre) @ np.array([[c, -s], [s, c]]).T
    lo, hi = local.min(0), local.max(0)
    mid_local = (lo + hi) / 2
    c2, s2 = math.cos(rot), math.sin(rot)
    cx = mid_local[0] * c2 - mid_local[1] * s2 + centre[0]
    cy = mid_local[0] * s2 + mid_local[1] * c2 + centre[1]
    w, h = hi - lo
    return transform(float(cx), float(cy), float(w), float(h), rot, *LANDMARKS_TO_HAND)


def world_to_image_axes(world: np.ndarray, rotation: float) -> np.ndarray:
    """The landmark model's metric landmarks are in the ROI's upright frame: rotate x, y back to the image's."""
    c, s = math.cos(rotation), math.sin(rotation)
    out = np.asarray(world, np.float64).copy()
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0] = c * x - s * y
    out[:, 1] = s * x + c * y
    return out
