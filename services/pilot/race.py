"""`omnirace race eval TRAJECTORY [--track FILE] --out DIR`: race metrics and trajectory plots.

TRAJECTORY is the simulator's trajectory CSV (`omnirace sim --trajectory FILE`, or the demo's), or a telemetry
recording (`omnirace record 'omnirace/*/telemetry' --out FILE.mcap`). The report is `metrics.json`,
`report.md` (the paper's Table I: time, path length, average velocity) and two PNGs: top-down and 3-D.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common.track import Track, TrackError, load_track
from services.pilot.evaluate import (
    DEFAULT_START_SPEED,
    RaceResult,
    Trajectory,
    TrajectoryError,
    evaluate,
    from_samples,
    load_csv,
)


def load_trajectory(path: Path) -> Trajectory:
    """A CSV trajectory, or the Telemetry positions of an MCAP recording (timed by the recording)."""
    if path.suffix.lower() != ".mcap":
        return load_csv(path)
    from common.keys import Stream
    from common.record import read_messages

    samples = []
    try:
        for t, _key, msg in read_messages(path, Stream.TELEMETRY):
            if getattr(msg, "has_position", False):
                samples.append((t, list(msg.position_ned)))
    except Exception as e:  # a truncated or foreign file: say which, do not trace back
        raise TrajectoryError(f"{path}: cannot read the recording: {e}") from None
    return from_samples(samples, str(path))


# ---------------------------------------------------------------------------------------------------------
# Plots (matplotlib with the Agg backend: no display needed)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_top(traj: Trajectory, track: Track, res: RaceResult, path: Path) -> None:
    """Top-down view: east to the right, north up; gates as bars across their opening, numbered."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    e, n = traj.pos[:, 1], traj.pos[:, 0]
    speed = np.concatenate([[0.0], np.linalg.norm(np.diff(traj.pos, axis=0), axis=1) /
                            np.maximum(np.diff(traj.t), 1e-9)])
    ax.plot(e, n, color="0.75", lw=0.8, zorder=1)
    sc = ax.scatter(e, n, c=speed, s=4, cmap="viridis", zorder=2)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="speed (m/s)")
    passed = {p["gate"] for p in res.passes}
    for i, g in enumerate(track.gates, start=1):
        c, a = g.centre, g.across * g.width / 2
        colour = "tab:green" if i in passed else "tab:red"
        ax.plot([c[1] - a[1], c[1] + a[1]], [c[0] - a[0], c[0] + a[0]], color=colour, lw=3, zorder=3)
        ax.annotate("", xy=(c[1] + g.normal[1] * 0.8, c[0] + g.normal[0] * 0.8), xytext=(c[1], c[0]),
                    arrowprops={"arrowstyle": "->", "color": colour}, zorder=3)
        ax.text(c[1] + a[1] * 1.4, c[0] + a[0] * 1.4, str(i), fontsize=9, ha="center", va="center")
    ax.plot(e[0], n[0], "k^", ms=8, label="take-off")
    for p in res.passes:
        ax.plot(p["point_ned"][1], p["point_ned"][0], "kx", ms=6)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"{track.name}: {res.gates_passed}/{res.gates_total} gates" +
                 (f", {res.lap_time_s:.1f} s" if res.lap_time_s else ""))
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_3d(traj: Trajectory, track: Track, res: RaceResult, path: Path) -> None:
    """3-D view with the gates' openings as rectangles; height up (minus NED down)."""
    plt = _pyplot()
    fig = plt.figure(figsize=(8, 6), dpi=110)
    ax = fig.add_subplot(projection="3d")
    ax.plot(traj.pos[:, 1], traj.pos[:, 0], -traj.pos[:, 2], color="tab:blue", lw=1.2, label="trajectory")
    passed = {p["gate"] for p in res.passes}
    for i, g in enumerate(track.gates, start=1):
        c = np.vstack([g.corners(), g.corners()[:1]])
        colour = "tab:green" if i in passed else "tab:red"
        ax.plot(c[:, 1], c[:, 0], -c[:, 2], color=colour, lw=2)
        ax.text(g.centre[1], g.centre[0], -g.centre[2] + g.height / 2 + 0.3, str(i), fontsize=8)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("height (m)")
    span = np.ptp(np.vstack([traj.pos, *(g.corners() for g in track.gates)]), axis=0)
    ax.set_box_aspect((max(span[1], 1.0), max(span[0], 1.0), max(span[2], 1.0) * 2))
    ax.set_title(f"{track.name}: trajectory and gates")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------------
