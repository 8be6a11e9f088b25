"""`omnirace demo`: fly the race on the embedded pipeline and write a report.

Starts sim, flightlink, arbiter, gesture and pilot as separate processes (`python -m services.<name>`) on a
private embedded mesh (its own loopback ports, so it never meets a running `omnirace run`), watches Telemetry
and Command while the virtual pilot flies, then stops everything and writes `report/`: metrics.json,
report.md, trajectory_top.png, trajectory_3d.png, the trajectory CSV, every process's log and the flight for
Foxglove (flight.mcap, `omnirace export` of the recorded bus).
`--link tcp:HOST:PORT` flies a real ArduPilot SITL instead of the simulator.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from common.autopilot import sim_args
from common.bus import Bus, BusConfig, find_free_port_base, open_session
from common.keys import Stream
from common.messages import Command, LinkState, Telemetry
from common.process import STOP_TIMEOUT_S, ServiceProcess, service_env
from common.track import Track, TrackError, builtin_tracks, load_track
from services.pilot.evaluate import GateCounter, Trajectory, TrajectoryError, from_samples, load_csv
from services.pilot.race import summary, write_report

REPO = Path(__file__).resolve().parents[2]
VEHICLE = "demo"


def say(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def free_tcp_port() -> int:
    return find_free_port_base(1)


@dataclass
class Child:
    name: str
    process: ServiceProcess
    log_path: Path
    log: IO[str]

    @property
    def proc(self) -> subprocess.Popen:
        return self.process.proc

    def tail(self, n: int = 15) -> str:
        self.log.flush()
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + line for line in lines[-n:])

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> int | None:
        code = self.process.terminate(timeout)
        self.log.close()
        return code


class Pipeline:
    """The child processes, started in order and stopped in reverse."""

    def __init__(self, port_base: int, logs: Path):
        self.port_base = port_base
        self.logs = logs
        self.children: list[Child] = []
        # the demo's own embedded mesh, whatever the shell's environment points the services at
        self.env = service_env(BusConfig.of_this_user(vehicle=VEHICLE, port_base=port_base))

    def start(self, name: str, *args: str, module: str | None = None) -> Child:
        path = self.logs / f"{name}.log"
        log = path.open("w")
        child = Child(name, ServiceProcess(name, list(args), self.env, module, cwd=str(REPO), log=log), path, log)
        self.children.append(child)
        return child

    def dead(self) -> Child | None:
        return next((c for c in self.children if c.proc.poll() is not None), None)

    def stop(self) -> dict[str, int | None]:
        return {c.name: c.stop() for c in reversed(self.children)}


@dataclass
class Watcher:
    """What the demo sees on the bus: telemetry positions, gates passed, the arbiter's state."""

    track: Track
    t0: float
    counter: GateCounter = field(init=False)
    samples: list[tuple[float, list[float]]] = field(default_factory=list)
    tele: Telemetry | None = None
    state: str = ""
    note: str = ""
    airborne_seen: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)
    changed: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self.counter = GateCounter(self.track)

    def line(self, text: str) -> None:
        say(f"[{time.time() - self.t0:6.1f} s] {text}")

    def on_telemetry(self, tele: Telemetry) -> None:
        with self.lock:
            first = self.tele is None or self.tele.link is not tele.link
            self.tele = tele
            if tele.airborne:
                self.airborne_seen = True
            if not tele.has_position:
                if first:
                    self.line(f"autopilot link {tele.link.value}")
                return
            # by the autopilot's own clock: flightlink also publishes Telemetry on every outcome, and publication
            # times a millisecond apart would turn the same position's jitter into speeds
            t = tele.position_time if tele.position_time >= 0 else tele.header.capture_time
            if self.samples and t <= self.samples[-1][0]:
                x = None  # this position again
            else:
                self.samples.append((t, list(tele.position_ned)))
                x = self.counter.add(t, tele.position_ned)
        if first:
            self.line(f"autopilot link {tele.link.value}, mode {tele.mode}")
        if x is not None:
            self.line(f"gate {x.gate + 1}/{len(self.track.gates)} passed "
                      f"({x.lateral:+.2f} m right, {x.vertical:+.2f} m low of centre)")
        self.changed.set()

    def on_command(self, cmd: Command) -> None:
        with self.lock:
            before = self.state
            self.state, self.note = cmd.state, cmd.note
        if cmd.state != before:
            self.line(f"arbiter {before or '-'} -> {cmd.state}: {cmd.note}")
            self.changed.set()

    def finished(self) -> bool:
        with self.lock:
            t = self.tele
            return (self.counter.complete and self.airborne_seen and t is not None and t.link is LinkState.CONNECTED
                    and not t.airborne and not t.armed)


