"""`omnirace run`: the services as separate processes, their output prefixed by service; Ctrl-C stops them all.

Before it starts anything it checks what the services will need (the mesh's loopback ports, the simulator's
MAVLink port, the dashboard's port, the router with --connect) and says one line per problem; a service that
exits with an error stops the run, which then exits non-zero with that service's reason.
"""

from __future__ import annotations

import collections
import importlib.util
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from common import credentials
from common.autopilot import sim_args
from common.bus import (
    NODE_SLOTS,
    TOOL_CONNECT_TIMEOUT_S,
    BusConfig,
    ConnectError,
    find_free_port_base,
    open_tool_session,
)
from common.config import ConfigError, from_namespace, option, parser_for
from common.keys import PIPELINE, Service
from common.process import ServiceProcess, service_env
from tools.options import installed, needs, parse

TOOL = "run"
# the autopilot's stand-in first, then the pipeline from the link to the autopilot back to the camera, so that
# each service finds the one it feeds already listening; the operator's screen last
START_ORDER: tuple[Service, ...] = (Service.SIM, *reversed(PIPELINE), Service.DASHBOARD)
# what a service needs beyond the core install (modules; `tools.options.EXTRAS` names the extra of each)
NEEDS: dict[Service, tuple[str, ...]] = {Service.CAPTURE: ("cv2",), Service.HANDPOSE: ("cv2", "mediapipe"),
                                         Service.DASHBOARD: ("aiohttp",)}
STOP_TIMEOUT_S = 3.0
SIM_HOST = "127.0.0.1"  # the simulator serves this machine only
KEPT_LINES = 5  # of each service's output, for the reason when it fails
LOG_PREFIX = re.compile(r"^\d{4}-\d\d-\d\d [\d:,]+ [A-Z]+\s+[\w.]+: ")  # common.service's LOG_FORMAT


@dataclass(frozen=True)
class RunConfig:
    bus: BusConfig
    only: tuple[Service, ...] = option((), f"start only these of {', '.join(START_ORDER)} (none = all)",
                                       choices=[s.value for s in START_ORDER])
    link: str | None = option(None, "fly a real autopilot (e.g. tcp:127.0.0.1:5760 for a SITL, /dev/ttyACM0,921600): "
                                    "flightlink connects there and the simulated ArduCopter is not started")
    source: str | None = option(None, "capture source (realsense, webcam:N, video:FILE, images:DIR, synthetic)")
    loop: bool = option(False, "start a video, bag or image folder source again at its end (else capture stops)")
    sim_port: int = option(0, f"TCP port on {SIM_HOST} where the simulated ArduCopter serves MAVLink (flightlink "
                              "is pointed at exactly it); 0 = a free port, picked at start and printed")
    dashboard_port: int | None = option(None, "the dashboard's web port (none = the dashboard's own --port setting)")
    connect_timeout: float = option(TOOL_CONNECT_TIMEOUT_S, "with --connect: seconds to wait for the router "
                                                            "before starting anything")

    def validate(self) -> None:
        for s in self.only:
            if s not in START_ORDER:
                raise ConfigError(f"--only {s}: not one of {', '.join(START_ORDER)}")
        if not 0 <= self.sim_port <= 65535:
            raise ConfigError(f"--sim-port {self.sim_port} must be between 0 (a free one) and 65535")
        if self.dashboard_port is not None and not 0 <= self.dashboard_port <= 65535:
            raise ConfigError(f"--dashboard-port {self.dashboard_port} must be between 0 and 65535")
        if not self.connect_timeout > 0:
            raise ConfigError(f"--connect-timeout {self.connect_timeout} must be positive")

    @property
    def wanted(self) -> list[Service]:
        """In start order, or in --only's order; with --link and no --only, the simulated copter is not started."""
        chosen = list(dict.fromkeys(self.only)) if self.only else list(START_ORDER)
        if self.link and not self.only:
            chosen.remove(Service.SIM)
        return chosen


def port_free(host: str, port: int) -> bool:
    """Whether a TCP listener could bind `host:port` now (port 0 always can)."""
    if port == 0:
        return True
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as the listeners do: a port whose last connections linger in TIME_WAIT is free to listen on
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def dashboard_address(args: list[str], env: dict[str, str]) -> tuple[str, int]:
    """The host and port the dashboard will listen on, read as the dashboard itself reads its settings."""
    from services.dashboard.main import DashboardConfig

    cfg = from_namespace(DashboardConfig, parser_for(DashboardConfig, "omnirace dashboard", "").parse_args(args), env)
    return cfg.host, cfg.port


def preflight(cfg: RunConfig, wanted: list[Service], extra: dict[Service, list[str]], env: dict[str, str],
              sim_port: int) -> list[str]:
    """One line per reason the run cannot start as asked; empty when it can."""
    problems: list[str] = []
    bus = cfg.bus
    if bus.embedded:
        taken = {name: bus.port_base + NODE_SLOTS.index(name.value) for name in wanted}
        taken = {name: port for name, port in taken.items() if not port_free("127.0.0.1", port)}
        if taken:
            ports = ", ".join(f"{port} ({name})" for name, port in taken.items())
            problems.append(f"the mesh's ports {ports} are in use: another `omnirace run` on this machine, or a "
                            f"service started alone? (stop it, or --port-base moves this mesh)")
    if Service.SIM in wanted and not port_free(SIM_HOST, sim_port):
        problems.append(f"port {sim_port} (the simulator's MAVLink) is in use: another simulator or SITL? "
                        f"(--sim-port 0 picks a free one; --link tcp:{SIM_HOST}:{sim_port} flies what is there)")
    if Service.DASHBOARD in wanted:
        try:
            host, port = dashboard_address(extra[Service.DASHBOARD], env)
        except ConfigError as e:
            problems.append(f"dashboard: bad config: {e}")
        else:
            if not port_free(host, port):
                problems.append(f"port {port} on {host} (the dashboard's web page) is in use, or {host} is not "
                                f"this machine's: another dashboard? (--dashboard-port moves it; 0 = any free "
                                f"port)")
    if bus.connect:
        try:
            open_tool_session(bus, cfg.connect_timeout).close()
        except ConnectError as e:
            problems.append(str(e))
    return problems


