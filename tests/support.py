"""Helpers for tests that run real services as real processes on a private embedded Zenoh mesh."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import zenoh

from common.bus import BusConfig, find_free_port_base, open_session

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMNIRACE_SHARED", REPO.parent / "shared")).resolve()


def service_env(port_base: int, vehicle: str = "test", **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update({"OMNIRACE_PORT_BASE": str(port_base), "OMNIRACE_VEHICLE": vehicle, "PYTHONUNBUFFERED": "1"})
    env.update(extra)
    return env


class ServiceProcess:
    """A service started as `python -m services.<name>`; stderr is collected for assertions and failures."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], module: str | None = None):
        self.name = name
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module or f"services.{name}", *args],
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def terminate(self, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(2)
        return self.proc.returncode

    def kill9(self) -> None:
        self.proc.kill()
        self.proc.wait()


class Mesh:
    """One private embedded mesh: start services in it and open tool sessions on it."""

    def __init__(self, vehicle: str = "test"):
        self.port_base = find_free_port_base()
        self.vehicle = vehicle
        self.cfg = BusConfig(vehicle=vehicle, port_base=self.port_base)
        self.procs: list[ServiceProcess] = []

    def env(self, **extra: str) -> dict[str, str]:
        return service_env(self.port_base, self.vehicle, **extra)

    def start(self, name: str, *args: str, module: str | None = None, wait_alive: bool = True,
              timeout: float = 30.0, env: dict[str, str] | None = None) -> ServiceProcess:
        p = ServiceProcess(name, list(args), env or self.env(), module)
        self.procs.append(p)
        if wait_alive:
            self.wait_alive(name, timeout, p)
        return p

    @contextlib.contextmanager
    def session(self) -> Iterator[zenoh.Session]:
        with open_session(self.cfg, None) as s:
            yield s

    def wait_alive(self, name: str, timeout: float = 30.0, proc: ServiceProcess | None = None) -> None:
        """Block until the service's liveliness token is seen (a liveliness subscriber, not polling)."""
        seen = threading.Event()
        key = self.cfg.keys.alive(name)
        with self.session() as s:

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

    def close(self) -> None:
        for p in reversed(self.procs):
            p.terminate()
