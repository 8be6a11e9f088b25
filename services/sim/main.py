"""`omnirace sim`: the simulated ArduCopter as its own process, speaking MAVLink on TCP or UDP.

It registers on the bus like any service (so `omnirace status` shows it) but flies without it: the MAVLink
endpoint and the copter run on one thread of their own.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.keys import Service
from common.mavlink import parse_endpoint
from common.service import ServiceContext, StartupError, run_service
from services.sim.core import PARAM_TYPES, Copter, store_param
from services.sim.link import DEFAULT_CHANNEL, DEFAULT_HOME, DEFAULT_SYSTEM_ID, SimEndpoint, open_transport

MAX_CHANNEL = 7  # ArduPilot's MAVLINK_COMM_NUM_BUFFERS - 1 on a board with many serial ports
TRAJECTORY_COLUMNS = ("time", "t", "north", "east", "down", "vn", "ve", "vd", "yaw", "roll", "pitch", "armed",
                      "mode", "landed_state")


@dataclass(frozen=True)
class SimConfig:
    bus: BusConfig = option(factory=BusConfig)
    mavlink: str = option("tcp:127.0.0.1:5760", "MAVLink endpoint it serves: tcp:HOST:PORT (listens, one client at "
                                                "a time), udpin:HOST:PORT (listens) or udpout:HOST:PORT (sends there)")
    position_estimate_s: float = option(5.0, "seconds after start before the EKF has a position: until then arming "
                                             "in GUIDED/LOITER is refused with 'Need Position Estimate' (a real SITL "
                                             "takes about 40 s; tests use 0)")
    trajectory: Path | None = option(None, "CSV file for the time-stamped trajectory (position, velocity, yaw, "
                                           "armed, mode), for race metrics")
    trajectory_hz: float = option(20.0, "rows per second written to --trajectory")
    sim_rate_hz: float = option(100.0, "physics steps per second (real time)")
    system_id: int = option(DEFAULT_SYSTEM_ID, "the simulated autopilot's MAVLink system id")
    param: tuple[str, ...] = option((), "NAME=VALUE: start with this ArduCopter parameter instead of its default "
                                        "(like a SITL started with a parameter file), e.g. FS_GCS_ENABLE=5")
    signing_key: str = option("", "MAVLink 2 signing key held from the start (64 hex digits or a passphrase), as if "
                                  "set up earlier; otherwise SETUP_SIGNING sets one (`omnirace autopilot signing`)")
    mavlink_channel: int = option(DEFAULT_CHANNEL, "ArduPilot's MAVLink channel number of the endpoint: once signing is set up, "
                                     "channel 0 (SERIAL0, the USB port; SITL's tcp:5760 is one) still takes unsigned "
                                     "and wrongly signed packets, any other channel (a radio) only correctly signed "
                                     "ones")
    second_mavlink: str = option("", "a second MAVLink endpoint of the same copter, as SITL's tcp:5762 (SERIAL1) is: "
                                     "another ground station's link; same forms as --mavlink; empty = none")
    second_channel: int = option(2, "ArduPilot's channel number of --second-mavlink (see --mavlink-channel)")
    home: str = option(",".join(map(str, DEFAULT_HOME)), "home latitude,longitude,altitude (m) for "
                                                         "GLOBAL_POSITION_INT")

    def validate(self) -> None:
        try:
            parse_endpoint(self.mavlink)
        except ValueError as e:
            raise ConfigError(f"--mavlink: {e}") from None
        if not 0 <= self.position_estimate_s <= 600:
            raise ConfigError(f"--position-estimate-s {self.position_estimate_s} must be between 0 and 600")
        if not 10 <= self.sim_rate_hz <= 1000:
            raise ConfigError(f"--sim-rate-hz {self.sim_rate_hz} must be between 10 and 1000")
        if not 0 < self.trajectory_hz <= self.sim_rate_hz:
            raise ConfigError(f"--trajectory-hz {self.trajectory_hz} must be > 0 and at most --sim-rate-hz")
        if not 1 <= self.system_id <= 255:
            raise ConfigError("--system-id must be between 1 and 255")
        for name in ("mavlink_channel", "second_channel"):
            if not 0 <= getattr(self, name) <= MAX_CHANNEL:
                raise ConfigError(f"--{name.replace('_', '-')} {getattr(self, name)} must be between 0 and {MAX_CHANNEL}")
        if self.second_mavlink:
            try:
                parse_endpoint(self.second_mavlink)
            except ValueError as e:
                raise ConfigError(f"--second-mavlink: {e}") from None
            if self.second_channel == self.mavlink_channel:
                raise ConfigError("--second-channel must differ from --mavlink-channel: one channel per link")
        self.param_values()
        try:
            self.home_tuple()
        except ValueError:
            raise ConfigError(f"--home {self.home!r} must be LAT,LON,ALT") from None

    def param_values(self) -> dict[str, float]:
        """--param as {name: value}; a ConfigError names the first that is malformed, unknown or not finite."""
        out: dict[str, float] = {}
        for item in self.param:
            name, sep, raw = item.partition("=")
            name = name.strip().upper()
            if not sep or not name:
                raise ConfigError(f"--param {item!r} must be NAME=VALUE")
            if name not in PARAM_TYPES:
                raise ConfigError(f"--param {item!r}: the simulator has no parameter {name} "
                                  f"(it has {', '.join(sorted(PARAM_TYPES))})")
            try:
                value = float(raw)
            except ValueError:
                raise ConfigError(f"--param {item!r}: {raw!r} is not a number") from None
            if not math.isfinite(value):
                raise ConfigError(f"--param {item!r}: the value must be finite")
            if store_param(name, value, math.nan) != value:
                raise ConfigError(f"--param {item!r}: {name} is stored as {PARAM_TYPES[name].value.lower()}, "
                                  f"{raw} does not fit")
            out[name] = value
        return out

    def home_tuple(self) -> tuple[float, float, float]:
        lat, lon, alt = (float(v) for v in self.home.split(","))
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise ValueError(self.home)
        return lat, lon, alt


class TrajectoryLog:
    """Appends one CSV row per period: wall time, sim time, NED position and velocity, attitude, state."""

    def __init__(self, path: Path, period_s: float):
        self.file = path.open("w", newline="")
        self.writer = csv.writer(self.file)
        self.writer.writerow(TRAJECTORY_COLUMNS)
        self.period = period_s
        self.next = 0.0
        self.rows = 0

    def maybe_write(self, copter: Copter, now: float) -> None:
        if now < self.next:
            return
        self.next = max(self.next + self.period, now)
        c = copter
        self.writer.writerow([f"{time.time():.3f}", f"{now - c.start:.3f}", *(f"{v:.3f}" for v in c.pos),
                              *(f"{v:.3f}" for v in c.vel), f"{c.yaw:.4f}", f"{c.roll:.4f}", f"{c.pitch:.4f}",
                              int(c.armed), c.mode.value, c.landed_state.value])
        self.rows += 1
        if self.rows % 20 == 0:
            self.file.flush()

    def close(self) -> None:
        self.file.close()


def setup(ctx: ServiceContext) -> None:
    cfg: SimConfig = ctx.cfg
    try:
        transport = open_transport(cfg.mavlink)
    except OSError as e:
        raise StartupError(f"cannot serve MAVLink on {cfg.mavlink}: {e}") from None
    ctx.on_stop(transport.close)
    copter = Copter(position_estimate_after_s=cfg.position_estimate_s, start=time.monotonic())
    for name, value in cfg.param_values().items():
        copter.set_param(name, value)
    ctx.log.info("parameters other than the defaults: %s",
                 " ".join(f"{n}={v:g}" for n, v in cfg.param_values().items()) or "none")
    endpoint = SimEndpoint(copter, transport, system_id=cfg.system_id, signing_key=cfg.signing_key,
                           channel=cfg.mavlink_channel, home=cfg.home_tuple())
    others: list[SimEndpoint] = []
    if cfg.second_mavlink:
        try:
            second = open_transport(cfg.second_mavlink)
        except OSError as e:
            raise StartupError(f"cannot serve MAVLink on {cfg.second_mavlink}: {e}") from None
        ctx.on_stop(second.close)
        others.append(SimEndpoint(copter, second, system_id=cfg.system_id, channel=cfg.second_channel,
                                  home=cfg.home_tuple()))
        endpoint.join(others[-1])
        ctx.log.info("second MAVLink endpoint on %s (channel %d)", cfg.second_mavlink, cfg.second_channel)
    traj: TrajectoryLog | None = None
    if cfg.trajectory is not None:
        try:
            traj = TrajectoryLog(cfg.trajectory, 1.0 / cfg.trajectory_hz)
        except OSError as e:
            raise StartupError(f"cannot write --trajectory {cfg.trajectory}: {e}") from None
        ctx.on_stop(traj.close)
    ctx.log.info("serving MAVLink on %s (system id %d, channel %d)", cfg.mavlink, cfg.system_id, cfg.mavlink_channel)

    def details() -> dict[str, Any]:
        c = copter
        return {"mavlink": cfg.mavlink, "client": transport.connected, "mode": c.mode.value, "armed": c.armed,
                "landed_state": c.landed_state.value, "position_ned": [round(v, 3) for v in c.pos],
                "has_position": c.has_position, "signing": endpoint.signing, "gcs_failsafe": c.gcs_failsafe,
                "fence_breached": sorted(k.name for k in c.fence_breached), "fence_breaches": c.fence_breach_count,
                "velocity_target": ([round(v, 3) for v in (c.velocity_target.north, c.velocity_target.east,
                                                            c.velocity_target.down)]
                                    if c.velocity_target is not None else None), "mavlink_stats": vars(endpoint.stats),
                "setpoints_received": endpoint.setpoint_summary(),
                **({"second_mavlink": {"client": others[0].transport.connected, "stats": vars(others[0].stats)}}
                   if others else {})}

    ctx.status_details(details)
    period = 1.0 / cfg.sim_rate_hz

    def loop() -> None:
        next_t = time.monotonic()
        while not ctx.stop.is_set():
            endpoint.feed(transport.poll(next_t - time.monotonic()))
            for other in others:  # at most one physics step late: a second ground station's link
                other.feed(other.transport.poll(0.0))
            now = time.monotonic()
            if now >= next_t:
                endpoint.tick(now)
                for other in others:
                    other.tick(now)
                if traj is not None:
                    traj.maybe_write(copter, now)
                next_t += period
                if next_t < now - period:  # fell behind (suspended): do not replay the lost steps
                    next_t = now + period

    ctx.thread(loop, "sim")


def main(argv: list[str] | None = None) -> int:
    cfg = load(SimConfig, argv, "omnirace sim",
               "A simulated ArduCopter 4.7 (point-mass quadrotor; ArduCopter's modes, ACKs, timeouts, parameters, GCS "
               "failsafe and fences) serving MAVLink 2 like SITL's serial0. Point flightlink at it with --link.")
    return run_service(Service.SIM, cfg, cfg.bus, setup)
