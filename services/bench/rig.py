"""The whole system on one private loopback mesh, each service its own process, for the bench and fault tests.

`LocalMesh` starts `python -m services.<name>` processes on their own port range (the tests' `mesh` fixture has
the same interface and can be used instead). `Rig` lays out the flight: sim <- MAVLink tap <- flightlink <-
arbiter <- gesture [<- handpose <- capture], a tool session with the scripted `Operator` hand and a `Watch`.
"""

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
from typing import Any, Protocol

import zenoh

from common.bus import Bus, BusConfig, find_free_port_base, open_session
from common.messages import ServiceStatus, decode
from services.bench.flying import MavlinkTap, Operator, Watch, free_port, practised_synth

REPO = Path(__file__).resolve().parents[2]


class Proc:
    """One service process; its output is kept for failure reports."""

    def __init__(self, name: str, args: list[str], env: dict[str, str], module: str | None = None):
        self.name = name
        self.started = time.time()
        self.proc = subprocess.Popen([sys.executable, "-m", module or f"services.{name}", *args], env=env, cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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


class MeshLike(Protocol):
    cfg: BusConfig

    def start(self, name: str, *args: str, module: str | None = None, wait_alive: bool = True,
              timeout: float = 30.0, env: dict[str, str] | None = None) -> Any: ...

    def wait_alive(self, name: str, timeout: float = 30.0, proc: Any = None) -> None: ...

    def session(self) -> contextlib.AbstractContextManager[zenoh.Session]: ...


class LocalMesh:
    """A private embedded mesh for the benchmarks (the same interface as the tests' `Mesh`)."""

    def __init__(self, vehicle: str = "bench"):
        self.port_base = find_free_port_base()
        self.vehicle = vehicle
        self.cfg = BusConfig(vehicle=vehicle, port_base=self.port_base)
        self.procs: list[Proc] = []

    def env(self, **extra: str) -> dict[str, str]:
        env = dict(os.environ)
        env.update({"OMNIRACE_PORT_BASE": str(self.port_base), "OMNIRACE_VEHICLE": self.vehicle,
                    "PYTHONUNBUFFERED": "1", "OMNIRACE_LOG_LEVEL": env.get("OMNIRACE_LOG_LEVEL", "WARNING")})
        env.update(extra)
        return env

    def start(self, name: str, *args: str, module: str | None = None, wait_alive: bool = True,
              timeout: float = 30.0, env: dict[str, str] | None = None) -> Proc:
        p = Proc(name, list(args), env or self.env(), module)
        self.procs.append(p)
        if wait_alive:
            self.wait_alive(name, timeout, p)
        return p

    @contextlib.contextmanager
    def session(self) -> Iterator[zenoh.Session]:
        with open_session(self.cfg, None) as s:
            yield s

    def wait_alive(self, name: str, timeout: float = 30.0, proc: Proc | None = None) -> None:
        wait_alive(self.cfg, name, timeout, proc)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.terminate()


def wait_alive(cfg: BusConfig, name: str, timeout: float, proc: Any = None) -> float:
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


def query_status(session: zenoh.Session, cfg: BusConfig, service: str, timeout: float = 2.0) -> ServiceStatus | None:
    for reply in session.get(cfg.keys.status(service), timeout=timeout):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), ServiceStatus)
    return None


class Rig:
    """The flight rig on one mesh. Use `with rig.flying() as (operator, watch):`."""

    def __init__(self, mesh: MeshLike, *, arbiter_args: tuple[str, ...] = (), flightlink_args: tuple[str, ...] = (),
                 gesture_args: tuple[str, ...] = ()):
        self.mesh = mesh
        self.sim_port = free_port()
        self.tap: MavlinkTap | None = None
        self.arbiter_args = arbiter_args
        self.flightlink_args = flightlink_args
        self.gesture_args = gesture_args
        self.procs: dict[str, Any] = {}
        self.session: zenoh.Session | None = None
        self.bus: Bus | None = None

    def start(self, name: str, *args: str, wait: bool = True) -> Any:
        p = self.mesh.start(name, *args, wait_alive=wait)
        self.procs[name] = p
        return p

    def start_core(self) -> None:
        """sim, flightlink (through the tap), gesture and arbiter; returns once all are alive."""
        sim = self.start("sim", "--mavlink", f"tcp:127.0.0.1:{self.sim_port}", "--position-estimate-s", "0",
                         wait=False)
        others = [self.start("gesture", *self.gesture_args, wait=False),
                  self.start("arbiter", *self.arbiter_args, wait=False)]
        self.mesh.wait_alive("sim", 30, sim)
        self.tap = MavlinkTap(self.sim_port)
        fl = self.start("flightlink", "--link", self.tap.link, *self.flightlink_args, wait=False)
        for p in [*others, fl]:
            self.mesh.wait_alive(p.name, 30, p)

    def restart(self, name: str, *args: str) -> float:
        """Start `name` again with the arguments it had (or `args`); returns the wall time it was alive."""
        old = self.procs[name]
        argv = list(args) if args else list(old.proc.args[3:])
        p = self.mesh.start(name, *argv, wait_alive=False)
        self.procs[name] = p
        return wait_alive(self.mesh.cfg, name, 30, p)

    @contextlib.contextmanager
    def flying(self) -> Iterator[tuple[Operator, Watch]]:
        """The tool session: operator hand and watch. Prints the services' logs when the block fails."""
        synth = practised_synth()
        try:
            with self.mesh.session() as session:
                self.session = session
                self.bus = Bus(session, self.mesh.cfg)
                watch = Watch(self.bus)
                op = Operator(self.bus, synth)
                try:
                    yield op, watch
                finally:
                    op.close()
                    self.session = None
        except Exception:
            self.dump()
            raise
        finally:
            if self.tap is not None:
                self.tap.close()

    def status(self, service: str) -> ServiceStatus | None:
        assert self.session is not None
        return query_status(self.session, self.mesh.cfg, service)

    def dump(self, tail: int = 3000) -> None:
        for p in self.procs.values():
            sys.stderr.write(f"--- {p.name} (exit {p.proc.poll()}) ---\n{p.output[-tail:]}\n")
