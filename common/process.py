"""Service processes started from Python: the one place that runs `python -m services.<name>` and builds a
service's environment. The launcher (`omnirace run`), the demo, the benches and the tests all start and stop
services through it.

A child's configuration goes to it as the `OMNIRACE_*` variables of its `BusConfig` (`config.to_environ`), so it
reads exactly the configuration its parent built; the environment, not argv, also because other users can read a
command line.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import IO

import zenoh

from common.autopilot import stored_signing_env
from common.bus import BusConfig, find_free_port_base, open_session
from common.config import env_name, to_environ
from common.keys import Service

STOP_TIMEOUT_S = 5.0  # a service closes within a second; a hung one is not waited for longer
# the settings a parent never hands down: an endpoint to listen on can be bound by one process only
NOT_INHERITED = frozenset({env_name("listen")})


class ServiceStartError(RuntimeError):
    """A service that exited, or did not say or show what was awaited in time; the message carries its output."""


def service_command(name: str, args: list[str] | tuple[str, ...] = (), module: str | None = None) -> list[str]:
    """The command line of service `name` (a `Service`), or of another module run the same way."""
    return [sys.executable, "-m", module if module is not None else f"services.{Service(name)}", *args]


def stop_process(proc: subprocess.Popen, timeout: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM, then SIGKILL after `timeout`."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class ServiceProcess:
    """`python -m services.<name> ARGS` (or another module: `module`).

    Its output goes to `log` when given (a file, or subprocess.DEVNULL), else it is read line by line: each line kept with its arrival
    time (unless `keep_lines` is false: a long-running launcher must not grow), and given to `on_line`;
    `on_exit(code)` is called once the output has ended and the process is gone. `own_group`: the child leads a
    process group of its own, so a Ctrl-C in the parent's terminal reaches the parent only, which then stops it.
    """

    def __init__(self, name: str, args: list[str], env: Mapping[str, str], module: str | None = None,
                 cwd: str | None = None, *, log: IO[str] | int | None = None, on_line: Callable[[str], None] | None = None,
                 on_exit: Callable[[int], None] | None = None, keep_lines: bool = True, own_group: bool = False):
        self.name = name
        self.started = time.time()
        self.lines: list[str] = []
        self.times: list[float] = []  # wall time each line arrived
        self._keep = keep_lines
        self._on_line = on_line
        self._on_exit = on_exit
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(service_command(name, args, module), env=dict(env), cwd=cwd,
                                     stdout=log if log is not None else subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True, bufsize=1, start_new_session=own_group)
        self._reader: threading.Thread | None = None
        if log is None:
            self._reader = threading.Thread(target=self._read, name=f"output of {name}", daemon=True)
            self._reader.start()

    def _read(self) -> None:
        stdout = self.proc.stdout
        if stdout is None:
            return
        for raw in stdout:
            line = raw.rstrip("\n")
            if self._on_line is not None:
                self._on_line(line)
            if self._keep:
                with self._cond:
                    self.times.append(time.time())
                    self.lines.append(line)
                    self._cond.notify_all()
        code = self.proc.wait()
        if self._on_exit is not None:
            self._on_exit(code)

    def wait_line(self, text: str, timeout: float) -> float:
        """Wait for an output line containing `text`; returns the wall time it arrived. ServiceStartError when
        the process exits first or the time runs out."""
        deadline = time.monotonic() + timeout
        with self._cond:
            i = 0
            while True:
                for j in range(i, len(self.lines)):
                    if text in self.lines[j]:
                        return self.times[j]
                i = len(self.lines)
                left = deadline - time.monotonic()
                if left > 0 and self.proc.poll() is not None and self._reader is not None and self._reader.is_alive():
                    self._cond.wait(min(left, 0.05))  # gone, but its last lines may still be in the pipe
                    continue
                if left <= 0 or self.proc.poll() is not None:
                    raise ServiceStartError(f"{self.name}: no line with {text!r} after {timeout:g} s:\n{self.output}")
                self._cond.wait(min(left, 0.2))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def poll(self) -> int | None:
        return self.proc.poll()

    def terminate(self, timeout: float = STOP_TIMEOUT_S) -> int:
        code = stop_process(self.proc, timeout)
        if self._reader is not None:
            self._reader.join(2)
        return code

    def kill9(self) -> None:
        self.proc.kill()
        self.proc.wait()


def service_env(bus: BusConfig, log_level: str | None = None, base: Mapping[str, str] | None = None,
                signing: bool = True, **extra: str) -> dict[str, str]:
    """The environment of a service on `bus`: `base` (default: this process's environment) with `bus`'s
    settings, unbuffered output, `log_level` if given, then `extra` (OMNIRACE_* names) over all of it.
    `signing`: also the stored autopilot signing key, so that a launcher's sim signs as its flightlink does
    (raises credentials.CredentialsError like `stored_signing_env`)."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in NOT_INHERITED}
    env.update({k: v for k, v in to_environ(bus).items() if k not in NOT_INHERITED})
    env["PYTHONUNBUFFERED"] = "1"
    if signing:
        env.update(stored_signing_env())
    if log_level:
        env[env_name("log_level")] = log_level
    env.update(extra)
    return env


def wait_alive(cfg: BusConfig, name: str, timeout: float, proc: ServiceProcess | None = None) -> float:
    """Block until `name`'s liveliness token is seen (a liveliness subscriber); returns the wall time.
    ServiceStartError when `proc` exits first or the time runs out."""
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
                raise ServiceStartError(f"{name} exited with {proc.proc.returncode}:\n{proc.output}")
            if time.monotonic() > deadline:
                raise ServiceStartError(f"{name} not alive after {timeout}s:\n{proc.output if proc else ''}")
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
        return service_env(self.cfg, self.log_level, **extra)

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