class Launcher:
    """Children as separate processes, their output prefixed by service; stops them all cleanly."""

    def __init__(self, width: int):
        self.width = width
        self.procs: dict[str, ServiceProcess] = {}
        self._out_lock = threading.Lock()
        self.exited = threading.Event()
        self.tails: dict[str, collections.deque[str]] = {}
        self.failed: list[tuple[str, int]] = []  # (service, exit code) of those that ended in an error
        self.stopping = False

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            sys.stdout.write(f"{name:<{self.width}} | {line}\n")
            sys.stdout.flush()

    def start(self, name: str, args: list[str], env: dict[str, str]) -> None:
        tail: collections.deque[str] = collections.deque(maxlen=KEPT_LINES)
        self.tails[name] = tail

        def on_line(line: str) -> None:
            if line.strip():
                tail.append(line)
            self.say(name, line)

        def on_exit(code: int) -> None:
            self.say("run", f"{name} exited with code {code}")
            # a service stopped by this launcher ends with its signal's code, which is no failure of its own
            if code != 0 and not self.stopping:
                self.failed.append((name, code))
            self.exited.set()

        # its own process group: the terminal's Ctrl-C reaches the launcher, which stops the children in order
        self.procs[name] = ServiceProcess(name, args, env, on_line=on_line, on_exit=on_exit,
                                          keep_lines=False, own_group=True)

    def reason(self, name: str) -> str:
        """The service's last words: its last line of output, without the log line's time and level."""
        tail = self.tails.get(name)
        if not tail:
            return "no output"
        return LOG_PREFIX.sub("", tail[-1].strip())

    def alive(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is None]

    def stop(self, timeout: float = STOP_TIMEOUT_S) -> None:
        self.stopping = True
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
    wanted = cfg.wanted
    sim_port = cfg.sim_port or find_free_port_base(1)
    if cfg.link:
        extra[Service.FLIGHTLINK] += ["--link", cfg.link]
    elif Service.SIM in wanted:
        # flightlink flies exactly this run's simulator, never whatever else listens on the usual port
        extra[Service.SIM] += ["--mavlink", f"tcp:{SIM_HOST}:{sim_port}"]
        extra[Service.FLIGHTLINK] += ["--link", f"tcp:{SIM_HOST}:{sim_port}"]
    extra[Service.SIM] += sim_args()  # the simulated copter as `omnirace autopilot setup` leaves a real one
    if cfg.source:
        extra[Service.CAPTURE] += ["--source", cfg.source]
    if cfg.loop:
        extra[Service.CAPTURE] += ["--loop"]
    if cfg.dashboard_port is not None:
        extra[Service.DASHBOARD] += ["--port", str(cfg.dashboard_port)]
    try:
        # ... holding the key `omnirace autopilot signing` stored, when the simulated copter is started
        env = service_env(cfg.bus, signing=Service.SIM in wanted and not cfg.link)
    except credentials.CredentialsError as e:
        p.exit(1, f"omnirace run: signing key: {e}\n")
    launcher = Launcher(width=max(map(len, START_ORDER)))
    starting: list[Service] = []
    for name in wanted:
        if importlib.util.find_spec(f"services.{name}") is None:
            launcher.say("run", f"{name}: not part of this installation, skipped")
        elif missing := [m for m in NEEDS.get(name, ()) if not installed(m)]:
            launcher.say("run", f"{name}: {needs(missing[0])}; skipped")
        else:
            starting.append(name)
    if not starting:
        launcher.say("run", "nothing to start")
        return 1
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    bus = cfg.bus
    try:
        problems = preflight(cfg, starting, extra, env, sim_port)
    except KeyboardInterrupt:
        return 130
    if problems:
        for line in problems:
            sys.stderr.write(f"omnirace run: not started: {line}\n")
        return 1
    where = f"router {', '.join(bus.connect)}" if bus.connect else f"embedded peer mesh on 127.0.0.1:{bus.port_base}+"
    launcher.say("run", f"vehicle {bus.vehicle}, {where}; Ctrl-C stops everything")
    if Service.SIM in starting and not cfg.link:
        launcher.say("run", f"simulated ArduCopter on tcp:{SIM_HOST}:{sim_port} (a ground station may connect there "
                            "once flightlink is off it: one client at a time)")
    for name in starting:
        launcher.start(name, extra[name], env)
    while not stop.is_set():
        launcher.exited.wait(0.5)
        launcher.exited.clear()
        if launcher.failed:
            break
        if not launcher.alive():
            launcher.say("run", "every service has exited")
            break
    failed = list(launcher.failed)
    launcher.say("run", "stopping")
    launcher.stop()
    if failed:
        for name, code in failed:
            sys.stderr.write(f"omnirace run: {name} failed (exit {code}): {launcher.reason(name)}\n")
        return 1
    return 0
