"""A study folder: `study.json` (participants, groups, interface order, track, trials), one folder per trial,
and the questionnaire sheets.

    DIR/study.json
    DIR/trials/<participant>/<interface>/trial<N>/     trial.json, metrics.json, trajectory.csv, recording.mcap
    DIR/trials/<participant>/<interface>/practice<N>/  the same, never scored
    DIR/questionnaires/<participant>/<interface>/<tlx|sus|ueq>.json   the answers as given
"""

from __future__ import annotations

import enum
import json
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

STUDY_FILE = "study.json"
ID = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


class StudyError(ValueError):
    """A study folder or request that cannot be used; one line for the user."""


class Interface(enum.StrEnum):
    GESTURE = "gesture"
    RC = "rc"


class Order(enum.StrEnum):
    RC_FIRST = "rc-first"  # the paper's
    GESTURE_FIRST = "gesture-first"
    COUNTERBALANCED = "counterbalanced"  # alternating within each group
    ANY = "any"


@dataclass
class Participant:
    id: str
    group: str
    order: list[Interface]


@dataclass
class Study:
    root: Path
    track: str
    trials: int
    order: Order
    participants: list[Participant] = field(default_factory=list)

    def participant(self, pid: str) -> Participant:
        for p in self.participants:
            if p.id == pid:
                return p
        raise StudyError(f"no participant {pid!r} in {self.root / STUDY_FILE} "
                         f"(participants: {', '.join(p.id for p in self.participants)})")

    @property
    def groups(self) -> list[str]:
        return list(dict.fromkeys(p.group for p in self.participants))

    def trial_dir(self, pid: str, interface: Interface, n: int, practice: bool = False) -> Path:
        return self.root / "trials" / pid / interface.value / (f"practice{n}" if practice else f"trial{n}")

    def sheet_path(self, pid: str, interface: Interface, kind: str) -> Path:
        return self.root / "questionnaires" / pid / interface.value / f"{kind}.json"

    def save(self) -> None:
        data = {"version": 1, "track": self.track, "trials": self.trials, "order": self.order.value,
                "participants": [{**asdict(p), "order": [i.value for i in p.order]} for p in self.participants]}
        (self.root / STUDY_FILE).write_text(json.dumps(data, indent=2) + "\n")


def parse_participants(participants: str, groups: str) -> list[tuple[str, str]]:
    """'10' or 'P01,P02,...' and 'beginner:5,intermediate:5' or one group per participant."""
    p = participants.strip()
    ids = [f"P{i:02d}" for i in range(1, int(p) + 1)] if p.isdigit() else [x.strip() for x in p.split(",") if x.strip()]
    if not ids:
        raise StudyError("--participants: give a count or a comma-separated list of ids")
    bad = [i for i in ids if not ID.match(i)]
    if bad:
        raise StudyError(f"--participants: {bad[0]!r} is not an id (letters, digits, - and _, at most 32)")
    if len(set(ids)) != len(ids):
        raise StudyError("--participants: an id appears twice")
    parts = [g.strip() for g in groups.split(",") if g.strip()]
    names: list[str] = []
    if parts and all(":" in g for g in parts):
        for g in parts:
            name, _, count = g.partition(":")
            if not count.isdigit():
                raise StudyError(f"--groups {g!r}: expected NAME:COUNT")
            names += [name.strip()] * int(count)
    else:
        names = parts
    if len(names) != len(ids):
        raise StudyError(f"--groups names {len(names)} participants, --participants {len(ids)}")
    if any(not ID.match(n) for n in names):
        raise StudyError("--groups: a group name must be letters, digits, - and _")
    return list(zip(ids, names, strict=True))


def interface_orders(members: list[tuple[str, str]], order: Order) -> list[list[Interface]]:
    first = {Order.RC_FIRST: Interface.RC, Order.GESTURE_FIRST: Interface.GESTURE}
    out = []
    seen: dict[str, int] = {}
    for _pid, group in members:
        k = seen.get(group, 0)
        seen[group] = k + 1
        if order is Order.COUNTERBALANCED:
            a = Interface.RC if k % 2 == 0 else Interface.GESTURE
        else:
            a = first.get(order, Interface.RC)
        out.append([a, Interface.GESTURE if a is Interface.RC else Interface.RC])
    return out


def create(root: Path, participants: str, groups: str, order: Order, track: str, trials: int) -> Study:
    if (root / STUDY_FILE).exists():
        raise StudyError(f"{root / STUDY_FILE} exists: a study is never overwritten")
    if not 1 <= trials <= 20:
        raise StudyError(f"--trials {trials}: must be 1..20")
    members = parse_participants(participants, groups)
    orders = interface_orders(members, order)
    study = Study(root=root, track=track, trials=trials, order=order,
                  participants=[Participant(p, g, o) for (p, g), o in zip(members, orders, strict=True)])
    root.mkdir(parents=True, exist_ok=True)
    study.save()
    return study


def load(root: Path) -> Study:
    path = root / STUDY_FILE
    try:
        data = json.loads(path.read_text())
        return Study(root=root, track=str(data["track"]), trials=int(data["trials"]), order=Order(data["order"]),
                     participants=[Participant(str(p["id"]), str(p["group"]), [Interface(i) for i in p["order"]])
                                   for p in data["participants"]])
    except FileNotFoundError:
        raise StudyError(f"{root}: not a study folder (no {STUDY_FILE}; make one with `omnirace study new`)") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StudyError(f"{path}: unreadable: {e}") from None