# Report


def _fmt(v: float | None, unit: str, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f} {unit}"


def markdown(res: RaceResult, track: Track, extra: dict[str, Any] | None = None) -> str:
    lines = [
        f"# Race report: {track.name}",
        "",
        track.description,
        "",
        f"Trajectory: `{res.source}` ({res.samples} samples).",
        "",
        f"Gates passed in order: **{res.gates_passed}/{res.gates_total}**"
        + (" (complete)" if res.complete else " (INCOMPLETE)"),
        "",
        "| metric (paper, Table I) | value |",
        "|---|---|",
        f"| lap time | {_fmt(res.lap_time_s, 's')} |",
        f"| path length | {_fmt(res.path_length_m, 'm')} |",
        f"| average velocity | {_fmt(res.average_velocity_ms, 'm/s')} |",
        f"| top speed | {_fmt(res.max_velocity_ms, 'm/s')} |",
        f"| straight line through the crossing points | {_fmt(res.straight_line_m, 'm')} |",
        f"| straight line through the gate centres | {_fmt(res.centreline_m, 'm')} |",
        "",
    ]
    if res.passes:
        lines += ["| gate | split (s) | off centre: right, below (m) |", "|---|---|---|"]
        for p in res.passes:
            split = "n/a" if p["split_s"] is None else f"{p['split_s']:.2f}"
            lines.append(f"| {p['gate']} | {split} | {p['lateral_m']:+.2f}, {p['vertical_m']:+.2f} |")
        lines.append("")
    if res.misses:
        lines.append(f"Missed attempts (the next gate's plane crossed outside its opening): {len(res.misses)}.")
        lines.append("")
    for k, v in (extra or {}).items():
        lines.append(f"- {k}: {v}")
    lines += ["", "![top-down](trajectory_top.png)", "", "![3-D](trajectory_3d.png)", ""]
    return "\n".join(lines)


def write_report(traj: Trajectory, track: Track, out: Path, extra: dict[str, Any] | None = None,
                 start_speed: float = DEFAULT_START_SPEED) -> RaceResult:
    """Evaluate and write metrics.json, report.md and the two PNGs into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    res = evaluate(traj, track, start_speed)
    data = res.to_dict()
    if extra:
        data["run"] = extra
    (out / "metrics.json").write_text(json.dumps(data, indent=2) + "\n")
    (out / "report.md").write_text(markdown(res, track, extra))
    plot_top(traj, track, res, out / "trajectory_top.png")
    plot_3d(traj, track, res, out / "trajectory_3d.png")
    return res


def summary(res: RaceResult) -> str:
    return (f"gates {res.gates_passed}/{res.gates_total}{'' if res.complete else ' (incomplete)'}, "
            f"lap time {_fmt(res.lap_time_s, 's')}, path length {_fmt(res.path_length_m, 'm')}, "
            f"average velocity {_fmt(res.average_velocity_ms, 'm/s')}")


def _eval(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnirace race eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trajectory", type=Path, help="trajectory CSV (time/t, north, east, down) or telemetry .mcap")
    p.add_argument("--track", default="paper", help="a shipped track (short, paper) or a track TOML file [paper]")
    p.add_argument("--out", type=Path, default=Path("report"), help="output folder [report]")
    p.add_argument("--start-speed", type=float, default=DEFAULT_START_SPEED,
                   help="horizontal speed that starts the race clock, m/s [%(default)s]")
    ns = p.parse_args(argv)
    try:
        track = load_track(ns.track)
        traj = load_trajectory(ns.trajectory)
    except (TrackError, TrajectoryError) as e:
        sys.stderr.write(f"omnirace race eval: {e}\n")
        return 2
    res = write_report(traj, track, ns.out, start_speed=ns.start_speed)
    sys.stdout.write(summary(res) + f"\nreport written to {ns.out}/\n")
    return 0 if res.complete else 1


TOOLS = {"eval": _eval}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        sys.stdout.write("usage: omnirace race eval TRAJECTORY [--track FILE] [--out DIR]\n\n"
                         "Race metrics (gates passed in order, lap time, path length, average velocity) and "
                         "top-down and 3-D trajectory plots.\nSee `omnirace race eval --help`.\n")
        return 0 if argv else 2
    tool = TOOLS.get(argv[0])
    if tool is None:
        sys.stderr.write(f"omnirace race: unknown command {argv[0]!r} (expected: {', '.join(TOOLS)})\n")
        return 2
    return tool(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
