"""Race evaluation, pure numpy: which gates a trajectory passed, in order, and the paper's Table I metrics.

A gate is passed when the path crosses the gate's plane in the direction of flight with the crossing point
inside the opening (straight segments between samples, the crossing interpolated). Gates count only in race
order: crossing gate 3 before gate 2 passes nothing, and gate 3 must be flown again after gate 2.

Metrics (Table I of the paper: time, path length, average velocity): the race starts when the drone first moves
horizontally faster than `start_speed` (it has taken off and hovered until then) and ends at the crossing of the
last gate. Lap time is the difference, path length the 3-D length flown between them, average velocity their
ratio. `straight_line_m` is the shortest path through the same crossing points (start, then each crossing),
a lower bound of the path length by construction; `centreline_m` goes through the gate centres instead.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.track import Gate, Track

DEFAULT_START_SPEED = 0.3  # m/s: above the drift of a hovering copter, below any deliberate flight


class TrajectoryError(ValueError):
    """A trajectory file that cannot be read."""


@dataclass(frozen=True)
class Trajectory:
    """Time-stamped positions: t (N,) seconds, increasing; pos (N, 3) NED metres."""

    t: np.ndarray
    pos: np.ndarray
    source: str = ""

    def __post_init__(self) -> None:
        if self.t.ndim != 1 or self.pos.shape != (len(self.t), 3):
            raise TrajectoryError(f"{self.source}: times {self.t.shape} and positions {self.pos.shape} do not match")


@dataclass(frozen=True)
class Crossing:
    """The path through one gate's plane: when, where, and whether inside the opening."""

    gate: int  # 0-based index in the track
    time: float
    point: tuple[float, float, float]
    lateral: float  # metres right of the centre
    vertical: float  # metres below the centre
    inside: bool


def crossings(gate_index: int, gate: Gate, p0: np.ndarray, p1: np.ndarray, t0: float, t1: float) -> Crossing | None:
    """The forward crossing of the segment p0 -> p1 through the gate's plane, or None."""
    c, n = gate.centre, gate.normal
    s0, s1 = float(np.dot(p0 - c, n)), float(np.dot(p1 - c, n))
    if not (s0 < 0.0 <= s1):
        return None
    f = -s0 / (s1 - s0)
    q = p0 + f * (p1 - p0)
    lateral = float(np.dot(q - c, gate.across))
    vertical = float(q[2] - c[2])
    inside = abs(lateral) <= gate.width / 2 and abs(vertical) <= gate.height / 2
    return Crossing(gate_index, t0 + f * (t1 - t0), (float(q[0]), float(q[1]), float(q[2])), lateral, vertical, inside)


class GateCounter:
    """Follows a path sample by sample and counts the gates passed in order (the pilot and the demo use it live)."""

    def __init__(self, track: Track):
        self.track = track
        self.next = 0
        self.passed: list[Crossing] = []
        self.missed: list[Crossing] = []  # the next gate's plane crossed outside its opening
        self._last: tuple[float, np.ndarray] | None = None

    @property
    def complete(self) -> bool:
        return self.next >= len(self.track.gates)

    def add(self, t: float, pos: np.ndarray | list[float]) -> Crossing | None:
        """Feed one sample; returns the crossing when it passed the next gate."""
        p = np.asarray(pos, dtype=np.float64)
        last, self._last = self._last, (t, p)
        if last is None or self.complete or t <= last[0]:
            return None
        gate = self.track.gates[self.next]
        x = crossings(self.next, gate, last[1], p, last[0], t)
        if x is None:
            return None
        # the plane is infinite: only crossings near the gate are misses worth reporting
        if not x.inside:
            if abs(x.lateral) <= 2 * gate.width and abs(x.vertical) <= 2 * gate.height:
                self.missed.append(x)
            return None
        self.passed.append(x)
        self.next += 1
        return x


@dataclass
class RaceResult:
    track: str
    gates_total: int
    gates_passed: int
    complete: bool
    start_time: float | None = None  # trajectory time of the start, seconds
    finish_time: float | None = None  # crossing time of the last gate passed
    lap_time_s: float | None = None
    path_length_m: float | None = None
    average_velocity_ms: float | None = None
    max_velocity_ms: float | None = None
    straight_line_m: float | None = None
    centreline_m: float | None = None
    passes: list[dict[str, Any]] = field(default_factory=list)
    misses: list[dict[str, Any]] = field(default_factory=list)
    samples: int = 0
    source: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _crossing_dict(x: Crossing, start: float | None) -> dict[str, Any]:
    return {"gate": x.gate + 1, "time": round(x.time, 3),
            "split_s": round(x.time - start, 3) if start is not None else None,
            "point_ned": [round(v, 3) for v in x.point], "lateral_m": round(x.lateral, 3),
            "vertical_m": round(x.vertical, 3)}


