"""`omnirace bench flightlink`: how fast a Command becomes MAVLink, and how steady the set-point stream is.

Starts its own simulated ArduCopter and flightlink (separate processes, a private mesh and port), arms, takes
off, then publishes set-point Commands at the arbiter's rate for a while and reports:
- Command published -> MAVLink message written (flightlink's own measurement: from the Command header's send
  stamp to the return of the write, wall clock on one machine): median / p99 / max;
- the set-point stream flightlink writes and the simulated autopilot receives: rate and interval jitter.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

from common.autopilot import sim_args
from common.bus import Bus, BusConfig, find_free_port_base, open_session, wait_for_peers
from common.config import ConfigError, option
from common.keys import Service
from common.messages import (
    Action,
    CommandSource,
    LinkState,
    Setpoint,
)
from common.process import ServiceProcess, service_env
from services.flightlink.console import Console, out
from tools.options import parse
from tools.status import query_status


@contextlib.contextmanager
def _processes(args: FlightlinkBenchConfig, env: dict[str, str], mavlink_port: int) -> Iterator[list[ServiceProcess]]:
    link = f"tcp:127.0.0.1:{mavlink_port}"
    procs = [
        ServiceProcess(Service.SIM, ["--mavlink", link, "--position-estimate-s", "0", *sim_args()], env,
                       log=subprocess.DEVNULL),
        ServiceProcess(Service.FLIGHTLINK, ["--link", link, "--control", args.control, "--land-after", "30"], env,
                       log=subprocess.DEVNULL),
    ]
    try:
        yield procs
    finally:
        for p in procs:
            p.proc.terminate()
        for p in procs:
            p.terminate()


def _do(console: Console, action: Action, command_id: int, **fields: object) -> None:
    outcome = console.run_discrete(console.command(action, command_id, **fields), time.monotonic() + 20.0)
    if outcome is None:
        raise RuntimeError(f"no outcome for {action.value}")
    if not outcome.ok:
        raise RuntimeError(f"{action.value} refused: {outcome.message}")


def _details(session, cfg: BusConfig, service: str) -> dict:
    status = query_status(session, cfg.keys, service, timeout=3.0)
    if isinstance(status, str):
        raise RuntimeError(f"no status from {service}: {status}")
    return status.details


def run(args: FlightlinkBenchConfig) -> int:
    port_base = find_free_port_base()
    mavlink_port = find_free_port_base(1)
    vehicle = f"bench{os.getpid()}"
    cfg = BusConfig.of_this_user(vehicle=vehicle, port_base=port_base)
    env = service_env(cfg, "WARNING")
    with _processes(args, env, mavlink_port), open_session(cfg, None) as session:
        wait_for_peers(session, 10.0)
        # the arbiter's source, as the pipeline would send it (a console would keep priority for seconds)
        client = Console(Bus(session, cfg), source=CommandSource.ARBITER)
        client.until("the autopilot link", lambda t: t.link is LinkState.CONNECTED and t.has_position, 30)
        client.consent()  # the bench stands for the operator: it flies under flightlink's current epoch
        _do(client, Action.ARM, 1)
        _do(client, Action.TAKEOFF, 2, height=1.0)
        client.until("flying", lambda t: t.airborne, 10)
        out(f"flightlink bench: control={args.control}, {args.rate:.0f} Hz Commands for {args.seconds:.0f} s "
            f"(own sim + flightlink processes, loopback)")
        period = 1.0 / args.rate
        next_t = time.monotonic()
        end = next_t + args.seconds
        sent = 0
        while time.monotonic() < end:
            # a small alternating demand keeps every Command a fresh set-point
            client.pub.put(client.command(Action.NONE, 0, setpoint=Setpoint(forward=0.2 if sent % 2 else 0.1)))
            sent += 1
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        fl = _details(session, cfg, Service.FLIGHTLINK)
        sim = _details(session, cfg, Service.SIM)
    lat = fl.get("cmd_to_mavlink_ms", {})
    wr = fl.get("setpoint_interval_ms", {})
    rx = sim.get("setpoints_received", {})
    out(f"  Commands published: {sent}; figures over the last 10 s of the stream")
    out(f"  Command published -> MAVLink written: median {lat.get('median', float('nan')):.3f} ms, "
        f"p99 {lat.get('p99', float('nan')):.3f} ms, max {lat.get('max', float('nan')):.3f} ms (n={lat.get('n', 0)})")
    out(f"  set-points written by flightlink: {wr.get('rate_hz', float('nan')):.2f} Hz, interval median "
        f"{wr.get('median', float('nan')):.2f} ms, p99 {wr.get('p99', float('nan')):.2f} ms, "
        f"jitter (std) {wr.get('std', float('nan')):.2f} ms")
    out(f"  set-points received by the autopilot: {rx.get('rate_hz', float('nan')):.2f} Hz, interval median "
        f"{rx.get('median_ms', float('nan')):.2f} ms, p99 {rx.get('p99_ms', float('nan')):.2f} ms, "
        f"jitter (std) {rx.get('std_ms', float('nan')):.2f} ms")
    return 0


@dataclass(frozen=True)
class FlightlinkBenchConfig:
    seconds: float = option(12.0, "how long to stream set-points (the figures cover the last 10 s)")
    rate: float = option(20.0, "Command rate, Hz (the arbiter's)")
    control: str = option("velocity", "flightlink's output", choices=["velocity", "rc", "attitude"])

    def validate(self) -> None:
        if not (10 <= self.seconds <= 600 and 1 <= self.rate <= 200):
            raise ConfigError("--seconds must be in [10, 600] and --rate in [1, 200]")


def main(argv: list[str] | None = None) -> int:
    _p, args = parse(FlightlinkBenchConfig, "bench flightlink", argv, __doc__, raw_description=True)
    try:
        return run(args)
    except RuntimeError as e:
        sys.stderr.write(f"omnirace bench flightlink: {e}\n")
        return 1
