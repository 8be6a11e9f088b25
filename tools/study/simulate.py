"""A simulated study: virtual pilots of two skill levels fly both interfaces in the simulator, synthetic
questionnaire answers are filled in, and the report is made. It exercises every step a real study takes, with
made-up people: its numbers say nothing about the interfaces."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tools.study import folder
from tools.study.fly import TrialRequest, fly
from tools.study.folder import Interface, Order, Study, StudyError
from tools.study.questionnaires import TLX_MARKS, UEQ_REVERSED, Questionnaire, TlxDimension, items_of
from tools.study.report import build
from tools.study.sheets import save_sheet
from tools.study.virtual_rc import Skill

GROUPS = (Skill.BEGINNER, Skill.INTERMEDIATE)
# the made-up people's leanings: workload mark (0..20), agreement (-1..1) with the positive wording
LEANING = {Interface.GESTURE: (6.0, 0.5), Interface.RC: (9.0, 0.1)}


def synthetic_sheets(rng: np.random.Generator, interface: Interface) -> dict[Questionnaire, dict[str, int]]:
    workload, liking = LEANING[interface]
    me = rng.normal(0.0, 0.3)  # this participant's own tendency
    tlx = {d.value: int(np.clip(round(rng.normal(workload - 4 * me, 2.5)), 0, TLX_MARKS)) for d in TlxDimension}
    sus = {}
    for i in range(1, 11):
        agree = np.clip(liking + me + rng.normal(0, 0.35), -1, 1)  # -1..1 towards the positive statement
        v = 3 + 2 * agree if i % 2 else 3 - 2 * agree  # even items are worded negatively
        sus[f"q{i}"] = int(np.clip(round(v), 1, 5))
    ueq = {}
    for i in range(1, 27):
        pos = np.clip(4 + 3 * (liking + me) + rng.normal(0, 0.8), 1, 7)  # 7 = the positive term
        ueq[f"q{i}"] = int(round(8 - pos if i in UEQ_REVERSED else pos))
    out = {Questionnaire.TLX: tlx, Questionnaire.SUS: sus, Questionnaire.UEQ: ueq}
    assert all(set(s) == set(items_of(k)) for k, s in out.items())
    return out


def simulate(root: Path, participants: int, trials: int, track: str, seed: int = 0, timeout: float = 240.0,
             say=print) -> Study:
    half = participants // 2
    groups = f"{GROUPS[0].value}:{participants - half},{GROUPS[1].value}:{half}" if half else f"{GROUPS[0].value}:1"
    study = folder.create(root, str(participants), groups, Order.COUNTERBALANCED, track, trials)
    rng = np.random.default_rng(seed)
    for k, p in enumerate(study.participants):
        skill = Skill(p.group)
        for itf in p.order:
            for n in range(1, trials + 1):
                req = TrialRequest(p.id, itf, n, pilot="virtual", skill=skill, seed=seed + 100 * k + n,
                                   timeout=timeout)
                try:
                    info = fly(study, req, say=say)
                except StudyError as e:
                    # a pipeline that never got the drone off the ground flew nothing: one more attempt, said
                    # so, its logs kept beside the trial
                    say(f"{p.id} {itf.value} trial {n}: {e}; flying it again")
                    info = fly(study, req, say=say)
                say(f"{p.id} {itf.value} trial {n}: {info['outcome']} ({info['wall_time_s']} s)")
            for kind, sheet in synthetic_sheets(rng, itf).items():
                save_sheet(study, p.id, itf, kind, sheet)
    build(study, root / "report")
    return study