def start_index(traj: Trajectory, start_speed: float = DEFAULT_START_SPEED) -> int | None:
    """Index of the sample from which the drone first moves horizontally faster than `start_speed`."""
    dt = np.diff(traj.t)
    dh = np.linalg.norm(np.diff(traj.pos[:, :2], axis=0), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.where(dt > 0, dh / dt, 0.0)
    moving = np.flatnonzero(speed > start_speed)
    return int(moving[0]) if moving.size else None


def path_length(traj: Trajectory, t_start: float, t_end: float) -> float:
    """3-D length of the piecewise-linear path between two times (interpolated at both ends)."""
    if t_end <= t_start:
        return 0.0
    inner = (traj.t > t_start) & (traj.t < t_end)
    pts = [interpolate(traj, t_start), *traj.pos[inner], interpolate(traj, t_end)]
    arr = np.asarray(pts)
    return float(np.linalg.norm(np.diff(arr, axis=0), axis=1).sum())


def interpolate(traj: Trajectory, t: float) -> np.ndarray:
    return np.array([np.interp(t, traj.t, traj.pos[:, k]) for k in range(3)])


def evaluate(traj: Trajectory, track: Track, start_speed: float = DEFAULT_START_SPEED) -> RaceResult:
    counter = GateCounter(track)
    for t, p in zip(traj.t, traj.pos, strict=True):
        counter.add(float(t), p)
    res = RaceResult(track=track.name, gates_total=len(track.gates), gates_passed=len(counter.passed),
                     complete=counter.complete, samples=len(traj.t), source=traj.source)
    i0 = start_index(traj, start_speed)
    start = float(traj.t[i0]) if i0 is not None else None
    if start is not None and counter.passed and counter.passed[0].time < start:
        start = None  # a gate crossed before the drone ever moved: not a race we can time
    res.passes = [_crossing_dict(x, start) for x in counter.passed]
    res.misses = [_crossing_dict(x, start) for x in counter.missed]
    if start is None or not counter.passed:
        return res
    finish = counter.passed[-1].time
    p_start = interpolate(traj, start)
    res.start_time, res.finish_time = round(start, 3), round(finish, 3)
    res.lap_time_s = finish - start
    res.path_length_m = path_length(traj, start, finish)
    res.average_velocity_ms = res.path_length_m / res.lap_time_s if res.lap_time_s > 0 else None
    window = (traj.t >= start) & (traj.t <= finish)
    if window.sum() >= 2:
        v = np.linalg.norm(np.diff(traj.pos[window], axis=0), axis=1) / np.maximum(np.diff(traj.t[window]), 1e-9)
        res.max_velocity_ms = float(v.max())
    through = [p_start, *(np.asarray(x.point) for x in counter.passed)]
    res.straight_line_m = float(sum(np.linalg.norm(b - a) for a, b in zip(through, through[1:], strict=False)))
    res.centreline_m = Track(track.name, "", track.gates[: len(counter.passed)]).centreline_m(p_start)
    return res


# ---------------------------------------------------------------------------------------------------------
# Loading


def load_csv(path: Path) -> Trajectory:
    """The simulator's trajectory log (columns time or t, north, east, down; extra columns ignored)."""
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise TrajectoryError(f"{path}: {e}") from None
    if not rows:
        raise TrajectoryError(f"{path}: no rows")
    cols = set(rows[0])
    tcol = "time" if "time" in cols else "t" if "t" in cols else None
    if tcol is None or not {"north", "east", "down"} <= cols:
        raise TrajectoryError(f"{path}: needs columns time (or t), north, east, down; has {sorted(cols)}")
    t, pos = [], []
    for i, r in enumerate(rows, start=2):
        try:
            vals = [float(r[tcol]), float(r["north"]), float(r["east"]), float(r["down"])]
        except (TypeError, ValueError):
            raise TrajectoryError(f"{path}:{i}: not a number in {r}") from None
        if not all(map(math.isfinite, vals)):
            raise TrajectoryError(f"{path}:{i}: not finite")
        t.append(vals[0])
        pos.append(vals[1:])
    return _sorted(np.array(t), np.array(pos), str(path))


def from_samples(samples: list[tuple[float, list[float]]], source: str) -> Trajectory:
    if not samples:
        raise TrajectoryError(f"{source}: no positions")
    t = np.array([s[0] for s in samples], dtype=np.float64)
    pos = np.array([s[1] for s in samples], dtype=np.float64)
    return _sorted(t, pos, source)


def _sorted(t: np.ndarray, pos: np.ndarray, source: str) -> Trajectory:
    order = np.argsort(t, kind="stable")
    t, pos = t[order], pos[order]
    keep = np.concatenate([[True], np.diff(t) > 0])  # repeated stamps add no information
    return Trajectory(t[keep], pos[keep], source)
