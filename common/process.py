"""Service processes started from Python: the demo, the benches and the tests supervise them the same way."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import zenoh

from common.autopilot import stored_signing_env
from common.bus import BusConfig, find_free_port_base, open_session


def stop_process(proc: subprocess.Popen, timeout: float = 5.0) -> int:
    """SIGTERM, then SIGKILL after `timeout`: a service closes within a second, a hung one is not waited for."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class ServiceProcess:
    """`python -m services.<name> ARGS` (or another module); its output lines are kept with their arrival time."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], module: str | None = None,
                 cwd: str | None = None):
        self.name = name
        self.started = time.time()
        self.proc = subprocess.Popen([sys.executable, "-m", module or f"services.{name}", *args], env=env, cwd=cwd,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     text=True)
        self.lines: list[str] = []
        self.times: list[float] = []  # wall time each line arrived
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.times.append(time.time())
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_line(self, text: str, timeout: float) -> float:
        """Wait for an output line containing `text`; returns the wall time it arrived."""
        deadline = time.monotonic() + timeout
        with self._cond:
            i = 0
            while True:
                for j in range(i, len(self.lines)):
                    if text in self.lines[j]:
                        return self.times[j]
                i = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"{self.name}: no line with {text!r} after {timeout:g} s:\n{self.output}")
                self._cond.wait(min(left, 0.2))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def terminate(self, timeout: float = 5.0) -> int:
        code = stop_process(self.proc, timeout)
        self._reader.join(2)
        return code

    def kill9(self) -> None:
        self.proc.kill()
        self.proc.wait()


def service_env(port_base: int, vehicle: str, log_level: str | None = None, **extra: str) -> dict[str, str]:
    """The environment of a service on a private embedded mesh (its own ports and vehicle id)."""
    env = dict(os.environ)
    env.update({"OMNIRACE_PORT_BASE": str(port_base), "OMNIRACE_VEHICLE": vehicle, "PYTHONUNBUFFERED": "1"})
    env.update(stored_signing_env())  # the mesh's sim and flightlink sign alike
    if log_level:
        env["OMNIRACE_LOG_LEVEL"] = log_level
    env.update(extra)
    return env


def wait_alive(cfg: BusConfig, name: str, timeout: float, proc: ServiceProcess | None = None) -> float:
    """Block until `name`'s liveliness token is seen (a liveliness subscriber); returns the wall time."""
    seen = threading.Event()
    key = cfg.keys.alive(name)
    with open_session(cfg, None) as s:

        def on(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT and str(sample.key_expr) == key:
                seen.set()

        sub = s.liveliness().declare_subscriber(key, on, history=True)
        deadline = time.monotonic() + timeout
        while not seen.wait(0.1):
            if proc is not None and proc.proc.poll() is not None:
                raise AssertionError(f"{name} exited with {proc.proc.returncode}:\n{proc.output}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{name} not alive after {timeout}s:\n{proc.output if proc else ''}")
        sub.undeclare()
    return time.time()


class LocalMesh:
    """One private embedded mesh (own loopback ports, own vehicle id): start services in it, open sessions on it."""

    def __init__(self, vehicle: str, log_level: str | None = None, cwd: str | None = None):
        self.port_base = find_free_port_base()
        self.vehicle = vehicle
        self.log_level = log_level
        self.cwd = cwd
        self.cfg = BusConfig.of_this_user(vehicle=vehicle, port_base=self.port_base)
        self.procs: list[ServiceProcess] = []

    def env(self, **extra: str) -> dict[str, str]:
        return service_env(self.port_base, self.vehicle, self.log_level, **extra)

    def start(self, name: str, *args: str, module: str | None = None, wait_alive: bool = True,
              timeout: float = 30.0, env: dict[str, str] | None = None) -> ServiceProcess:
        p = ServiceProcess(name, list(args), env or self.env(), module, cwd=self.cwd)
        self.procs.append(p)
        if wait_alive:
            self.wait_alive(name, timeout, p)
        return p

    @contextlib.contextmanager
    def session(self) -> Iterator[zenoh.Session]:
        with open_session(self.cfg, None) as s:
            yield s

    def wait_alive(self, name: str, timeout: float = 30.0, proc: ServiceProcess | None = None) -> None:
        wait_alive(self.cfg, name, timeout, proc)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.terminate()
