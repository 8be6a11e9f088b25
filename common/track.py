"""Race tracks: gates with a position (NED metres from the take-off point), a yaw and an opening.

A track is a TOML file with a `[[gate]]` table per gate, in race order (see `common/tracks/paper.toml`). The
tracks shipped with the package are named by their file stem (`short`, `paper`); anything else is a path. The
virtual pilot flies them, the demo scores a flight against them and the dashboard draws their gates, so the
model lives here, shared, rather than in any one of those.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TRACK_DIR = Path(__file__).resolve().parent / "tracks"


class TrackError(ValueError):
    """A track file that cannot be used; the message names the file and the entry."""


@dataclass(frozen=True)
class Gate:
    """A rectangular gate standing upright. `yaw_deg` is the direction a drone flies through it."""

    position_ned: tuple[float, float, float]
    yaw_deg: float
    width: float
    height: float

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.position_ned, dtype=np.float64)

    @property
    def normal(self) -> np.ndarray:
        """Unit vector, horizontal, in the direction of flight through the gate."""
        y = math.radians(self.yaw_deg)
        return np.array([math.cos(y), math.sin(y), 0.0])

    @property
    def across(self) -> np.ndarray:
        """Unit vector, horizontal, to the right of the direction of flight (along the gate's width)."""
        y = math.radians(self.yaw_deg)
        return np.array([-math.sin(y), math.cos(y), 0.0])

    def corners(self) -> np.ndarray:
        """The opening's four corners (4, 3), NED, in order around the rectangle."""
        c, a, d = self.centre, self.across * self.width / 2, np.array([0.0, 0.0, self.height / 2])
        return np.stack([c - a - d, c + a - d, c + a + d, c - a + d])


@dataclass(frozen=True)
class Track:
    name: str
    description: str
    gates: tuple[Gate, ...]
    source: str = ""

    def centreline_m(self, start: np.ndarray | None = None) -> float:
        """Length of the straight segments from `start` (default: the first gate) through the gate centres."""
        pts = [g.centre for g in self.gates]
        if start is not None:
            pts.insert(0, np.asarray(start, dtype=np.float64))
        return float(sum(np.linalg.norm(b - a) for a, b in zip(pts, pts[1:], strict=False)))


def builtin_tracks() -> list[str]:
    return sorted(p.stem for p in TRACK_DIR.glob("*.toml"))


def resolve_track(spec: str | Path) -> Path:
    """A shipped track's name or a path to a track file."""
    text = str(spec)
    if text in builtin_tracks():
        return TRACK_DIR / f"{text}.toml"
    path = Path(text).expanduser()
    if not path.is_file():
        raise TrackError(f"track {text!r}: no such file and no shipped track of that name "
                         f"(shipped: {', '.join(builtin_tracks())})")
    return path


def _number(where: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TrackError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def parse_track(data: dict, source: str = "<track>") -> Track:
    gates_raw = data.get("gate")
    if not isinstance(gates_raw, list) or not gates_raw:
        raise TrackError(f"{source}: no [[gate]] entries")
    gates = []
    for i, g in enumerate(gates_raw, start=1):
        where = f"{source}: gate {i}"
        if not isinstance(g, dict):
            raise TrackError(f"{where}: expected a table")
        unknown = set(g) - {"position_ned", "yaw_deg", "width", "height"}
        if unknown:
            raise TrackError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
        pos = g.get("position_ned")
        if not isinstance(pos, list) or len(pos) != 3:
            raise TrackError(f"{where}: position_ned must be [north, east, down] in metres")
        p = tuple(_number(f"{where} position_ned", v) for v in pos)
        width = _number(f"{where} width", g.get("width", 2.0))
        height = _number(f"{where} height", g.get("height", 2.0))
        if not (0.2 <= width <= 20 and 0.2 <= height <= 20):
            raise TrackError(f"{where}: width and height must be 0.2..20 m, got {width} x {height}")
        if p[2] - height / 2 >= 0 and p[2] > 0:
            raise TrackError(f"{where}: the gate is below the ground (down {p[2]} m)")
        gates.append(Gate((p[0], p[1], p[2]), _number(f"{where} yaw_deg", g.get("yaw_deg", 0.0)), width, height))
    name = str(data.get("name", Path(source).stem))
    return Track(name=name, description=str(data.get("description", "")), gates=tuple(gates), source=source)


def load_track(spec: str | Path) -> Track:
    """Load a shipped track by name or a track file; `TrackError` says what is wrong."""
    path = resolve_track(spec)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise TrackError(f"{path}: {e}") from None
    return parse_track(data, str(path))
