"""`omnirace autopilot`: check and set the autopilot's own safety net, talking MAVLink to it directly.

    omnirace autopilot show  --link tcp:127.0.0.1:5760
    omnirace autopilot setup --link tcp:127.0.0.1:5760 [--max-altitude 30] [--max-radius 0]

`setup` writes the GCS failsafe (land when flightlink's heartbeats stop for 3 s, counting heartbeats from our
system id) and, when the autopilot has a fence, a fence just outside flightlink's envelope; each value is read
back from the autopilot's PARAM_VALUE echo. Run it before flightlink: a SITL's TCP port takes one client at a time.
Exit codes: 0 done, 1 no autopilot or a parameter not confirmed, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from dataclasses import dataclass

from common.autopilot import DEFAULT_MAX_ALTITUDE, DEFAULT_MAX_RADIUS
from common.config import ConfigError, add_arguments, from_namespace, option
from common.messages import LinkState
from services.flightlink import safety
from services.flightlink.main import FlightlinkConfig
from services.flightlink.mavlink_io import MavlinkAutopilot

EXIT_OK, EXIT_FAILED = 0, 1
_FLIGHTLINK = {f.name: f.default for f in dataclasses.fields(FlightlinkConfig)}


@dataclass(frozen=True)
class AutopilotToolConfig:
    link: str = option(_FLIGHTLINK["link"], "the autopilot's MAVLink connection, as flightlink's --link")
    source_system: int = option(_FLIGHTLINK["source_system"], "flightlink's MAVLink system id: setup makes the "
                                                              "autopilot's GCS failsafe count its heartbeats")
    signing_key: str = option(_FLIGHTLINK["signing_key"], "MAVLink 2 signing secret, as flightlink's; empty = unsigned")
    max_altitude: float = option(DEFAULT_MAX_ALTITUDE, "flightlink's ceiling above home, m: the fence goes one "
                                                       "FENCE_MARGIN above it")
    max_radius: float = option(DEFAULT_MAX_RADIUS, "flightlink's radius from home, m (0 = none): the fence circle "
                                                   "goes one FENCE_MARGIN beyond it")
    heartbeat_timeout: float = option(10.0, "seconds to wait for the autopilot's first heartbeat")

    def validate(self) -> None:
        if not self.link:
            raise ConfigError("--link must name the autopilot's connection, e.g. tcp:127.0.0.1:5760")
        if not 1 <= self.source_system <= 255:
            raise ConfigError(f"--source-system {self.source_system} must be between 1 and 255")
        if not (math.isfinite(self.max_altitude) and self.max_altitude > 0):
            raise ConfigError(f"--max-altitude {self.max_altitude} must be a positive number of metres")
        if not (math.isfinite(self.max_radius) and self.max_radius >= 0):
            raise ConfigError(f"--max-radius {self.max_radius} must be >= 0 (0 = no radius)")
        if not (math.isfinite(self.heartbeat_timeout) and self.heartbeat_timeout > 0):
            raise ConfigError(f"--heartbeat-timeout {self.heartbeat_timeout} must be positive")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    add_arguments(common, AutopilotToolConfig)
    p = argparse.ArgumentParser(prog="omnirace autopilot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True, metavar="ACTION")
    sub.add_parser("show", parents=[common], help="read and print the failsafe and fence parameters")
    sub.add_parser("setup", parents=[common], help="write the recommended GCS failsafe and fence, each confirmed")
    return p


def out(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _value(v: float | None) -> str:
    return "?" if v is None else f"{v:g}"


def connect(cfg: AutopilotToolConfig) -> MavlinkAutopilot | None:
    ap = MavlinkAutopilot(cfg.link, source_system=cfg.source_system, signing_key=cfg.signing_key)
    ap.start()
    if not ap.wait_until(lambda s: s.link is LinkState.CONNECTED, cfg.heartbeat_timeout):
        ap.close()
        out(f"autopilot: no heartbeat from {cfg.link} within {cfg.heartbeat_timeout:g} s")
        return None
    return ap


def show(ap: MavlinkAutopilot, cfg: AutopilotToolConfig) -> int:
    params = ap.read_params(safety.SAFETY_PARAMS)
    out(f"{'parameter':<16} {'value':>10}")
    for name, value in params.items():
        out(f"{name:<16} {_value(value):>10}")
    out(f"GCS failsafe: {safety.describe_failsafe(params, cfg.source_system)}")
    out(f"fence: {safety.describe_fence(params)}")
    return EXIT_OK


def setup(ap: MavlinkAutopilot, cfg: AutopilotToolConfig) -> int:
    before = ap.read_params(safety.SAFETY_PARAMS)
    if before["FS_GCS_ENABLE"] is None:
        out(f"autopilot setup failed: FS_GCS_ENABLE could not be read from {cfg.link} (no PARAM_VALUE answer)")
        return EXIT_FAILED
    plan = safety.setup_plan(before, cfg.max_altitude, cfg.max_radius, cfg.source_system)
    out(f"{'parameter':<16} {'before':>10}    {'after':>10}")
    for name, value in plan.items():
        got = ap.write_param(name, value)
        if not safety.confirmed(value, got):
            heard = "no PARAM_VALUE echo" if got is None else f"the autopilot holds {got:g}"
            out(f"autopilot setup failed: {name}={value:g} not confirmed ({heard})")
            return EXIT_FAILED
        out(f"{name:<16} {_value(before.get(name)):>10} -> {_value(got):>10}  confirmed")
    after = ap.read_params(safety.SAFETY_PARAMS)
    out(f"GCS failsafe: {safety.describe_failsafe(after, cfg.source_system)}")
    out(f"fence: {safety.describe_fence(after)}")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    ns = p.parse_args(argv)
    try:
        cfg = from_namespace(AutopilotToolConfig, ns)
    except ConfigError as e:
        p.exit(2, f"omnirace autopilot: bad config: {e}\n")
    ap = connect(cfg)
    if ap is None:
        return EXIT_FAILED
    try:
        return setup(ap, cfg) if ns.what == "setup" else show(ap, cfg)
    finally:
        ap.close()
