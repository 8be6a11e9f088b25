"""The pilot as a real process on a private mesh, and `omnirace demo` flying the short track end to end.

The demo test runs sim, flightlink, arbiter, gesture and pilot as separate processes over real Zenoh and real
MAVLink bytes (about a minute). It needs the gesture model; without one it is skipped with the reason.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from common.bus import Bus
from common.keys import Stream
from common.messages import Hand, ServiceStatus, decode
from common.track import load_track
from services.gesture.core import DEFAULT_WEIGHTS
from services.handpose.core import pose_from_points
from tests.support import REPO


def gesture_model() -> Path:
    path = Path(os.environ.get("OMNIRACE_GESTURE_MODEL", DEFAULT_WEIGHTS))
    if not path.is_file():
        pytest.skip(f"no gesture model at {path} (train one with `omnirace gesture train`, "
                    "or point OMNIRACE_GESTURE_MODEL at one)")
    return path


def test_pilot_process_publishes_handpose_like_hands_and_waits(mesh):
    mesh.start("pilot", "--track", "short")
    got: list[Hand] = []
    enough = threading.Event()
    with mesh.session() as s:
        bus = Bus(s, mesh.cfg)

        def on_hand(h: Hand) -> None:
            got.append(h)
            if len(got) >= 10:
                enough.set()

        bus.subscribe(Stream.HAND, on_hand)
        assert enough.wait(20), "no Hand messages from the pilot"
        replies = s.get(mesh.cfg.keys.status("pilot"), timeout=5.0)
        status = [decode(r.ok.payload.to_bytes(), ServiceStatus) for r in replies if r.ok is not None]
    assert status and status[0].details["step"] == "waiting"  # no vehicle, no arbiter: it does not start
    assert status[0].details["gates_total"] == len(load_track("short").gates)
    for h in got:
        assert h.detected and h.landmarks_px is not None and h.landmarks_m is not None and h.valid is not None
        m = h.landmarks_m.numpy().astype(np.float64)
        assert h.pose == pose_from_points(m, h.valid.numpy(), h.handedness)
    seqs = [h.header.seq for h in got]
    assert seqs == sorted(seqs)


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["time"]) for r in rows])
    pos = np.array([[float(r["north"]), float(r["east"]), float(r["down"])] for r in rows])
    return t, pos


@pytest.mark.slow
def test_demo_flies_the_short_track_end_to_end(tmp_path):
    model = gesture_model()
    out = tmp_path / "report"
    env = dict(os.environ, OMNIRACE_GESTURE_MODEL=str(model), PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, "-m", "services.pilot.demo", "--track", "short", "--out", str(out),
                           "--timeout", "150"], cwd=REPO, env=env, capture_output=True, text=True, timeout=200)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted((out / "logs").glob("*.log")))
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{logs}"
    track = load_track("short")
    n = len(track.gates)
    for i in range(1, n + 1):
        assert f"gate {i}/{n} passed" in proc.stdout  # progress while flying
    assert "race complete" in proc.stdout and "lap time" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["gates_passed"] == n
    for name in ("report.md", "trajectory_top.png", "trajectory_3d.png", "trajectory.csv"):
        assert (out / name).stat().st_size > 0, name
    # independently of the evaluator: the simulator's own log goes near every gate centre, in order
    t, pos = read_trajectory(out / "trajectory.csv")
    times = []
    for g in track.gates:
        d = np.linalg.norm(pos - g.centre, axis=1)
        assert d.min() < 0.5 * np.hypot(g.width, g.height), "the path never came through the gate"
        times.append(t[int(np.argmin(d))])
    assert times == sorted(times)
    seg = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert seg.sum() >= metrics["path_length_m"] >= metrics["straight_line_m"] > 0
    assert metrics["path_length_m"] >= 0.95 * track.centreline_m()
    assert metrics["average_velocity_ms"] == pytest.approx(metrics["path_length_m"] / metrics["lap_time_s"])
    # the drone is back on the ground and every process stopped cleanly
    assert pos[-1][2] > -0.2
    assert "pilot 0, gesture 0, arbiter 0, flightlink 0, sim 0" in proc.stdout


def test_demo_rejects_bad_arguments_before_starting_anything(tmp_path, capsys):
    from services.pilot.demo import main as demo_main

    assert demo_main(["--track", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "r")]) == 2
    assert "no such file and no shipped track" in capsys.readouterr().err
    assert demo_main(["--gesture-model", str(tmp_path / "w.npz"), "--out", str(tmp_path / "r")]) == 2
    assert "--gesture-model" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_demo_with_link_measures_the_race_as_the_simulators_own_trajectory(tmp_path, mesh):
    """`--link` takes positions from Telemetry only: stamped by the autopilot's clock they must give the race the
    simulator logged itself (the extra Telemetry flightlink publishes on each outcome made 30 m/s of jitter)."""
    from common.autopilot import sim_args
    from common.bus import find_free_port_base
    from services.pilot.evaluate import evaluate, from_samples

    model = gesture_model()
    port = find_free_port_base(1)
    sim_csv = tmp_path / "sim_trajectory.csv"
    # an autopilot of its own, on another mesh than the demo's: the demo reaches it by MAVLink only
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "1", "--trajectory",
               str(sim_csv), *sim_args())
    out = tmp_path / "report"
    env = dict(os.environ, OMNIRACE_GESTURE_MODEL=str(model), PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, "-m", "services.pilot.demo", "--track", "short", "--out", str(out),
                           "--link", f"tcp:127.0.0.1:{port}", "--timeout", "150"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    assert (out / "telemetry_trajectory.csv").is_file() and not (out / "trajectory.csv").exists()
    seen = json.loads((out / "metrics.json").read_text())
    # the simulator's log on its physics clock (column t), the clock its positions were computed on; its wall
    # time column is when each row was written, which a loaded machine delays
    with sim_csv.open() as f:
        rows = list(csv.DictReader(f))
    truth = evaluate(from_samples([(float(r["t"]), [float(r["north"]), float(r["east"]), float(r["down"])])
                                   for r in rows], str(sim_csv)), load_track("short"))
    assert seen["complete"] and truth.complete
    for name in ("lap_time_s", "path_length_m", "average_velocity_ms", "max_velocity_ms"):
        assert seen[name] == pytest.approx(getattr(truth, name), rel=0.02), name
