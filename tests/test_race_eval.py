"""Race evaluation: gate crossing geometry, Table I metrics on a trajectory built by hand, tracks, the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from common.track import Gate, Track, TrackError, builtin_tracks, load_track, parse_track
from services.pilot.evaluate import GateCounter, Trajectory, TrajectoryError, evaluate, load_csv
from services.pilot.race import main as race_main

NORTH = Gate((4.0, 0.0, -2.0), 0.0, 2.0, 2.0)  # flown through heading north
EAST = Gate((8.0, 3.0, -2.0), 90.0, 2.0, 2.0)  # flown through heading east


def polyline(vertices: list[tuple[float, tuple[float, float, float]]], dt: float = 0.1) -> Trajectory:
    """Samples every dt along straight segments between (time, position) vertices, each vertex sampled too."""
    ts, ps = [], []
    for (t0, p0), (t1, p1) in zip(vertices, vertices[1:], strict=False):
        n = max(1, round((t1 - t0) / dt))
        for k in range(n):
            f = k / n
            ts.append(t0 + f * (t1 - t0))
            ps.append([a + f * (b - a) for a, b in zip(p0, p1, strict=True)])
    ts.append(vertices[-1][0])
    ps.append(list(vertices[-1][1]))
    return Trajectory(np.array(ts), np.array(ps), "synthetic")


def run(track: Track, traj: Trajectory) -> GateCounter:
    c = GateCounter(track)
    for t, p in zip(traj.t, traj.pos, strict=True):
        c.add(float(t), p)
    return c


# --- crossing geometry


def test_gates_passed_in_order_with_interpolated_crossings():
    track = Track("t", "", (NORTH, EAST))
    traj = polyline([(0.0, (0, 0, -2)), (4.0, (8, 0, -2)), (7.0, (8, 6, -2))])
    c = run(track, traj)
    assert c.complete and [x.gate for x in c.passed] == [0, 1]
    assert c.passed[0].time == pytest.approx(2.0) and c.passed[0].point == pytest.approx((4, 0, -2))
    assert c.passed[1].time == pytest.approx(5.5) and c.passed[1].point == pytest.approx((8, 3, -2))


def test_a_gate_out_of_order_does_not_count_and_must_be_flown_again():
    track = Track("t", "", (NORTH, EAST))
    # through the second gate first (eastwards at north 8), then the first one, and not the second again
    traj = polyline([(0.0, (8, 0, -2)), (3.0, (8, 6, -2)), (5.0, (0, 6, -2)), (7.0, (0, 0, -2)),
                     (9.0, (8, 0, -2))])
    c = run(track, traj)
    assert [x.gate for x in c.passed] == [0] and not c.complete
    # ... and once it is flown again, it counts
    more = polyline([(9.0, (8, 0, -2)), (12.0, (8, 6, -2))])
    for t, p in zip(more.t[1:], more.pos[1:], strict=True):
        c.add(float(t), p)
    assert [x.gate for x in c.passed] == [0, 1]


@pytest.mark.parametrize(
    ("offset", "expected_inside"),
    [((0.0, 0.9, 0.0), True), ((0.0, 1.1, 0.0), False), ((0.0, -1.1, 0.0), False),
     ((0.0, 0.0, 0.95), True), ((0.0, 0.0, 1.05), False), ((0.0, 0.5, -1.2), False)],
)
def test_crossing_inside_or_outside_the_opening(offset, expected_inside):
    track = Track("t", "", (NORTH,))
    a = np.array([0.0, 0.0, -2.0]) + offset
    b = np.array([8.0, 0.0, -2.0]) + offset
    c = run(track, Trajectory(np.array([0.0, 1.0]), np.stack([a, b]), "x"))
    assert c.complete is expected_inside
    if not expected_inside:
        assert len(c.missed) == 1 and c.missed[0].lateral == pytest.approx(offset[1])


def test_a_backwards_crossing_does_not_pass():
    track = Track("t", "", (NORTH,))
    c = run(track, polyline([(0.0, (8, 0, -2)), (2.0, (0, 0, -2))]))
    assert not c.passed and not c.missed


def test_a_slanted_gate_measures_the_opening_across_its_own_axis():
    gate = Gate((0.0, 0.0, -2.0), 45.0, 2.0, 2.0)
    track = Track("t", "", (gate,))
    d = math.sqrt(0.5)
    # along the gate's normal, displaced 0.9 m along its width (to the right of the flight direction)
    shift = np.array([-d, d, 0.0]) * 0.9
    a, b = np.array([-2 * d, -2 * d, -2.0]) + shift, np.array([2 * d, 2 * d, -2.0]) + shift
    c = run(track, Trajectory(np.array([0.0, 1.0]), np.stack([a, b]), "x"))
    assert c.complete and c.passed[0].lateral == pytest.approx(0.9)


# --- metrics


def test_table_one_metrics_on_a_known_trajectory():
    track = Track("t", "", (NORTH, EAST))
    hover = (0.0, 0.0, -2.0)
    corner = (8.0, 0.0, -2.0)
    end = (8.0, 6.0, -2.0)
    # hovers for 2 s, then 2 m/s north to the corner and 2 m/s east
    traj = polyline([(0.0, hover), (2.0, hover), (6.0, corner), (9.0, end)])
    res = evaluate(traj, track)
    # independently: the race starts when the drone leaves the hover (t = 2), ends at the second gate's plane
    # (east 3 on the second leg, 1.5 s into it)
    start, finish = 2.0, 6.0 + 3.0 / 2.0
    length = math.dist(hover, corner) + math.dist(corner, (8.0, 3.0, -2.0))
    assert res.complete and res.gates_passed == 2
    assert res.lap_time_s == pytest.approx(finish - start)
    assert res.path_length_m == pytest.approx(length)
    assert res.average_velocity_ms == pytest.approx(length / (finish - start))
    assert res.max_velocity_ms == pytest.approx(2.0)
    straight = math.dist(hover, (4.0, 0.0, -2.0)) + math.dist((4.0, 0.0, -2.0), (8.0, 3.0, -2.0))
    assert res.straight_line_m == pytest.approx(straight)
    assert res.path_length_m >= res.straight_line_m
    assert [p["split_s"] for p in res.passes] == pytest.approx([2.0, 5.5])


def test_path_length_is_at_least_the_straight_line_through_the_gates_on_a_wiggly_path():
    rng = np.random.default_rng(3)
    track = load_track("short")
    # a wobbly path through the gates' centres: noise on top of the straight segments
    pts = [np.array([0.0, 0.0, -2.0]), np.array([0.0, 0.0, -2.0]), *(g.centre - g.normal * 0.5 for g in track.gates)]
    pts[-1] = track.gates[-1].centre + track.gates[-1].normal * 2
    verts = []
    t = 0.0
    for i, p in enumerate(pts):
        verts.append((t, tuple(p)))
        t += 1.0 if i == 0 else 3.0
    traj = polyline(verts, dt=0.05)
    wobble = rng.normal(0.0, 0.08, traj.pos.shape)
    wobble[: int(1.0 / 0.05) + 1] = 0.0  # keep the hover still
    traj = Trajectory(traj.t, traj.pos + wobble, "wobbly")
    res = evaluate(traj, track)
    assert res.complete
    assert res.path_length_m >= res.straight_line_m > 0
    assert res.path_length_m >= 0.9 * res.centreline_m


def test_no_race_without_motion_or_gates():
    track = Track("t", "", (NORTH,))
    still = Trajectory(np.arange(5.0), np.zeros((5, 3)), "still")
    res = evaluate(still, track)
    assert res.gates_passed == 0 and res.lap_time_s is None and not res.complete


# --- tracks


def test_shipped_tracks():
    assert {"short", "paper"} <= set(builtin_tracks())
    paper = load_track("paper")
    assert len(paper.gates) == 10
    home = np.zeros(3)
    lap = paper.centreline_m(home) + float(np.linalg.norm(paper.gates[-1].centre - home))
    assert 80.0 <= lap <= 100.0
    short = load_track("short")
    assert 2 <= len(short.gates) <= 4
    for g in (*paper.gates, *short.gates):
        assert g.centre[2] + g.height / 2 < 0, "the whole opening is above the ground"


@pytest.mark.parametrize(
    ("data", "needle"),
    [({}, "no [[gate]]"),
     ({"gate": [{"position_ned": [1, 2]}]}, "gate 1: position_ned"),
     ({"gate": [{"position_ned": [1, 2, -2], "width": 0.0}]}, "gate 1: width and height"),
     ({"gate": [{"position_ned": [1, 2, -2]}, {"position_ned": [1, 2, -2], "colour": "red"}]}, "gate 2: unknown"),
     ({"gate": [{"position_ned": [1, "x", -2]}]}, "finite number")],
)
def test_bad_tracks_say_what_is_wrong(data, needle):
    with pytest.raises(TrackError, match=needle.replace("[", r"\[")):
        parse_track(data, "bad.toml")


def test_unknown_track_names_the_shipped_ones(tmp_path):
    with pytest.raises(TrackError, match="short"):
        load_track(tmp_path / "nope.toml")


# --- files and the CLI


def write_sim_csv(path: Path, traj: Trajectory) -> None:
    """In the simulator's column layout (services.sim.main.TRAJECTORY_COLUMNS)."""
    from services.sim.main import TRAJECTORY_COLUMNS

    with path.open("w") as f:
        f.write(",".join(TRAJECTORY_COLUMNS) + "\n")
        for t, p in zip(traj.t, traj.pos, strict=True):
            row = {"time": 1.7e9 + t, "t": t, "north": p[0], "east": p[1], "down": p[2]}
            f.write(",".join(str(row.get(c, 0)) for c in TRAJECTORY_COLUMNS) + "\n")


