"""The whole system on one private loopback mesh, each service its own process, for the bench and fault tests.

`BenchMesh` starts `python -m services.<name>` processes on their own port range (the tests' `mesh` fixture has
the same interface and can be used instead). `Rig` lays out the flight: sim <- MAVLink tap <- flightlink <-
arbiter <- gesture [<- handpose <- capture], a tool session with the scripted `Operator` hand and a `Watch`.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

import zenoh

from common.autopilot import sim_args
from common.bus import MESH_SIZE, Bus, BusConfig
from common.keys import Service
from common.messages import ServiceStatus, decode
from common.process import LocalMesh, wait_alive
from tools.bench.flying import MavlinkTap, Operator, Watch, free_port, practised_synth

REPO = Path(__file__).resolve().parents[2]





class MeshLike(Protocol):
    cfg: BusConfig

    def start(self, name: str, *args: str, module: str | None = None, wait_alive: bool = True,
              timeout: float = 30.0, env: dict[str, str] | None = None) -> Any: ...

    def wait_alive(self, name: str, timeout: float = 30.0, proc: Any = None) -> None: ...

    def session(self) -> contextlib.AbstractContextManager[zenoh.Session]: ...


class BenchMesh(LocalMesh):
    """A private embedded mesh for the benchmarks; services log warnings only, so the figures stay readable."""

    def __init__(self, vehicle: str = "bench"):
        super().__init__(vehicle, log_level=os.environ.get("OMNIRACE_LOG_LEVEL", "WARNING"), cwd=str(REPO))


def query_status(session: zenoh.Session, cfg: BusConfig, service: str, timeout: float = 2.0) -> ServiceStatus | None:
    for reply in session.get(cfg.keys.status(service), timeout=timeout):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), ServiceStatus)
    return None


class Rig:
    """The flight rig on one mesh. Use `with rig.flying() as (operator, watch):`."""

    def __init__(self, mesh: MeshLike, *, arbiter_args: tuple[str, ...] = (), flightlink_args: tuple[str, ...] = (),
                 gesture_args: tuple[str, ...] = (), sim_params: dict[str, float] | None = None,
                 sim_extra: tuple[str, ...] = ()):
        self.mesh = mesh
        self.sim_port = free_port(avoid=range(mesh.cfg.port_base, mesh.cfg.port_base + MESH_SIZE))
        self.tap: MavlinkTap | None = None
        self.arbiter_args = arbiter_args
        self.flightlink_args = flightlink_args
        self.gesture_args = gesture_args
        # the simulated copter configured as `omnirace autopilot setup` leaves a real one (or with `sim_params`)
        self.sim_args = (*sim_args(sim_params), *sim_extra)
        self.procs: dict[str, Any] = {}
        self.session: zenoh.Session | None = None
        self.bus: Bus | None = None

    def start(self, name: str, *args: str, wait: bool = True) -> Any:
        p = self.mesh.start(name, *args, wait_alive=wait)
        self.procs[name] = p
        return p

    def start_core(self) -> None:
        """sim, flightlink (through the tap), gesture and arbiter; returns once all are alive."""
        sim = self.start(Service.SIM, "--mavlink", f"tcp:127.0.0.1:{self.sim_port}", "--position-estimate-s", "0",
                         *self.sim_args, wait=False)
        others = [self.start(Service.GESTURE, *self.gesture_args, wait=False),
                  self.start(Service.ARBITER, *self.arbiter_args, wait=False)]
        self.mesh.wait_alive(Service.SIM, 30, sim)
        self.tap = MavlinkTap(self.sim_port)
        fl = self.start(Service.FLIGHTLINK, "--link", self.tap.link, *self.flightlink_args, wait=False)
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
