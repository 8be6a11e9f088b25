"""`omnirace study`: run the paper's user study again with your own participants.

  omnirace study new DIR --participants 10 --groups beginner:5,intermediate:5 [--order rc-first|counterbalanced]
  omnirace study fly DIR --participant P01 --interface rc --trial 1 [--practice] [--pilot human|virtual]
  omnirace study import DIR answers.csv        questionnaire sheets from a CSV (see `study import --help`)
  omnirace study form DIR [--port 8091]        the questionnaires as a local web form
  omnirace study report DIR [--out DIR/report] Table I, Table II and the figures
  omnirace study simulate DIR [--participants 4 --trials 3 --track paper]   virtual pilots, synthetic answers

Practice runs (`fly --practice`) are recorded like trials and never scored; a trial, a sheet or a study is never
overwritten.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.track import TrackError, load_track
from tools.study.folder import Interface, Order, StudyError


def _parser(prog: str, doc: str) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(prog=f"omnirace study {prog}", description=doc,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)


def cmd_new(argv: list[str]) -> int:
    from tools.study.folder import create

    p = _parser("new", "Make a study folder: participants, their groups and the order they fly the interfaces.")
    p.add_argument("dir", type=Path)
    p.add_argument("--participants", required=True, help="a count (P01..PNN) or ids, comma-separated")
    p.add_argument("--groups", required=True, help="NAME:COUNT,... in participant order, or one group per participant")
    p.add_argument("--order", default=Order.RC_FIRST.value, choices=[o.value for o in Order],
                   help="which interface each participant flies first: rc-first (the paper's), gesture-first, "
                        "counterbalanced (alternating within each group) or any [rc-first]")
    p.add_argument("--track", default="paper", help="a shipped track or a track TOML file [paper]")
    p.add_argument("--trials", type=int, default=3, help="scored trials per interface [3]")
    ns = p.parse_args(argv)
    load_track(ns.track)
    st = create(ns.dir, ns.participants, ns.groups, Order(ns.order), ns.track, ns.trials)
    for q in st.participants:
        print(f"{q.id}  {q.group:<14} {' then '.join(i.value for i in q.order)}")
    print(f"study written to {ns.dir}/study.json")
    return 0


def cmd_fly(argv: list[str]) -> int:
    from tools.study.fly import TrialRequest, fly
    from tools.study.folder import load
    from tools.study.virtual_rc import Skill

    p = _parser("fly", "Fly and record one trial: MCAP recording, trajectory, race metrics.\n\n"
                + (sys.modules["tools.study.fly"].__doc__ or ""))
    p.add_argument("dir", type=Path)
    p.add_argument("--participant", required=True)
    p.add_argument("--interface", required=True, choices=[i.value for i in Interface])
    p.add_argument("--trial", type=int, required=True, help="trial number (practice runs are numbered apart)")
    p.add_argument("--practice", action="store_true", help="a practice run: recorded, never scored")
    p.add_argument("--pilot", default="human", choices=["human", "virtual"],
                   help="human: the participant's joystick or hand; virtual: the virtual pilot [human]")
    p.add_argument("--skill", default=None, choices=[s.value for s in Skill],
                   help="the virtual pilot's skill [the participant's group when it is one of these]")
    p.add_argument("--seed", type=int, default=0, help="the virtual pilot's noise seed [0]")
    p.add_argument("--device", default="joystick:0", help="the RC service's device [joystick:0]")
    p.add_argument("--link", default="", help="fly this MAVLink autopilot instead of the simulator")
    p.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds [240]")
    ns = p.parse_args(argv)
    st = load(ns.dir)
    part = st.participant(ns.participant)
    skill = Skill(ns.skill) if ns.skill else (Skill(part.group) if part.group in set(Skill) else Skill.INTERMEDIATE)
    info = fly(st, TrialRequest(part.id, Interface(ns.interface), ns.trial, ns.practice, ns.pilot, skill, ns.seed,
                                ns.link, ns.device, ns.timeout))
    print(f"{info['outcome']}; {'practice, not scored' if ns.practice else 'scored' if info['scored'] else 'NOT scored'}")
    return 0 if info["outcome"] == "complete" else 1


def cmd_import(argv: list[str]) -> int:
    from tools.study import sheets
    from tools.study.folder import load

    p = _parser("import", sheets.__doc__ or "")
    p.add_argument("dir", type=Path)
    p.add_argument("csv", type=Path)
    ns = p.parse_args(argv)
    written = sheets.import_csv(load(ns.dir), ns.csv)
    print(f"{len(written)} sheets written")
    return 0


def cmd_form(argv: list[str]) -> int:
    from tools.study import sheets
    from tools.study.folder import load

    p = _parser("form", "The NASA-TLX, SUS and UEQ as one local web form; each submission is checked and saved.")
    p.add_argument("dir", type=Path)
    p.add_argument("--port", type=int, default=8091, help="port on 127.0.0.1 [8091]")
    ns = p.parse_args(argv)
    sheets.serve_form(load(ns.dir), ns.port)
    return 0


def cmd_report(argv: list[str]) -> int:
    from tools.study import report
    from tools.study.folder import load

    p = _parser("report", report.__doc__ or "")
    p.add_argument("dir", type=Path)
    p.add_argument("--out", type=Path, default=None, help="output folder [DIR/report]")
    ns = p.parse_args(argv)
    out = ns.out or ns.dir / "report"
    res = report.build(load(ns.dir), out)
    for line in res["problems"]:
        print(f"note: {line}")
    print(f"report written to {out}/ (table1.md/.csv, table2.md/.csv, figure_*.png, results.json)")
    return 0


def cmd_simulate(argv: list[str]) -> int:
    from tools.study import simulate

    p = _parser("simulate", simulate.__doc__ or "")
    p.add_argument("dir", type=Path)
    p.add_argument("--participants", type=int, default=4, help="half beginners, half intermediates [4]")
    p.add_argument("--trials", type=int, default=3, help="trials per interface [3]")
    p.add_argument("--track", default="paper", help="a shipped track or a track TOML file [paper]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=240.0, help="per trial, seconds [240]")
    ns = p.parse_args(argv)
    if not 1 <= ns.participants <= 40:
        raise StudyError(f"--participants {ns.participants}: must be 1..40")
    load_track(ns.track)
    simulate.simulate(ns.dir, ns.participants, ns.trials, ns.track, ns.seed, ns.timeout)
    print(f"report written to {ns.dir}/report/")
    return 0


COMMANDS = {"new": cmd_new, "fly": cmd_fly, "import": cmd_import, "form": cmd_form, "report": cmd_report,
            "simulate": cmd_simulate}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        sys.stdout.write((__doc__ or "") + "\n")
        return 0 if argv else 2
    cmd = COMMANDS.get(argv[0])
    if cmd is None:
        sys.stderr.write(f"omnirace study: unknown command {argv[0]!r} (expected: {', '.join(COMMANDS)})\n")
        return 2
    try:
        return cmd(argv[1:])
    except (StudyError, TrackError) as e:
        sys.stderr.write(f"omnirace study {argv[0]}: {e}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
