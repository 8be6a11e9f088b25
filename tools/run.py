"""`omnirace run`: the services as separate processes, their output prefixed by service; Ctrl-C stops them all."""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from common import credentials
from common.autopilot import sim_args
from common.bus import BusConfig
from common.config import ConfigError, option
from common.keys import PIPELINE, Service
from common.process import ServiceProcess, service_env
from tools.options import parse

TOOL = "run"
# the autopilot's stand-in first, then the pipeline from the link to the autopilot back to the camera, so that
# each service finds the one it feeds already listening; the operator's screen last
START_ORDER: tuple[Service, ...] = (Service.SIM, *reversed(PIPELINE), Service.DASHBOARD)
# what a service needs beyond the core install, and the extra that brings it
NEEDS: dict[Service, tuple[str, str]] = {Service.DASHBOARD: ("aiohttp", "dashboard")}
STOP_TIMEOUT_S = 3.0


@dataclass(frozen=True)
class RunConfig:
    bus: BusConfig
    only: tuple[Service, ...] = option((), f"start only these of {', '.join(START_ORDER)} (none = all)",
                                       choices=[s.value for s in START_ORDER])
    link: str | None = option(None, "fly a real autopilot (e.g. tcp:127.0.0.1:5760 for a SITL, /dev/ttyACM0,921600): "
                                    "flightlink connects there and the simulated ArduCopter is not started")
    source: str | None = option(None, "capture source (realsense, webcam:N, video:FILE, images:DIR, synthetic)")

    def validate(self) -> None:
        for s in self.only:
            if s not in START_ORDER:
                raise ConfigError(f"--only {s}: not one of {', '.join(START_ORDER)}")

    @property
    def wanted(self) -> list[Service]:
        """In start order, or in --only's order; with --link and no --only, the simulated copter is not started."""
        chosen = list(dict.fromkeys(self.only)) if self.only else list(START_ORDER)
        if self.link and not self.only:
            chosen.remove(Service.SIM)
        return chosen


class Launcher:
    """Children as separate processes, their output prefixed by service; stops them all cleanly."""

    def __init__(self, width: int):
        self.width = width
        self.procs: dict[str, ServiceProcess] = {}
        self._out_lock = threading.Lock()
        self.exited = threading.Event()

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            sys.stdout.write(f"{name:<{self.width}} | {line}\n")
            sys.stdout.flush()

    def start(self, name: str, args: list[str], env: dict[str, str]) -> None:
        def on_exit(code: int) -> None:
            self.say("run", f"{name} exited with code {code}")
            self.exited.set()

        # its own process group: the terminal's Ctrl-C reaches the launcher, which stops the children in order
        self.procs[name] = ServiceProcess(name, args, env, on_line=lambda line: self.say(name, line), on_exit=on_exit,
                                          keep_lines=False, own_group=True)

    def alive(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is None]

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> None:
        # reverse start order: perception first, the link to the autopilot last
        for name in reversed(list(self.procs)):
            if self.procs[name].poll() is None:
                self.procs[name].proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for name, p in self.procs.items():
            try:
                p.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say("run", f"{name} did not stop in {timeout:.0f}s: killed")
                p.kill9()
        for p in self.procs.values():
            p.terminate()  # gone by now: this waits for the last of its output


def main(argv: list[str] | None = None) -> int:
    p, cfg = parse(RunConfig, TOOL, argv, "Start the services as separate processes on the embedded default (peer "
                   "mode on loopback, no router), or as clients of a router with --connect. Ctrl-C stops them all.")
    extra: dict[Service, list[str]] = {name: [] for name in START_ORDER}
    if cfg.link:
        extra[Service.FLIGHTLINK] += ["--link", cfg.link]
    extra[Service.SIM] += sim_args()  # the simulated copter as `omnirace autopilot setup` leaves a real one
    wanted = cfg.wanted
    try:
        # ... holding the key `omnirace autopilot signing` stored, when the simulated copter is started
        env = service_env(cfg.bus, signing=Service.SIM in wanted and not cfg.link)
    except credentials.CredentialsError as e:
        p.exit(1, f"omnirace run: signing key: {e}\n")
    if cfg.source:
        extra[Service.CAPTURE] += ["--source", cfg.source]
    launcher = Launcher(width=max(map(len, START_ORDER)))
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    bus = cfg.bus
    where = f"router {', '.join(bus.connect)}" if bus.connect else f"embedded peer mesh on 127.0.0.1:{bus.port_base}+"
    launcher.say("run", f"vehicle {bus.vehicle}, {where}; Ctrl-C stops everything")
    for name in wanted:
        if importlib.util.find_spec(f"services.{name}") is None:
            launcher.say("run", f"{name}: not part of this installation, skipped")
            continue
        if name in NEEDS and importlib.util.find_spec(NEEDS[name][0]) is None:
            launcher.say("run", f"{name}: needs {NEEDS[name][0]} (pip install 'omnirace[{NEEDS[name][1]}]'), skipped")
            continue
        launcher.start(name, extra[name], env)
    if not launcher.procs:
        launcher.say("run", "nothing to start")
        return 1
    while not stop.is_set():
        launcher.exited.wait(0.5)
        launcher.exited.clear()
        if not launcher.alive():
            launcher.say("run", "every service has exited")
            break
    launcher.say("run", "stopping")
    launcher.stop()
    return 0