def test_race_eval_cli_writes_the_report(tmp_path, capsys):
    track_file = tmp_path / "two.toml"
    track_file.write_text(
        'name = "two"\n'
        "[[gate]]\nposition_ned = [4.0, 0.0, -2.0]\nyaw_deg = 0.0\nwidth = 2.0\nheight = 2.0\n"
        "[[gate]]\nposition_ned = [8.0, 3.0, -2.0]\nyaw_deg = 90.0\nwidth = 2.0\nheight = 2.0\n")
    traj = polyline([(0.0, (0, 0, -2)), (2.0, (0, 0, -2)), (6.0, (8, 0, -2)), (9.0, (8, 6, -2))])
    csv_path = tmp_path / "trajectory.csv"
    write_sim_csv(csv_path, traj)
    assert len(load_csv(csv_path).t) == len(traj.t)
    out = tmp_path / "report"
    assert race_main(["eval", str(csv_path), "--track", str(track_file), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["gates_passed"] == 2 and metrics["complete"]
    assert metrics["lap_time_s"] == pytest.approx(5.5, abs=1e-6)
    assert metrics["path_length_m"] == pytest.approx(11.0, abs=1e-6)
    for png in ("trajectory_top.png", "trajectory_3d.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "lap time | 5.50 s" in md and "path length | 11.00 m" in md
    assert "gates 2/2" in capsys.readouterr().out


def test_race_eval_cli_rejects_bad_input(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(TrajectoryError, match="needs columns"):
        load_csv(bad)
    assert race_main(["eval", str(bad), "--track", "short", "--out", str(tmp_path / "r")]) == 2
    assert "needs columns" in capsys.readouterr().err
    assert race_main(["nope"]) == 2


def test_race_eval_from_a_telemetry_recording(tmp_path):
    """A telemetry MCAP (as `omnirace record` writes it) is a trajectory too; timed by the recording."""
    from common.keys import Keys, Stream
    from common.messages import LinkState, Telemetry, encode, new_header
    from common.record import Recorded, Recorder
    from services.pilot.race import load_trajectory

    traj = polyline([(0.0, (0, 0, -2)), (2.0, (0, 0, -2)), (6.0, (8, 0, -2)), (9.0, (8, 6, -2))])
    path = tmp_path / "telemetry.mcap"
    rec = Recorder(path)
    key = Keys("x").stream(Stream.TELEMETRY)
    t0 = 1.7e9
    # before the EKF has a position: no trajectory sample
    rec.write(Recorded(key, "Telemetry", encode(Telemetry(header=new_header("flightlink", 0, t0 - 1),
                                                          link=LinkState.CONNECTED)), int((t0 - 1) * 1e9)))
    for i, (t, p) in enumerate(zip(traj.t, traj.pos, strict=True)):
        msg = Telemetry(header=new_header("flightlink", i + 1, float(t0 + t)), link=LinkState.CONNECTED, has_position=True,
                        position_ned=[float(v) for v in p])
        rec.write(Recorded(key, "Telemetry", encode(msg), int(round((t0 + t) * 1e9))))
    rec.close()
    loaded = load_trajectory(path)
    assert len(loaded.t) == len(traj.t)
    res = evaluate(loaded, Track("t", "", (NORTH, EAST)))
    assert res.complete and res.lap_time_s == pytest.approx(5.5, abs=1e-3)
    assert res.path_length_m == pytest.approx(11.0, abs=1e-3)
