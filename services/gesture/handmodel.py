"""A parametric 3-D hand: 21 joints in MediaPipe order, posed in front of a camera and projected.

The product's gesture training data comes from here (no one else's dataset ships with it), and the virtual
pilot uses the same model to produce `Hand` messages. Everything is vectorised over a batch of hands.

Hand frame (a right hand; a left hand is its mirror image, x -> -x): origin at the wrist, +x towards the
thumb (radial), +y from the wrist towards the fingers (distal), +z out of the palm (palmar). Flexing a finger
turns it from +y towards +z.

Camera frame: x right, y down, z forward (the optical axis). With roll = pitch = yaw = 0 the hand is upright
in front of the camera, fingers up, palm facing the camera. The pose rotation is
R = Rz(roll) Rx(pitch) Ry(yaw) R0, with the angles about the camera's own axes: roll turns the hand in the image
plane (positive: clockwise as seen in the image), pitch tips the fingers away from the camera, yaw turns the palm
to the image's left. `position` is the palm centre M = (wrist + index MCP + pinky MCP) / 3, the origin of handpose's palm frame
(docs/design.md, Gestures).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from common.geometry import rot_x, rot_y, rot_z
from common.messages import GestureLabel, Handedness, HandLandmark, Intrinsics

L = HandLandmark


class NoneShape(enum.StrEnum):
    """Hand shapes that are none of the eight gestures (they must never become a command)."""

    FIST = "fist"
    CALL = "call"  # thumb and pinky out
    PINCH = "pinch"  # thumb tip on index tip, other fingers curled
    GUN = "gun"  # thumb and index out (an "L")
    GUN2 = "gun2"  # thumb, index and middle out
    PINKIE = "pinkie"  # pinky only
    MIDDLE = "middle"  # middle finger only
    HALF_CLOSED = "half_closed"
    RELAXED = "relaxed"  # fingers loosely curled, more towards the pinky
    THUMB_DOWN = "thumb_down"  # "dislike", or the thumb held sideways
    THUMB_ALONG = "thumb_along"  # a fist facing the camera, the thumb up along the curled index
    OTHER = "other"  # any other combination of extended and curled fingers


Shape = GestureLabel | NoneShape

FINGERS = ("index", "middle", "ring", "pinky")
FINGER_JOINTS = {
    "thumb": (L.THUMB_CMC, L.THUMB_MCP, L.THUMB_IP, L.THUMB_TIP),
    "index": (L.INDEX_MCP, L.INDEX_PIP, L.INDEX_DIP, L.INDEX_TIP),
    "middle": (L.MIDDLE_MCP, L.MIDDLE_PIP, L.MIDDLE_DIP, L.MIDDLE_TIP),
    "ring": (L.RING_MCP, L.RING_PIP, L.RING_DIP, L.RING_TIP),
    "pinky": (L.PINKY_MCP, L.PINKY_PIP, L.PINKY_DIP, L.PINKY_TIP),
}

# Average adult proportions in metres (MediaPipe's joint placement: the "wrist" is the wrist crease, the
# thumb CMC sits low at the base of the thenar eminence).
_MCP_BASE = np.array([[0.027, 0.090, 0.000], [0.006, 0.095, 0.000], [-0.013, 0.089, 0.002], [-0.031, 0.079, 0.005]])
_PHALANX = np.array([[0.040, 0.024, 0.020], [0.045, 0.028, 0.021], [0.042, 0.027, 0.021], [0.033, 0.019, 0.018]])
_THUMB_CMC = np.array([0.030, 0.020, 0.006])
_THUMB_BONES = np.array([0.039, 0.032, 0.026])


@dataclass(frozen=True)
class PersonParams:
    """One person's hand: overall size and per-bone variation (multiplicative, around 1)."""

    scale: float = 1.0  # 1.0 = palm length (wrist to middle MCP) 95 mm
    palm_width: float = 1.0
    finger_lengths: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    thumb_length: float = 1.0
    bone_jitter: tuple[float, ...] = field(default=(1.0,) * 15)  # 4 fingers x 3 phalanges + 3 thumb bones

    @classmethod
    def sample(cls, rng: np.random.Generator) -> PersonParams:
        return cls(
            scale=float(rng.uniform(0.78, 1.18)),
            palm_width=float(rng.uniform(0.85, 1.15)),
            finger_lengths=tuple(float(v) for v in rng.normal(1.0, 0.06, 4).clip(0.85, 1.15)),
            thumb_length=float(np.clip(rng.normal(1.0, 0.07), 0.85, 1.18)),
            bone_jitter=tuple(float(v) for v in rng.normal(1.0, 0.05, 15).clip(0.88, 1.12)),
        )

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(MCP bases 4x3, phalanges 4x3, thumb CMC 3, thumb bones 3), metres."""
        j = np.asarray(self.bone_jitter, dtype=np.float64)
        bases = _MCP_BASE * self.scale
        bases[:, 0] *= self.palm_width
        phal = _PHALANX * self.scale * np.asarray(self.finger_lengths)[:, None] * j[:12].reshape(4, 3)
        cmc = _THUMB_CMC * self.scale
        cmc = cmc * np.array([self.palm_width, 1.0, 1.0])
        thumb = _THUMB_BONES * self.scale * self.thumb_length * j[12:]
        return bases, phal, cmc, thumb


@dataclass(frozen=True)
class HandPose:
    """Where the hand is: angles in radians about the camera axes (see the module doc), palm centre in metres."""

    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    position: tuple[float, float, float] = (0.0, 0.0, 0.5)

    def matrix(self) -> np.ndarray:
        """Rotation from the hand frame to the camera frame."""
        return rot_z(self.roll) @ rot_x(self.pitch) @ rot_y(self.yaw) @ R0


# Hand frame -> camera frame at the neutral pose: fingers up (-y), palm towards the camera (-z), thumb to +x.
R0 = rot_x(math.pi)


@dataclass
class Articulation:
    """Joint angles of a batch of N hands, radians.

    fingers: (N, 4, 4) = MCP flexion, PIP flexion, DIP flexion, spread (towards the thumb positive).
    thumb:   (N, 4)    = metacarpal radial angle, metacarpal palmar angle, MCP flexion, IP flexion.
    Where `thumb_target_finger` >= 0 the thumb's last two bones instead reach for a point on that finger (two-bone
    IK): how the okay ring closes and how a tucked thumb rests on the curled fingers.
    """

    fingers: np.ndarray
    thumb: np.ndarray
    thumb_target_finger: np.ndarray  # (N,) int: -1 none, else finger index 0..3 whose segment is the target
    thumb_target_joint: np.ndarray  # (N,) float: position along that finger, 0 = MCP .. 3 = tip
    thumb_target_offset: np.ndarray  # (N, 3) metres, added to the target point (e.g. in front of the finger)

    @property
    def n(self) -> int:
        return self.fingers.shape[0]


# ---------------------------------------------------------------------------------------------------------
# Kinematics


def _rodrigues(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors v (N,3) about unit axes (N,3) by angle (N,)."""
    c = np.cos(angle)[:, None]
    s = np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=1, keepdims=True) * (1 - c)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _bend_towards(d: np.ndarray, target_dir: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = _unit(np.cross(d, target_dir))
    return _rodrigues(d, axis, angle)


def joints_hand_frame(art: Articulation, person: PersonParams | list[PersonParams]) -> np.ndarray:
    """The 21 joints in the hand frame (N, 21, 3), metres, for a right hand."""
    n = art.n
    people = person if isinstance(person, list) else [person] * n
    arrs = [p.arrays() for p in people]
    bases = np.stack([a[0] for a in arrs])  # N,4,3
    phal = np.stack([a[1] for a in arrs])  # N,4,3
    cmc = np.stack([a[2] for a in arrs])  # N,3
    tb = np.stack([a[3] for a in arrs])  # N,3
    out = np.zeros((n, 21, 3))
    for f in range(4):
        flex1, flex2, flex3, spread = (art.fingers[:, f, k] for k in range(4))
        cs, ss = np.cos(spread), np.sin(spread)
        pos = bases[:, f]
        idx = FINGER_JOINTS[FINGERS[f]]
        out[:, idx[0]] = pos
        total = np.zeros(n)
        for seg, extra in enumerate((flex1, flex2, flex3)):
            total = total + extra
            # direction in the finger's own plane, then turned by the spread about the palm normal
            d = np.stack([ss * np.cos(total), cs * np.cos(total), np.sin(total)], axis=1)
            pos = pos + phal[:, f, seg : seg + 1] * d
            out[:, idx[seg + 1]] = pos
    # thumb: metacarpal from its two angles, then either flexion or a reach for a target (two-bone IK)
    rad, palm, fm, fi = (art.thumb[:, k] for k in range(4))
    d1 = np.stack([np.sin(rad) * np.cos(palm), np.cos(rad) * np.cos(palm), np.sin(palm)], axis=1)
    p_cmc = cmc
    p_mcp = p_cmc + tb[:, :1] * d1
    flex_dir = np.tile(_unit(np.array([-1.0, 0.1, 0.8])), (n, 1))
    d2 = _bend_towards(d1, flex_dir, fm)
    d3 = _bend_towards(d2, flex_dir, fi)
    p_ip = p_mcp + tb[:, 1:2] * d2
    p_tip = p_ip + tb[:, 2:3] * d3
    ik = art.thumb_target_finger >= 0
    if ik.any():
        target = _target_points(out, art)[ik]
        ip2, tip2 = _two_bone(p_mcp[ik], target, tb[ik, 1], tb[ik, 2])
        p_ip[ik] = ip2
        p_tip[ik] = tip2
    out[:, L.THUMB_CMC] = p_cmc
    out[:, L.THUMB_MCP] = p_mcp
    out[:, L.THUMB_IP] = p_ip
    out[:, L.THUMB_TIP] = p_tip
    return out


def _target_points(joints: np.ndarray, art: Articulation) -> np.ndarray:
    n = art.n
    f = np.clip(art.thumb_target_finger, 0, 3)
    t = np.clip(art.thumb_target_joint, 0.0, 3.0)
    seg = np.minimum(np.floor(t).astype(int), 2)
    frac = (t - seg)[:, None]
    chain = np.stack([joints[:, list(FINGER_JOINTS[name])] for name in FINGERS], axis=1)  # N,4,4,3
    rows = np.arange(n)
    a = chain[rows, f, seg]
    b = chain[rows, f, seg + 1]
    return a + (b - a) * frac + art.thumb_target_offset


def _two_bone(root: np.ndarray, target: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Middle joint and end of a two-bone chain from `root` reaching for `target`; knuckle bulges dorsally/radially."""
    v = target - root
    d = np.linalg.norm(v, axis=1)
    d_c = np.clip(d, np.abs(a - b) + 1e-4, a + b - 1e-4)
    u = v / np.maximum(d, 1e-9)[:, None]
    cos_phi = np.clip((a * a + d_c * d_c - b * b) / (2 * a * d_c), -1.0, 1.0)
    pole = np.tile(_unit(np.array([0.6, 0.1, -0.8])), (len(root), 1))
    perp = _unit(pole - u * np.sum(pole * u, axis=1, keepdims=True))
    phi = np.arccos(cos_phi)
    mid = root + a[:, None] * (u * np.cos(phi)[:, None] + perp * np.sin(phi)[:, None])
    end = root + u * d_c[:, None]
    return mid, end


# ---------------------------------------------------------------------------------------------------------
# Shapes: joint angles with natural variation

_D = math.pi / 180.0
EXTENDED_MAX_FLEX = 55 * _D  # MCP + PIP + DIP of a finger that counts as extended
FOLDED_MIN_FLEX = 140 * _D


def _u(rng: np.random.Generator, lo: float, hi: float, n: int) -> np.ndarray:
    return rng.uniform(lo * _D, hi * _D, n)


def _finger_state(rng: np.random.Generator, n: int, state: str) -> np.ndarray:
    """(n, 3) flexions for 'ext' (straight, a little bend), 'fold' (curled into the palm), 'half', 'relax'."""
    if state == "ext":
        m, p = _u(rng, -12, 18, n), _u(rng, 0, 18, n)
        d = p * rng.uniform(0.3, 0.9, n) + _u(rng, -3, 6, n)
    elif state == "fold":
        m, p = _u(rng, 50, 92, n), _u(rng, 70, 108, n)
        d = _u(rng, 20, 65, n)
    elif state == "half":
        m, p = _u(rng, 20, 60, n), _u(rng, 35, 75, n)
        d = _u(rng, 15, 45, n)
    else:  # relax: a loose hand, clearly curled but less than half-closed
        m, p = _u(rng, 25, 45, n), _u(rng, 40, 65, n)
        d = _u(rng, 20, 40, n)
    return np.stack([m, p, d], axis=1)


# finger patterns (index, middle, ring, pinky) of the shapes; "ok" = the okay ring of the index
_PATTERNS: dict[Shape, tuple[str, str, str, str]] = {
    GestureLabel.ONE: ("ext", "fold", "fold", "fold"),
    GestureLabel.TWO: ("ext", "ext", "fold", "fold"),
    GestureLabel.THREE: ("ext", "ext", "ext", "fold"),
    GestureLabel.FOUR: ("ext", "ext", "ext", "ext"),
    GestureLabel.FIVE: ("ext", "ext", "ext", "ext"),
    GestureLabel.OKAY: ("ok", "ext", "ext", "ext"),
    GestureLabel.ROCK: ("ext", "fold", "fold", "ext"),
    GestureLabel.THUMBS_UP: ("fold", "fold", "fold", "fold"),
    NoneShape.FIST: ("fold", "fold", "fold", "fold"),
    NoneShape.CALL: ("fold", "fold", "fold", "ext"),
    NoneShape.PINCH: ("ok", "fold", "fold", "fold"),
    NoneShape.GUN: ("ext", "fold", "fold", "fold"),
    NoneShape.GUN2: ("ext", "ext", "fold", "fold"),
    NoneShape.PINKIE: ("fold", "fold", "fold", "ext"),
    NoneShape.MIDDLE: ("fold", "ext", "fold", "fold"),
    NoneShape.HALF_CLOSED: ("half", "half", "half", "half"),
    NoneShape.RELAXED: ("relax", "relax", "relax", "relax"),
    NoneShape.THUMB_DOWN: ("fold", "fold", "fold", "fold"),
    NoneShape.THUMB_ALONG: ("fold", "fold", "fold", "fold"),
}

# Which shapes have the thumb sticking out (the rest tuck it in, onto a finger or across the palm).
_THUMB_OUT = {GestureLabel.FIVE, NoneShape.CALL, NoneShape.GUN, NoneShape.GUN2}
_THUMB_UP = {GestureLabel.THUMBS_UP, NoneShape.THUMB_DOWN, NoneShape.THUMB_ALONG}

# The eight gestures' (thumb, index, middle, ring, pinky) extension patterns, for the `OTHER` none family.
_GESTURE_PATTERNS = {
    (0, 1, 0, 0, 0), (0, 1, 1, 0, 0), (0, 1, 1, 1, 0), (0, 1, 1, 1, 1), (1, 1, 1, 1, 1), (0, 1, 0, 0, 1),
    (1, 0, 0, 0, 0), (0, 0, 0, 0, 0),  # thumb only is thumbs_up or thumb_down; a fist has its own family
    (0, 0, 1, 1, 1),  # okay-like when the index is half curled
    (1, 1, 0, 0, 0), (1, 1, 1, 0, 0),  # a pointing hand's loose thumb; the "L" shapes are their own families
    # an open hand with one finger hidden behind the others is still a five to the camera
    (1, 1, 1, 1, 0), (1, 1, 1, 0, 1), (1, 1, 0, 1, 1), (1, 0, 1, 1, 1),
}
_OTHER_PATTERNS = [
    p for p in np.ndindex(2, 2, 2, 2, 2) if tuple(int(v) for v in p) not in _GESTURE_PATTERNS
]


def articulate(shape: Shape | str, rng: np.random.Generator, n: int = 1) -> Articulation:
    """Joint angles of `n` hands showing `shape`, each with its own natural variation."""
    shape = _parse_shape(shape)
    fingers = np.zeros((n, 4, 4))
    thumb = np.zeros((n, 4))
    t_finger = np.full(n, -1)
    t_joint = np.zeros(n)
    t_off = np.zeros((n, 3))
    spread_gain = rng.uniform(0.2, 1.3, n)
    base_spread = np.array([9.0, 0.0, -8.0, -17.0]) * _D
    for f in range(4):
        fingers[:, f, 3] = base_spread[f] * spread_gain + _u(rng, -4, 4, n)
    thumb_out = np.zeros(n, dtype=bool)
    if shape is NoneShape.OTHER:
        choice = rng.integers(0, len(_OTHER_PATTERNS), n)
        pats = np.array(_OTHER_PATTERNS)[choice]
        thumb_out = pats[:, 0] == 1
        for f in range(4):
            ext = _finger_state(rng, n, "ext")
            fold = _finger_state(rng, n, "fold")
            fingers[:, f, :3] = np.where(pats[:, f + 1, None] == 1, ext, fold)
    else:
        for f, state in enumerate(_PATTERNS[shape]):
            if state == "ok":
                # a ring: the index curls so that its tip meets the thumb tip
                fingers[:, f, :3] = np.stack([_u(rng, 30, 55, n), _u(rng, 45, 80, n), _u(rng, 25, 50, n)], axis=1)
            else:
                fingers[:, f, :3] = _finger_state(rng, n, state)
        thumb_out[:] = shape in _THUMB_OUT
    if shape in (NoneShape.HALF_CLOSED, NoneShape.RELAXED):
        # one curl for the whole hand, each finger a little off it; the index is never the straightest by far,
        # or the hand would be a loosely pointing `one`
        common = fingers[:, 0, :3].copy()
        for f in range(4):
            fingers[:, f, :3] = common * rng.uniform(0.85, 1.2, (n, 1)) + _u(rng, -5, 5, n)[:, None]
    if shape is GestureLabel.TWO:
        fingers[:, 0, 3] += _u(rng, 2, 12, n)  # a V
        fingers[:, 1, 3] -= _u(rng, 2, 10, n)
    if shape in (GestureLabel.FOUR, GestureLabel.FIVE):
        fingers[:, :, 3] *= rng.uniform(0.8, 1.4, n)[:, None]

    # thumb
    tucked = ~thumb_out
    thumb[:, 0] = np.where(thumb_out, _u(rng, 30, 65, n), _u(rng, 0, 25, n))
    thumb[:, 1] = np.where(thumb_out, _u(rng, 5, 40, n), _u(rng, 35, 70, n))
    thumb[:, 2] = np.where(thumb_out, _u(rng, -10, 20, n), _u(rng, 15, 50, n))
    thumb[:, 3] = np.where(thumb_out, _u(rng, -15, 25, n), _u(rng, 20, 65, n))
    if shape in _THUMB_UP:
        # thumbs-up: the thumb stands out radially, at about a right angle to the metacarpals (on a fist held
        # thumb side up, the wrist-to-knuckle line is level and the thumb vertical)
        thumb[:, 0] = _u(rng, 45, 85, n)
        thumb[:, 1] = _u(rng, 0, 40, n)
        thumb[:, 2] = _u(rng, -10, 15, n)
        thumb[:, 3] = _u(rng, -15, 20, n)
        tucked[:] = False
    if shape is NoneShape.THUMB_ALONG:
        # lying along the radial side of the curled index, or standing a little off it; MediaPipe often draws
        # such a thumb straighter and longer than it is
        thumb[:, 0] = _u(rng, -5, 25, n)
        thumb[:, 1] = _u(rng, 10, 45, n)
        thumb[:, 2] = _u(rng, -10, 30, n)
        thumb[:, 3] = _u(rng, -15, 40, n)
    if shape in (NoneShape.GUN, NoneShape.GUN2):
        # an "L": the thumb stands well away from the index, unlike a pointing hand's loose thumb
        thumb[:, 0] = _u(rng, 80, 100, n)
        thumb[:, 1] = _u(rng, 0, 20, n)
        thumb[:, 2] = _u(rng, -10, 5, n)
        thumb[:, 3] = _u(rng, -15, 5, n)
        fingers[:, 0, 0] = _u(rng, -10, 15, n)
    if shape is GestureLabel.ONE:
        # pointing at something in front or below: the straight index bends at its base only
        forward = rng.random(n) < 0.5
        fingers[:, 0, 0] = np.where(forward, _u(rng, 30, 110, n), fingers[:, 0, 0])
        fingers[:, 0, 1] = np.where(forward, _u(rng, 0, 25, n), fingers[:, 0, 1])
        # a pointing hand often leaves its thumb out: loosely along the index, or hanging away from the hand
        # (short of the "L" of `gun`, whose thumb stands at a right angle to a straight index)
        loose = rng.random(n) < 0.55
        tucked &= ~loose
        thumb[:, 0] = np.where(loose, _u(rng, 5, 60, n), thumb[:, 0])
        # ... and a thumb hanging out of a hand that points down at something follows the index palmwards
        follow = fingers[:, 0, 0] * rng.uniform(0.2, 0.9, n) + _u(rng, 5, 30, n)
        thumb[:, 1] = np.where(loose, follow, thumb[:, 1])
        thumb[:, 2] = np.where(loose, _u(rng, -5, 35, n), thumb[:, 2])
        thumb[:, 3] = np.where(loose, _u(rng, -10, 35, n), thumb[:, 3])
    if shape in (GestureLabel.OKAY, NoneShape.PINCH):
        t_finger[:] = 0
        t_joint[:] = rng.uniform(2.85, 3.0, n)
        t_off[:] = rng.normal(0.0, 0.004, (n, 3))
        thumb[:, 0] = _u(rng, 15, 40, n)
        thumb[:, 1] = _u(rng, 30, 60, n)
    elif tucked.any():
        # a tucked thumb rests on a curled finger's middle phalanx (three: on the pinky), or lies across the palm
        # in front of the base of the middle, ring or pinky finger
        target_finger = {GestureLabel.THREE: 3, GestureLabel.TWO: 2, GestureLabel.ROCK: 1,
                         GestureLabel.ONE: 1, NoneShape.FIST: 0}.get(shape)  # type: ignore[call-overload]
        share = 0.0 if shape is GestureLabel.FOUR else 0.8 if target_finger is not None else 0.5
        on_finger = rng.random(n) < share
        if target_finger is None:
            choice = rng.integers(0, 3, n)
        elif shape is GestureLabel.ROCK:
            choice = rng.integers(1, 3, n)
        else:
            choice = np.full(n, target_finger)
        across = rng.integers(1, 4, n)
        t_finger = np.where(tucked, np.where(on_finger, choice, across), -1)
        t_joint = np.where(on_finger, rng.uniform(1.2, 2.2, n), rng.uniform(0.0, 0.7, n))
        if shape is NoneShape.FIST:
            # over the index or middle finger, near its middle knuckle
            t_finger = np.where(on_finger, rng.integers(0, 2, n), t_finger)
            t_joint = np.where(on_finger, rng.uniform(0.8, 1.6, n), t_joint)
        lift = np.where(on_finger, rng.uniform(0.008, 0.018, n), rng.uniform(0.012, 0.03, n))
        t_off = np.stack([rng.normal(0, 0.004, n), rng.normal(0, 0.005, n), lift], axis=1)
    return Articulation(fingers, thumb, t_finger, t_joint, t_off)


def _parse_shape(shape: Shape | str) -> Shape:
    if isinstance(shape, GestureLabel | NoneShape):
        return shape
    try:
        return GestureLabel(shape)
    except ValueError:
        try:
            return NoneShape(shape)
        except ValueError:
            names = [s.value for s in GestureLabel] + [s.value for s in NoneShape]
            raise ValueError(f"unknown hand shape {shape!r} (expected one of {names})") from None


def label_of(shape: Shape | str) -> GestureLabel:
    """The gesture label a shape stands for: every `NoneShape` is `none`."""
    s = _parse_shape(shape)
    return s if isinstance(s, GestureLabel) else GestureLabel.NONE


# ---------------------------------------------------------------------------------------------------------
# Pose, projection, noise


def palm_centre(joints: np.ndarray) -> np.ndarray:
    return (joints[..., L.WRIST, :] + joints[..., L.INDEX_MCP, :] + joints[..., L.PINKY_MCP, :]) / 3.0


def pose_joints(joints_h: np.ndarray, rotations: np.ndarray, positions: np.ndarray,
                handedness: np.ndarray | None = None) -> np.ndarray:
    """Hand-frame joints (N,21,3) -> camera frame, palm centre at `positions` (N,3); left hands mirrored."""
    j = joints_h.copy()
    if handedness is not None:
        left = np.asarray(handedness) == Handedness.LEFT.value
        j[left, :, 0] *= -1.0
    j = j - palm_centre(j)[:, None, :]
    return np.einsum("nij,nkj->nki", rotations, j) + positions[:, None, :]


def project(points_m: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Pinhole projection of camera-frame points (..., 3) to pixels (..., 2)."""
    z = np.maximum(points_m[..., 2], 1e-6)
    return np.stack([k.fx * points_m[..., 0] / z + k.cx, k.fy * points_m[..., 1] / z + k.cy], axis=-1)


@dataclass(frozen=True)
class RenderedHand:
    landmarks_m: np.ndarray  # (21, 3) float32, camera frame
    landmarks_px: np.ndarray  # (21, 2) float32
    label: GestureLabel
    handedness: Handedness


def render(shape: Shape | str, person: PersonParams, pose: HandPose, intrinsics: Intrinsics, *,
           handedness: Handedness = Handedness.RIGHT, rng: np.random.Generator | None = None,
           noise_px: float = 0.0) -> RenderedHand:
    """One hand showing `shape` at `pose`: 21 landmarks in metres (camera frame) and in pixels.

    `rng` draws the shape's natural variation (None: a fixed seed, the same hand every call); `noise_px` adds
    MediaPipe-like Gaussian jitter to the pixel landmarks (the metric ones stay exact).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    art = articulate(shape, rng, 1)
    jh = joints_hand_frame(art, person)
    jc = pose_joints(jh, pose.matrix()[None], np.asarray(pose.position, dtype=np.float64)[None],
                     np.array([Handedness(handedness).value]))[0]
    px = project(jc, intrinsics)
    if noise_px > 0:
        px = px + rng.normal(0.0, noise_px, px.shape)
    return RenderedHand(jc.astype(np.float32), px.astype(np.float32), label_of(shape), Handedness(handedness))


# ---------------------------------------------------------------------------------------------------------
# Datasets

# Relative frequency of the shapes in a synthetic training set. `none` gets about a third, spread over its family.
SHAPE_WEIGHTS: dict[Shape, float] = {
    **{g: 1.0 for g in GestureLabel if g is not GestureLabel.NONE},
    NoneShape.FIST: 1.2, NoneShape.CALL: 0.35, NoneShape.PINCH: 0.35, NoneShape.GUN: 0.35, NoneShape.GUN2: 0.2,
    NoneShape.PINKIE: 0.25, NoneShape.MIDDLE: 0.15, NoneShape.HALF_CLOSED: 0.35, NoneShape.RELAXED: 0.2,
    NoneShape.THUMB_DOWN: 0.45, NoneShape.THUMB_ALONG: 0.5, NoneShape.OTHER: 0.35,
}


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _image_angle(v: np.ndarray) -> np.ndarray:
    """Angle of image vectors (N,2) from 'up' (-v), clockwise positive."""
    return np.arctan2(v[:, 0], -v[:, 1])


_PALM_FLIP = rot_y(math.pi)  # in the hand frame: the same hand turned over about its fingers' axis

# Share of the hands posed reaching towards the camera (synthesize), per shape; None: every other shape.
TOWARD_CAMERA_SHARE: dict[Shape | None, float] = {GestureLabel.ONE: 0.3, None: 0.12}


def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unsigned angle between image vectors (N,2) and (N,2), radians."""
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return np.abs(np.arctan2(cross, np.sum(a * b, axis=1)))


def _sample_cameras(rng: np.random.Generator, n: int) -> list[Intrinsics]:
    sizes = [(640, 480), (848, 480), (1280, 720), (960, 540), (1920, 1080)]
    out = []
    for i in rng.integers(0, len(sizes), n):
        w, h = sizes[i]
        out.append(Intrinsics.from_fov(w, h, float(rng.uniform(50, 85))))
    return out


def synthesize(shape: Shape | str, n: int, rng: np.random.Generator, *, noise: bool = True,
               _depth: int = 0) -> dict[str, np.ndarray]:
    """`n` random hands showing `shape`, as a camera would see them: people, poses, cameras and noise vary.

    Returns px (n,21,2) float32, m (n,21,3) float32, handedness (n,) str, label (n,) str.
    """
    shape = _parse_shape(shape)
    people = [PersonParams.sample(rng) for _ in range(n)]
    jh = articulated_joints(shape, people, rng)
    hand = np.where(rng.random(n) < 0.5, Handedness.RIGHT.value, Handedness.LEFT.value)
    # in-plane roll anywhere (the eight shapes are recognised at any roll); the thumb shapes get theirs from the
    # thumb direction below
    upright = rng.random(n) < 0.5
    roll = np.where(upright, rng.uniform(-50, 50, n), rng.uniform(-180, 180, n)) * _D
    # the palm turned away from the camera axis towards any side, mostly by up to 80 degrees, sometimes beyond, so
    # that the fingers point at the camera or down past it (people point at things that way; MediaPipe still sees
    # the hand). The back of the hand is covered by mirroring in training.
    tilt = np.where(rng.random(n) < 0.7, rng.uniform(0, 80, n), rng.uniform(80, 140, n)) * _D
    azimuth = rng.uniform(-180, 180, n) * _D
    rots = np.stack([rot_z(r) @ _axis_angle(np.array([math.cos(a), math.sin(a), 0.0]), t) @ R0
                     for r, a, t in zip(roll, azimuth, tilt, strict=True)])
    # a hand reaching towards the camera: the fingers tipped at the lens, the palm down, the camera looking at
    # the knuckles and the back of the hand. A pointing index then hangs down in front of the foreshortened palm
    # and the curled fingers look long: the view behind most of the real pointing hands the first model missed
    toward = rng.random(n) < TOWARD_CAMERA_SHARE.get(shape, TOWARD_CAMERA_SHARE[None])
    # Any other hand held out that way shows its palm as often as its back (a pointing hand
    # rarely does).
    palm_up = rng.random(n) < (0.0 if shape is GestureLabel.ONE else 0.5)
    for i in np.flatnonzero(toward):
        rots[i] = (rot_z(rng.uniform(-45, 45) * _D) @ rot_y(rng.uniform(-35, 35) * _D)
                   @ rot_x(rng.uniform(40, 85) * _D) @ R0 @ (_PALM_FLIP if palm_up[i] else np.eye(3)))
    cams = _sample_cameras(rng, n)
    depth = rng.uniform(0.2, 1.2, n)
    pos = np.zeros((n, 3))
    for i, k in enumerate(cams):
        # anywhere in the central part of the image
        u = rng.uniform(0.2, 0.8) * k.width
        v = rng.uniform(0.2, 0.8) * k.height
        pos[i] = [(u - k.cx) * depth[i] / k.fx, (v - k.cy) * depth[i] / k.fy, depth[i]]
    jc = pose_joints(jh, rots, pos, hand)
    if shape in _THUMB_UP or shape is NoneShape.CALL:
        # turn the hand about the optical axis so that the thumb points where this shape wants it (twice: with
        # perspective, a turn in space is not quite the same turn in the image)
        if shape is GestureLabel.THUMBS_UP:
            want = rng.uniform(-45, 45, n) * _D
        elif shape is NoneShape.THUMB_ALONG:
            want = rng.uniform(-180, 180, n) * _D
        elif shape is NoneShape.CALL:
            # often held with the thumb up (at the ear): only the pinky tells it from a thumbs-up
            px0 = np.stack([project(jc[i], cams[i]) for i in range(n)])
            want = np.where(rng.random(n) < 0.6, rng.uniform(-60, 60, n) * _D,
                            _image_angle(px0[:, L.THUMB_TIP] - px0[:, L.THUMB_MCP]))
        else:
            want = (rng.uniform(80, 280, n)) * _D  # down, or held sideways
        for _ in range(3):
            px0 = np.stack([project(jc[i], cams[i]) for i in range(n)])
            delta = want - _image_angle(px0[:, L.THUMB_TIP] - px0[:, L.THUMB_MCP])
            centre = jc.mean(axis=1, keepdims=True)
            rz = np.stack([rot_z(d) for d in delta])
            jc = np.einsum("nij,nkj->nki", rz, jc - centre) + centre
    px = np.stack([project(jc[i], cams[i]) for i in range(n)])
    size = np.maximum(np.linalg.norm(px[:, L.MIDDLE_MCP] - px[:, L.WRIST], axis=1),
                      np.linalg.norm(px[:, L.INDEX_MCP] - px[:, L.PINKY_MCP], axis=1))
    clear = np.ones(n, dtype=bool)
    if shape in (GestureLabel.ONE, NoneShape.GUN, NoneShape.GUN2):
        # the "L" of a gun is what the camera sees: a long thumb at a wide angle to a long index; a pointing
        # hand's thumb may hang out, but not like that
        thumb_v = px[:, L.THUMB_TIP] - px[:, L.THUMB_MCP]
        index_v = px[:, L.INDEX_TIP] - px[:, L.INDEX_MCP]
        el = ((_angle_between(thumb_v, index_v) > 60 * _D) & (np.linalg.norm(thumb_v, axis=1) > 0.5 * size)
              & (np.linalg.norm(index_v, axis=1) > 0.6 * size))
        clear = ~el if shape is GestureLabel.ONE else el
    if shape in _THUMB_UP:
        # as the camera sees it, too: a thumb foreshortened onto the fist is no thumbs-up
        clear = np.linalg.norm(px[:, L.THUMB_TIP] - px[:, L.INDEX_PIP], axis=1) > 0.65 * size
        # and pointing where it should (a thumb aimed at the camera has no stable direction in the image)
        off = np.abs(np.angle(np.exp(1j * (_image_angle(px[:, L.THUMB_TIP] - px[:, L.THUMB_MCP]) - want))))
        clear &= off < 20 * _D
        # a thumbs-up is a fist seen from its side, the thumb across the line from the wrist to the knuckles; with
        # the palm or the back towards the camera the thumb runs along that line, and that fist is `none`
        across = _angle_between(px[:, L.THUMB_TIP] - px[:, L.THUMB_MCP], px[:, L.MIDDLE_MCP] - px[:, L.WRIST])
        if shape is NoneShape.THUMB_ALONG:
            clear = across < 45 * _D
        elif shape is GestureLabel.THUMBS_UP:
            clear &= (across > 55 * _D) & (across < 140 * _D)
    if not clear.all() and _depth < 6:
        more = synthesize(shape, int((~clear).sum()), rng, noise=False, _depth=_depth + 1)
        px[~clear] = more["px"]
        jc[~clear] = more["m"]
        hand[~clear] = more["handedness"]
    if noise:
        px = add_landmark_noise(px, rng)
    return {
        "px": px.astype(np.float32),
        "m": jc.astype(np.float32),
        "handedness": hand,
        "label": np.full(n, label_of(shape).value),
    }


def _accept(shape: Shape, j: np.ndarray) -> np.ndarray:
    """Which hand-frame samples show `shape` unmistakably (the rest are drawn again)."""
    palm = np.linalg.norm(j[:, L.MIDDLE_MCP] - j[:, L.WRIST], axis=1)
    tip_to_pip = np.linalg.norm(j[:, L.THUMB_TIP] - j[:, L.INDEX_PIP], axis=1) / palm
    tip_to_mcp = np.linalg.norm(j[:, L.THUMB_TIP] - j[:, L.INDEX_MCP], axis=1) / palm
    if shape is NoneShape.THUMB_ALONG:  # judged as the camera sees it (synthesize)
        return np.ones(len(j), dtype=bool)
    if shape in _THUMB_UP:  # the thumb stands clear of the fist
        return (tip_to_pip > 0.6) & (tip_to_mcp > 0.6) & finger_extended(j)[:, 0]
    if shape in (GestureLabel.OKAY, NoneShape.PINCH):  # the thumb tip reached the index tip
        return np.linalg.norm(j[:, L.THUMB_TIP] - j[:, L.INDEX_TIP], axis=1) / palm < 0.15
    if shape is GestureLabel.ONE:  # the index still reaches away from the wrist
        return finger_extended(j)[:, 1]
    if shape is NoneShape.FIST:  # the thumb lies on the fist
        return tip_to_pip < 0.45
    return np.ones(len(j), dtype=bool)


def articulated_joints(shape: Shape | str, people: list[PersonParams], rng: np.random.Generator) -> np.ndarray:
    """Hand-frame joints (N,21,3) of `shape` for each person, drawn again until each shows it unmistakably."""
    shape = _parse_shape(shape)
    n = len(people)
    jh = joints_hand_frame(articulate(shape, rng, n), people)
    for _ in range(60):
        bad = ~_accept(shape, jh)
        if not bad.any():
            break
        idx = np.flatnonzero(bad)
        jh[idx] = joints_hand_frame(articulate(shape, rng, len(idx)), [people[i] for i in idx])
    return jh


def add_landmark_noise(px: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Jitter like MediaPipe's: per landmark, per finger (a whole finger a little off) and on the tips."""
    n = px.shape[0]
    size = np.linalg.norm(px[:, L.MIDDLE_MCP] - px[:, L.WRIST], axis=1)
    size = np.maximum(size, np.linalg.norm(px[:, L.INDEX_MCP] - px[:, L.PINKY_MCP], axis=1))
    sigma = (size * rng.uniform(0.005, 0.08, n))[:, None, None]
    out = px + rng.normal(0, 1, px.shape) * sigma
    for name in ("thumb", *FINGERS):
        idx = list(FINGER_JOINTS[name][1:])
        out[:, idx] += rng.normal(0, 1, (n, 1, 2)) * sigma * 0.8
    tips = [L.THUMB_TIP, L.INDEX_TIP, L.MIDDLE_TIP, L.RING_TIP, L.PINKY_TIP]
    out[:, tips] += rng.normal(0, 1, (n, 5, 2)) * sigma * 0.6
    return out


def synthesize_dataset(n: int, rng: np.random.Generator, *, noise: bool = True,
                       weights: dict[Shape, float] | None = None) -> dict[str, np.ndarray]:
    """About `n` hands over all shapes, mixed in the proportions of `weights` (default `SHAPE_WEIGHTS`)."""
    weights = weights or SHAPE_WEIGHTS
    total = sum(weights.values())
    parts = []
    for shape, w in weights.items():
        k = max(1, round(n * w / total))
        parts.append(synthesize(shape, k, rng, noise=noise))
    data = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = rng.permutation(len(data["label"]))
    return {key: v[order] for key, v in data.items()}


# ---------------------------------------------------------------------------------------------------------
# Checks on a shape (used by tests and by anyone sanity-checking recorded data)


def finger_extended(joints: np.ndarray) -> np.ndarray:
    """(…, 5) booleans, thumb first: is each digit extended? Works on metric or pixel landmarks of one view.

    A finger is extended when its tip is clearly farther from the wrist than its PIP joint; the thumb when its
    tip is far from the pinky's MCP (more than 3/4 of the palm length) and rests on no finger joint (none within
    0.3 palm lengths).
    """
    j = np.asarray(joints, dtype=np.float64)
    wrist = j[..., L.WRIST, :]
    palm = np.linalg.norm(j[..., L.MIDDLE_MCP, :] - wrist, axis=-1)
    out = []
    nearest = np.linalg.norm(j[..., L.INDEX_MCP :, :] - j[..., L.THUMB_TIP : L.THUMB_TIP + 1, :], axis=-1).min(axis=-1)
    thumb = (np.linalg.norm(j[..., L.THUMB_TIP, :] - j[..., L.PINKY_MCP, :], axis=-1) > 0.75 * palm) & (
        nearest > 0.3 * palm)
    out.append(thumb)
    for name in FINGERS:
        _mcp, pip, _dip, tip = FINGER_JOINTS[name]
        d_tip = np.linalg.norm(j[..., tip, :] - wrist, axis=-1)
        d_pip = np.linalg.norm(j[..., pip, :] - wrist, axis=-1)
        out.append(d_tip > 1.1 * d_pip)
    return np.stack(out, axis=-1)
