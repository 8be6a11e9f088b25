"""`omnirace study report` on a fixed study folder written here by hand: practice runs and unscored trials never
count, each participant's trials are averaged, the comparison is paired, overall and per group, and the tables
and figures are written. Expected values are worked by hand in the comments."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import REPO
from tools.study import folder
from tools.study.folder import Interface, Order

pytest.importorskip("scipy", reason="the study extra (scipy) is not installed")
pytest.importorskip("matplotlib", reason="the report extra (matplotlib) is not installed")

LAPS = {  # participant: (gesture trials, rc trials)
    "P01": ((20, 22), (30, 32)),
    "P02": ((24, 26), (28, 30)),
    "P03": ((15, 17), (20, 20)),
    "P04": ((18, 18), (17, None)),  # rc trial 2 incomplete
}
SUS_85 = [4, 2, 5, 1, 4, 2, 4, 1, 5, 2]
SUS = {"P01": (SUS_85, [3] * 10), "P02": ([5, 1] * 5, [3] * 10), "P03": ([3] * 10, [1, 5] * 5), "P04": (SUS_85, SUS_85)}


def trial(st: folder.Study, pid: str, itf: Interface, n: int, lap: float | None, practice: bool = False) -> None:
    d = st.trial_dir(pid, itf, n, practice)
    d.mkdir(parents=True)
    scored = lap is not None and not practice
    (d / "trial.json").write_text(json.dumps({"scored": scored, "outcome": "complete" if lap else "timeout"}))
    lap = lap or 50.0
    (d / "metrics.json").write_text(json.dumps({"lap_time_s": lap, "path_length_m": 2 * lap,
                                                "average_velocity_ms": 2.0}))


@pytest.fixture
def study_dir(tmp_path: Path) -> Path:
    root = tmp_path / "study"
    st = folder.create(root, "P01,P02,P03,P04", "beginner:2,intermediate:2", Order.RC_FIRST, "short", 2)
    for pid, (g, r) in LAPS.items():
        for itf, laps in ((Interface.GESTURE, g), (Interface.RC, r)):
            for n, lap in enumerate(laps, start=1):
                trial(st, pid, itf, n, lap)
    trial(st, "P01", Interface.GESTURE, 1, 999.0, practice=True)  # never scored
    for pid, (g, r) in SUS.items():
        for itf, answers in ((Interface.GESTURE, g), (Interface.RC, r)):
            path = st.sheet_path(pid, itf, "sus")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({f"q{i}": a for i, a in enumerate(answers, start=1)}))
    return root


def rows(path: Path) -> dict[tuple[str, str], dict[str, str]]:
    with path.open() as fh:
        return {(r["group"], r["measure"]): r for r in csv.DictReader(fh)}


def test_tables_from_a_fixed_folder(study_dir: Path):
    out = study_dir / "report"
    run = subprocess.run([sys.executable, "-m", "tools.cli", "study", "report", str(study_dir)], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    t1 = rows(out / "table1.csv")
    lap = t1[("all", "Lap time (s)")]
    # per participant means: gesture 21 25 16 18 (mean 20, SD sqrt(46/3)); rc 31 29 20 17 (the incomplete trial
    # and the practice run left out): mean 24.25
    assert (lap["n"], lap["gesture_mean"], lap["rc_mean"]) == ("4", "20.00", "24.25")
    assert float(lap["gesture_sd"]) == pytest.approx(math.sqrt(46 / 3), abs=0.005)
    # d = -10 -4 -4 +1: |d| ranks 4 2.5 2.5 1, V = 1; ties -> normal: mean 5, var 7.5 - 6/48 = 7.375,
    # z = (|1 - 5| - 0.5) / sqrt(7.375)
    assert (lap["V"], lap["method"]) == ("1.0", "normal")
    res = json.loads((out / "results.json").read_text())
    lap_all = next(r for r in res["table1"] if r["group"] == "all" and r["measure"] == "lap_time_s")
    z = 3.5 / math.sqrt(7.375)
    assert lap_all["wilcoxon"]["p"] == pytest.approx(math.erfc(z / math.sqrt(2)), rel=1e-6)
    # beginners: d = -10 -4, exact: V = 0, p = 2 x 1/4; intermediates: d = -4 +1, V = 1, p = 2 x 2/4 = 1
    beg = t1[("beginner", "Lap time (s)")]
    assert (beg["n"], beg["V"], beg["p"], beg["method"]) == ("2", "0.0", "0.500", "exact")
    inter = t1[("intermediate", "Lap time (s)")]
    assert (inter["V"], inter["p"], inter["method"]) == ("1.0", "1.000", "exact")

    t2 = rows(out / "table2.csv")
    sus = t2[("all", "SUS")]
    # gesture 85 100 50 85 (mean 80); rc 50 50 0 85; d = 35 50 50 0: the zero dropped, V = 1 + 2.5 + 2.5
    assert (sus["gesture_mean"], sus["rc_mean"], sus["n"]) == ("80.00", "46.25", "4")
    assert (sus["V"], sus["method"]) == ("6.0", "normal")
    assert t2[("all", "NASA-TLX overall")]["n"] == "0"  # no TLX sheets: nothing paired, said so
    assert any("no tlx sheet" in p for p in res["problems"])
    md = (out / "table2.md").read_text()
    assert "| all | SUS | 4 | 80.00 |" in md and "benchmark" in md
    for png in ("figure_trajectories.png", "figure_tlx.png", "figure_ueq.png"):
        assert (out / png).stat().st_size > 5000


def test_a_study_and_a_sheet_are_never_overwritten(study_dir: Path, tmp_path: Path):
    from tools.study.questionnaires import Questionnaire
    from tools.study.sheets import import_csv, save_sheet

    st = folder.load(study_dir)
    with pytest.raises(folder.StudyError, match="never overwritten"):
        folder.create(study_dir, "2", "a,b", Order.RC_FIRST, "short", 1)
    with pytest.raises(folder.StudyError, match="never replaced"):
        save_sheet(st, "P01", Interface.RC, Questionnaire.SUS, dict(zip([f"q{i}" for i in range(1, 11)], SUS_85,
                                                                         strict=True)))
    good = ["P01", "rc", "tlx", 10, 4, 12, 6, 14, 8]
    bad = ["P02", "rc", "tlx", 10, 4, 12, 6, 14, 21]  # 21 is off the 0..20 scale
    csv_path = tmp_path / "answers.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["participant", "interface", "questionnaire", "mental", "physical", "temporal", "performance",
                    "effort", "frustration"])
        w.writerows([good, bad])
    with pytest.raises(folder.StudyError, match="line 3.*frustration"):
        import_csv(st, csv_path)
    assert not st.sheet_path("P01", Interface.RC, "tlx").exists()  # nothing written from a file with a bad row


def test_counterbalanced_order_and_the_order_rule(tmp_path: Path):
    from tools.study.fly import TrialRequest, check_order

    st = folder.create(tmp_path / "s", "4", "beginner:2,intermediate:2", Order.COUNTERBALANCED, "short", 3)
    assert [p.order[0] for p in st.participants] == [Interface.RC, Interface.GESTURE, Interface.RC, Interface.GESTURE]
    with pytest.raises(folder.StudyError, match="rc first"):
        check_order(st, TrialRequest("P01", Interface.GESTURE, 1))
    check_order(st, TrialRequest("P01", Interface.GESTURE, 1, practice=True))  # practice is free
    check_order(st, TrialRequest("P02", Interface.GESTURE, 1))
    free = folder.create(tmp_path / "any", "1", "a", Order.ANY, "short", 3)
    check_order(free, TrialRequest("P01", Interface.GESTURE, 1))  # no order asked: none enforced
