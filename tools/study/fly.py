"""`omnirace study fly`: one trial of one participant with one interface, flown and recorded.

The simulator (or `--link` to a real autopilot or SITL) and flightlink are started on a private mesh, then the
interface: for `rc`, flightlink with `--control rc` (LOITER through RC override, as the paper's baseline flew)
and the RC service on the participant's joystick, or the virtual RC pilot; for `gesture`, the camera pipeline
(capture, handpose, gesture, arbiter), or the virtual gesture pilot in place of the camera. Every message of the
vehicle is recorded into `recording.mcap`; the trial ends when the race is complete and the drone has landed
and disarmed, or at the timeout. Then `trajectory.csv`, `metrics.json` (race metrics) and `trial.json`.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from common.autopilot import sim_args
from common.bus import BusConfig, find_free_port_base
from common.process import ServiceProcess, service_env
from common.track import load_track
from services.pilot.demo import REPO, Watcher, free_tcp_port, trajectory_for_report, watching
from services.pilot.race import summary, write_report
from tools.study.folder import Interface, Order, Study, StudyError
from tools.study.virtual_rc import Skill

VEHICLE = "study"


@dataclass(frozen=True)
class TrialRequest:
    participant: str
    interface: Interface
    trial: int
    practice: bool = False
    pilot: str = "human"  # human or virtual
    skill: Skill = Skill.INTERMEDIATE
    seed: int = 0
    link: str = ""  # a real autopilot instead of the simulator
    device: str = "joystick:0"  # the RC service's device for a human pilot
    timeout: float = 240.0
    position_estimate_s: float = 1.0


def check_order(study: Study, req: TrialRequest) -> None:
    """A scored trial of the second interface waits until the first interface's trials are all flown."""
    if req.practice or not 1 <= req.trial <= study.trials:
        if not req.practice:
            raise StudyError(f"--trial {req.trial}: the study has trials 1..{study.trials}")
        return
    p = study.participant(req.participant)
    first = p.order[0]
    if req.interface is first or study.order is Order.ANY:
        return
    missing = [n for n in range(1, study.trials + 1)
               if not (study.trial_dir(p.id, first, n) / "trial.json").exists()]
    if missing:
        raise StudyError(f"{p.id} flies {first.value} first (order {study.order.value}): "
                         f"{first.value} trial {missing[0]} is not flown yet")


def _children(req: TrialRequest, link: str, track_file: str, out: Path) -> list[tuple[str, list[str], str | None]]:
    """(name, args, module) of the processes after the simulator, in start order."""
    kids: list[tuple[str, list[str], str | None]] = []
    virtual = req.pilot == "virtual"
    if req.interface is Interface.RC:
        kids.append(("flightlink", ["--link", link, "--control", "rc"], None))
        if virtual:
            kids.append(("rc", ["--track", track_file, "--skill", req.skill.value, "--seed", str(req.seed)],
                         "tools.study.virtual_rc"))
        else:
            kids.append(("rc", ["--device", req.device], None))
    else:
        kids.append(("flightlink", ["--link", link], None))
        kids.append(("arbiter", [], None))
        if virtual:
            kids.append(("gesture", [], None))
            cruise = "1.8" if req.skill is Skill.BEGINNER else "2.4"
            kids.append(("pilot", ["--track", track_file, "--cruise", cruise], None))
        else:
            kids += [("capture", [], None), ("handpose", [], None), ("gesture", [], None)]
    kids.append(("recorder", ["record", "**", "--out", str(out / "recording.mcap")], "tools.cli"))
    return kids


def _last_error(log: Path) -> str:
    try:
        errors = [line for line in log.read_text(errors="replace").splitlines() if " ERROR " in line]
    except OSError:
        return ""
    return f": {errors[-1].split(': ', 1)[-1]}" if errors else ""


def fly(study: Study, req: TrialRequest, say=print) -> dict:
    """Fly one trial into its folder; returns trial.json's content. Refuses to overwrite a trial."""
    study.participant(req.participant)
    check_order(study, req)
    out = study.trial_dir(req.participant, req.interface, req.trial, req.practice)
    if out.exists():
        raise StudyError(f"{out} exists: a trial is never overwritten (fly a practice run or the next trial)")
    track = load_track(study.track)
    out.mkdir(parents=True)
    logs = out / "logs"
    logs.mkdir()
    port_base = find_free_port_base()
    # a vehicle name of its own: two trials flown at once (or a test beside one) never hear each other's drone
    cfg = BusConfig.of_this_user(vehicle=f"{VEHICLE}{secrets.token_hex(3)}", port_base=port_base)
    env = service_env(cfg)
    t0 = time.time()
    watcher = Watcher(track, t0)
    procs: list[tuple[str, ServiceProcess]] = []
    sim_csv: Path | None = None
    outcome = ""

    files = []

    def start(name: str, args: list[str], module: str | None) -> None:
        log = (logs / f"{name}.log").open("w")
        files.append(log)
        procs.append((name, ServiceProcess(name, args, env, module=module, cwd=str(REPO), log=log)))

    try:
        with watching(cfg, watcher):
            link = req.link
            if not link:
                link = f"tcp:127.0.0.1:{free_tcp_port()}"
                sim_csv = (out / "trajectory.csv").resolve()
                start("sim", ["--mavlink", link, "--position-estimate-s", str(req.position_estimate_s),
                              "--trajectory", str(sim_csv), *sim_args()], None)
            for name, args, module in _children(req, link, str(Path(track.source).resolve()), out):
                start(name, args, module)
            say(f"{req.participant} {req.interface.value} {'practice' if req.practice else 'trial'} {req.trial}: "
                f"started {', '.join(n for n, _ in procs)}")
            deadline = t0 + req.timeout
            while True:
                watcher.changed.wait(0.5)
                watcher.changed.clear()
                if watcher.finished():
                    outcome = "complete"
                    break
                dead = next(((n, p) for n, p in procs if p.proc.poll() is not None), None)
                if dead is not None:
                    outcome = f"{dead[0]} exited with code {dead[1].proc.returncode}{_last_error(logs / (dead[0] + '.log'))}"
                    break
                if time.time() > deadline:
                    outcome = (f"not complete within {req.timeout:g} s: {watcher.counter.next}/"
                               f"{len(track.gates)} gates")
                    break
    finally:
        for _name, p in reversed(procs):
            with contextlib.suppress(Exception):
                p.terminate()
        for f in files:
            f.close()
    if not watcher.airborne_seen:
        # nothing was flown (no joystick, no camera, a service that did not start): keep the logs aside and
        # leave the trial's number free for the real attempt
        aside = out.with_name(f"{out.name}.failed-{time.strftime('%Y%m%d-%H%M%S')}")
        out.rename(aside)
        raise StudyError(f"the trial never took off: {outcome}; logs kept in {aside}/")
    traj = trajectory_for_report(sim_csv, watcher, out)
    metrics = None
    if traj is not None and len(traj.t) >= 2:
        res = write_report(traj, track, out, {"outcome": outcome})
        metrics = res.to_dict()
        say(f"race: {summary(res)}")
    info = {"participant": req.participant, "group": study.participant(req.participant).group,
            "interface": req.interface.value, "trial": req.trial, "practice": req.practice, "pilot": req.pilot,
            "skill": req.skill.value if req.pilot == "virtual" else "", "seed": req.seed,
            "outcome": outcome, "scored": not req.practice and outcome == "complete" and bool(metrics),
            "wall_time_s": round(time.time() - t0, 1), "link": req.link or "sim"}
    (out / "trial.json").write_text(json.dumps(info, indent=2) + "\n")
    return info