@contextlib.contextmanager
def watching(cfg: BusConfig, watcher: Watcher) -> Iterator[None]:
    with open_session(cfg, None) as session:
        bus = Bus(session, cfg)
        bus.subscribe(Stream.TELEMETRY, watcher.on_telemetry)
        bus.subscribe(Stream.COMMAND, watcher.on_command)
        yield


def trajectory_for_report(sim_csv: Path | None, watcher: Watcher, out: Path) -> Trajectory | None:
    """The simulator's log when there is one, else the positions seen in Telemetry (also written as CSV)."""
    if sim_csv is not None:
        try:
            return load_csv(sim_csv)
        except TrajectoryError as e:
            say(f"simulator trajectory unusable ({e}); using telemetry")
    with watcher.lock:
        samples = list(watcher.samples)
    if not samples:
        return None
    path = out / "telemetry_trajectory.csv"
    arr = np.array([[t, *p] for t, p in samples])
    np.savetxt(path, arr, delimiter=",", header="time,north,east,down", comments="", fmt="%.3f")
    return from_samples(samples, str(path))


def foxglove_file(recording: Path, out: Path, track: Track) -> None:
    """The flight recorded, as `omnirace export` makes it for Foxglove (its channels beside the recorded ones, which
    `omnirace replay` reads): an extra of the report, so a failure here is said and the recording kept."""
    if not recording.is_file():
        return
    done = subprocess.run([sys.executable, "-m", "tools.cli", "export", str(recording), "--foxglove", str(out),
                           "--track", str(Path(track.source).resolve()), "--overwrite"], cwd=REPO,
                          capture_output=True, text=True)
    if done.returncode == 0:
        recording.unlink()
        say(f"flight for Foxglove: {out} (open it with deploy/foxglove/layout.json)")
    else:
        reason = (done.stderr.strip().splitlines() or [f"exit code {done.returncode}"])[-1]
        say(f"no Foxglove file ({reason}); the recording is {recording}")


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="omnirace demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--track", default="paper",
                   help=f"a shipped track ({', '.join(builtin_tracks())}) or a track TOML file [paper]")
    p.add_argument("--link", default="",
                   help="fly a real ArduPilot SITL or autopilot at this MAVLink connection (e.g. tcp:127.0.0.1:5760) "
                        "instead of starting the simulator")
    p.add_argument("--out", type=Path, default=Path("report"), help="report folder [report]")
    p.add_argument("--dashboard", action="store_true",
                   help="also start the operator's live web page (omnirace dashboard) and print its address")
    p.add_argument("--dashboard-port", type=int, default=8090, help="the page's port on 127.0.0.1 [8090]")
    p.add_argument("--timeout", type=float, default=170.0, help="give up after this many seconds [%(default)s]")
    p.add_argument("--speed", type=int, default=3, choices=range(1, 6), help="speed coefficient to race at [3]")
    p.add_argument("--cruise", type=float, default=2.5, help="the pilot's speed along the track, m/s [2.5]")
    p.add_argument("--gesture-model", type=Path, default=None,
                   help="gesture classifier weights for the gesture service (and the pilot's practice)")
    p.add_argument("--position-estimate-s", type=float, default=1.0,
                   help="simulator: seconds until the EKF has a position (a real SITL takes ~40) [1]")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    ns = parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        importlib.import_module("matplotlib")
    except ModuleNotFoundError:
        # said before the race, not after it, when the report's plots are drawn
        sys.stderr.write("omnirace demo: needs matplotlib for the report: pip install 'omnirace[report]' (from the "
                         "repository: pip install -e '.[report]')\n")
        return 2
    try:
        track = load_track(ns.track)
    except TrackError as e:
        sys.stderr.write(f"omnirace demo: {e}\n")
        return 2
    if ns.gesture_model is not None and not ns.gesture_model.is_file():
        sys.stderr.write(f"omnirace demo: --gesture-model {ns.gesture_model}: no such file\n")
        return 2
    out: Path = ns.out
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    port_base = find_free_port_base()
    cfg = BusConfig.of_this_user(vehicle=VEHICLE, port_base=port_base)
    pipe = Pipeline(port_base, logs)
    t0 = time.time()
    say(f"OmniRace demo: track {track.name} ({len(track.gates)} gates), private mesh on ports {port_base}+, "
        f"logs in {logs}/")
    sim_csv: Path | None = None
    model = ["--gesture-model", str(ns.gesture_model.resolve())] if ns.gesture_model is not None else []
    watcher = Watcher(track, t0)
    interrupted = False
    outcome = ""
    recording = (out / "flight.raw.mcap").resolve()
    try:
        with watching(cfg, watcher):
            # the whole flight, for flight.mcap (Foxglove); the recorder is stopped last, after everything else
            pipe.start("recorder", "record", "**", "--out", str(recording), module="tools.cli")
            if ns.link:
                link = ns.link
                say(f"flying the autopilot at {link}")
            else:
                link = f"tcp:127.0.0.1:{free_tcp_port()}"
                sim_csv = (out / "trajectory.csv").resolve()
                pipe.start("sim", "--mavlink", link, "--position-estimate-s", str(ns.position_estimate_s),
                           "--trajectory", str(sim_csv), *sim_args())
            pipe.start("flightlink", "--link", link)
            pipe.start("arbiter")
            pipe.start("gesture", *model)
            pipe.start("pilot", "--track", str(Path(track.source).resolve()), "--speed", str(ns.speed), "--cruise",
                       str(ns.cruise), *model)
            if ns.dashboard:
                pipe.start("dashboard", "--port", str(ns.dashboard_port), "--track",
                           str(Path(track.source).resolve()))
                say(f"dashboard: http://127.0.0.1:{ns.dashboard_port}/")
            say(f"started {', '.join(c.name for c in pipe.children)}; the virtual pilot arms, takes off and races")
            deadline = t0 + ns.timeout
            while True:
                watcher.changed.wait(0.5)
                watcher.changed.clear()
                if watcher.finished():
                    outcome = "complete"
                    watcher.line("landed and disarmed: race complete")
                    break
                dead = pipe.dead()
                if dead is not None:
                    outcome = f"{dead.name} exited with code {dead.proc.returncode}:\n{dead.tail()}"
                    break
                if time.time() > deadline:
                    with watcher.lock:
                        outcome = (f"the race did not complete within {ns.timeout:g} s: "
                                   f"{watcher.counter.next}/{len(track.gates)} gates passed, arbiter "
                                   f"{watcher.state or 'silent'} ({watcher.note}); see {logs}/")
                    break
    except KeyboardInterrupt:
        interrupted = True
        outcome = "interrupted"
    finally:
        codes = pipe.stop()
    say(f"stopped all processes ({', '.join(f'{k} {v}' for k, v in codes.items())})")
    traj = trajectory_for_report(sim_csv, watcher, out)
    res = None
    if traj is not None and len(traj.t) >= 2:
        extra = {"pipeline": "sim" if sim_csv else f"autopilot at {ns.link}", "speed coefficient": ns.speed,
                 "wall time": f"{time.time() - t0:.1f} s", "outcome": outcome}
        res = write_report(traj, track, out, extra)
        say(f"race: {summary(res)}")
        if res.passes:
            say("splits: " + ", ".join(f"{p['gate']}: {p['split_s']:.1f} s" for p in res.passes
                                       if p["split_s"] is not None))
        say(f"report written to {out}/ (metrics.json, report.md, trajectory_top.png, trajectory_3d.png)")
    foxglove_file(recording, out / "flight.mcap", track)
    if outcome != "complete":
        sys.stderr.write(f"omnirace demo: {outcome}\n")
        return 130 if interrupted else 1
    return 0 if res is not None and res.complete else 1


if __name__ == "__main__":
    sys.exit(main())
