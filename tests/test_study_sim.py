"""The simulated study end to end, as a researcher runs it: `omnirace study simulate` flies virtual gesture and
virtual RC pilots of both skill levels in the simulated ArduCopter (each service its own process), fills in
synthetic questionnaires and writes the report.

What the vehicle did is read from the simulator's own trajectory log: the RC trials flew through the gates in
LOITER (RC override), the gesture trials in GUIDED. CI flies a reduced study, one participant per group and one
trial per interface on the short track (four flights, about 45 s each on a quiet machine); `--participants 10
--trials 3 --track paper` is the paper's, which takes about an hour.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from common.messages import CommandSource
from common.record import read_messages
from common.track import load_track
from tests.support import REPO

pytest.importorskip("scipy", reason="the study extra (scipy) is not installed")
pytest.importorskip("matplotlib", reason="the report extra (matplotlib) is not installed")


def sim_log(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def closest_to(rows: list[dict[str, str]], point: tuple[float, float, float]) -> float:
    return min(math.dist(point, (float(r["north"]), float(r["east"]), float(r["down"]))) for r in rows)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("study") / "sim"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "study", "simulate", str(root), "--participants", "2",
                        "--trials", "1", "--track", "short", "--timeout", "150"], cwd=REPO, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return root


def test_every_trial_flew_the_track(study: Path):
    track = load_track("short")
    for interface, mode in (("rc", "LOITER"), ("gesture", "GUIDED")):
        for pid in ("P01", "P02"):
            d = study / "trials" / pid / interface / "trial1"
            info = json.loads((d / "trial.json").read_text())
            assert info["outcome"] == "complete" and info["scored"], info
            rows = sim_log(d / "trajectory.csv")  # written by the simulator process
            # the race, between the take-off's climb and the landing, in the interface's mode
            racing = [r for r in rows if r["landed_state"] == "IN_AIR" and float(r["down"]) < -1.0]
            assert racing
            share = sum(r["mode"] == mode for r in racing) / len(racing)
            assert share > 0.8, f"{pid} {interface}: {share:.2f} of the flight in {mode}"
            for i, gate in enumerate(track.gates, start=1):
                # through the opening: within half its width of the centre
                assert closest_to(racing, tuple(gate.position_ned)) < gate.width / 2, f"{pid} {interface} gate {i}"
            assert rows[-1]["armed"] == "0"  # landed and disarmed at the end


def test_the_rc_trial_was_flown_by_the_rc_service(study: Path):
    rec = study / "trials" / "P01" / "rc" / "trial1" / "recording.mcap"
    cmds = [m for _t, key, m in read_messages(rec) if key.endswith("/command/rc")]
    assert cmds and all(c.source is CommandSource.RC for c in cmds)
    assert any(c.setpoint.forward > 0.5 for c in cmds)  # the sticks pushed forward
    assert {c.action.value for c in cmds} >= {"arm", "takeoff", "land"}


def test_the_report_pairs_both_participants(study: Path):
    out = study / "report"
    with (out / "table1.csv").open() as fh:
        lap = next(r for r in csv.DictReader(fh) if r["group"] == "all" and r["measure"] == "Lap time (s)")
    assert lap["n"] == "2" and lap["gesture_mean"] != "n/a" and lap["rc_mean"] != "n/a"
    with (out / "table2.csv").open() as fh:
        t2 = {r["measure"]: r for r in csv.DictReader(fh) if r["group"] == "all"}
    assert t2["SUS"]["n"] == "2" and t2["UEQ Novelty"]["n"] == "2" and t2["NASA-TLX overall"]["n"] == "2"
    for png in ("figure_trajectories.png", "figure_tlx.png", "figure_ueq.png"):
        assert (out / png).stat().st_size > 5000
