"""`omnirace flightlink`: Command in from the bus, MAVLink out to ArduPilot, Telemetry back on the bus.

The shell: configuration, threads and I/O. Every decision is `services.flightlink.controller.Controller`'s.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

from common.autopilot import DEFAULT_MAX_ALTITUDE, DEFAULT_MAX_RADIUS, signing_key, signing_key_file
from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.credentials import CredentialsError
from common.keys import Service, Stream
from common.mavlink import parse_endpoint
from common.messages import Command, CommandSource
from common.service import ServiceContext, StartupError, run_service
from services.flightlink import envelope, safety
from services.flightlink.controller import Controller, Queue, Settings
from services.flightlink.gate import published_at
from services.flightlink.mavlink_io import GcsRequest, MavlinkAutopilot
from services.flightlink.procedures import TAKEOFF_HEIGHT
from services.flightlink.setpoints import (
    MAX_ANGLE_DEG,
    MAX_CLIMB,
    MAX_SPEED,
    MAX_YAW_RATE,
    ControlOutput,
    Limits,
)


@dataclass(frozen=True)
class FlightlinkConfig:
    bus: BusConfig = option(factory=BusConfig)
    link: str = option("tcp:127.0.0.1:5760", "MAVLink connection as pymavlink takes it: tcp:HOST:PORT, "
                                             "udpin:HOST:PORT, udpout:HOST:PORT, or a serial device /dev/ttyACM0,921600")
    control: ControlOutput = option(ControlOutput.VELOCITY, "set-point output: velocity (GUIDED velocity), rc "
                                                            "(RC override in LOITER) or attitude (GUIDED attitude)")
    source_system: int = option(255, "our MAVLink system id (ArduPilot's MAV_GCS_SYSID; RC override needs it)")
    target_system: int = option(0, "the autopilot's system id; 0 = the first autopilot heard")
    max_speed: float = option(MAX_SPEED, "horizontal speed limit, m/s")
    max_climb: float = option(MAX_CLIMB, "vertical speed limit, m/s")
    max_yaw_rate: float = option(MAX_YAW_RATE, "yaw-rate limit, rad/s")
    max_angle_deg: float = option(MAX_ANGLE_DEG, "lean limit of the attitude output, degrees")
    max_altitude: float = option(DEFAULT_MAX_ALTITUDE, "ceiling above home, m: no climb (nor take-off) above it, "
                                                       "a descent back to it from above")
    max_radius: float = option(DEFAULT_MAX_RADIUS, "how far from home (where it armed) it may fly, m; 0 = no limit")
    takeoff_height: float = option(TAKEOFF_HEIGHT, "take-off height when a Command gives none, m")
    hover_after: float = option(0.3, "seconds without a Command before an explicit hover (zero set-point)")
    land_after: float = option(5.0, "seconds without a Command, while flying, before LAND")
    console_hold: float = option(3.0, "seconds a console command keeps priority over the arbiter after its last message")
    setpoint_hz: float = option(20.0, "minimum set-point rate to the autopilot (ArduPilot wants >= 10 Hz)")
    max_setpoint_hz: float = option(50.0, "maximum set-point rate to the autopilot: Commands that come faster are "
                                          "merged, the newest goes out (a radio link carries ~50 Hz)")
    max_command_age: float = option(0.25, "seconds after its publication a Command is dropped as stale (of the "
                                          "order of the set-point period)")
    telemetry_hz: float = option(20.0, "Telemetry publication rate")
    link_timeout: float = option(3.0, "seconds without an autopilot heartbeat before the link counts as lost")
    gcs_forward: str = option("", "send the autopilot's MAVLink stream to a ground station, e.g. "
                                  "udpout:127.0.0.1:14550 (QGroundControl), to watch; what it sends back is dropped "
                                  "(see --gcs-commands); empty = off")
    gcs_commands: bool = option(False, "take the --gcs-forward ground station's arm, disarm, take-off, land and mode "
                                       "requests as Commands of a ground_station source, under the same rules as "
                                       "the operator's (never forced; arm, take-off and modes other than LAND need "
                                       "the operator's consent, which a ground station never has)")
    signing_key: str = option("", "MAVLink 2 signing secret (64 hex digits or a passphrase); empty = the key "
                                  "`omnirace autopilot signing` stored (~/.config/omnirace/mavlink-signing.key), "
                                  "unsigned if there is none")
    allow_no_gcs_failsafe: bool = option(False, "arm even when the autopilot has no GCS failsafe (FS_GCS_ENABLE 0, "
                                                "unreadable, or MAV_GCS_SYSID not ours): if flightlink dies in "
                                                "flight, the vehicle then holds position in GUIDED until its battery "
                                                "runs out")

    def validate(self) -> None:
        if not self.link or (":" not in self.link and "," not in self.link and not self.link.startswith("/dev/")):
            raise ConfigError(f"--link {self.link!r}: expected tcp:HOST:PORT, udpin:/udpout:HOST:PORT or a serial device")
        if self.link.startswith(("tcp:", "udpin:", "udpout:", "udp:")):
            try:
                parse_endpoint(self.link)
            except ValueError as e:
                raise ConfigError(f"--link: {e}") from None
        for name in ("source_system",):
            if not 1 <= getattr(self, name) <= 255:
                raise ConfigError(f"--source-system {self.source_system} must be between 1 and 255")
        if not 0 <= self.target_system <= 255:
            raise ConfigError(f"--target-system {self.target_system} must be between 0 and 255")
        for name in ("max_speed", "max_climb", "max_yaw_rate", "max_angle_deg", "max_altitude", "takeoff_height",
                     "hover_after", "land_after", "setpoint_hz", "max_setpoint_hz", "max_command_age",
                     "telemetry_hz", "link_timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"--{name.replace('_', '-')} {v} must be a positive number")
        if self.max_angle_deg > 45:
            raise ConfigError(f"--max-angle-deg {self.max_angle_deg} must be at most 45")
        if not (math.isfinite(self.max_radius) and self.max_radius >= 0):
            raise ConfigError(f"--max-radius {self.max_radius} must be 0 (no limit) or a positive number")
        if self.takeoff_height > self.max_altitude:
            raise ConfigError(f"--takeoff-height {self.takeoff_height} is above --max-altitude {self.max_altitude}")
        if self.land_after <= self.hover_after:
            raise ConfigError(f"--land-after {self.land_after} must be longer than --hover-after {self.hover_after}")
        if not 0 <= self.console_hold < self.land_after:
            raise ConfigError(f"--console-hold {self.console_hold} must be >= 0 and shorter than --land-after "
                              f"{self.land_after} (or a quiet console would land the vehicle under the arbiter)")
        if self.setpoint_hz < 10 or self.telemetry_hz < 10:
            raise ConfigError("--setpoint-hz and --telemetry-hz must be at least 10 (ArduPilot, arbiter)")
        if self.gcs_commands and not self.gcs_forward:
            raise ConfigError("--gcs-commands needs --gcs-forward: the ground station they come from")
        if self.max_setpoint_hz < self.setpoint_hz:
            raise ConfigError(f"--max-setpoint-hz {self.max_setpoint_hz} must be at least --setpoint-hz {self.setpoint_hz}")

    @property
    def limits(self) -> Limits:
        return Limits(horizontal=self.max_speed, vertical=self.max_climb, yaw_rate=self.max_yaw_rate,
                      angle=math.radians(self.max_angle_deg), max_height=self.max_altitude)

    def settings(self) -> Settings:
        return Settings(control=self.control, limits=self.limits,
                        envelope=envelope.for_output(self.control, self.max_altitude, self.max_radius),
                        hover_after_s=self.hover_after, land_after_s=self.land_after, console_hold_s=self.console_hold,
                        max_command_age_s=self.max_command_age, future_skew_s=self.bus.max_clock_skew,
                        setpoint_hz=self.setpoint_hz, max_setpoint_hz=self.max_setpoint_hz,
                        takeoff_height=self.takeoff_height, source_system=self.source_system, link=self.link,
                        allow_no_gcs_failsafe=self.allow_no_gcs_failsafe)


class Flightlink:
    """The autopilot connection, the controller, and the threads that drive it."""

    def __init__(self, ctx: ServiceContext, cfg: FlightlinkConfig):
        self.ctx = ctx
        self.cfg = cfg
        self.log = ctx.log
        try:
            key = signing_key(cfg.signing_key)
        except CredentialsError as e:
            raise StartupError(f"signing key: {e}") from None
        if key and not cfg.signing_key:
            self.log.info("MAVLink signing with the key in %s", signing_key_file())
        self.ap = MavlinkAutopilot(cfg.link, source_system=cfg.source_system, target_system=cfg.target_system,
                                   link_timeout_s=cfg.link_timeout, signing_key=key,
                                   forward=cfg.gcs_forward, watch_params=safety.SAFETY_PARAMS,
                                   on_gcs_request=self.on_gcs_request if cfg.gcs_commands else None)
        self.wake = threading.Event()  # a demand waits for the rate cap's next slot
        self.ctl = Controller(cfg.settings(), self.ap, clock=time.monotonic, wall=time.time, log=self.log,
                              next_seq=ctx.next_seq, wake=self.wake.set)
        self.jobs: dict[Queue, queue.Queue[Command]] = {q: queue.Queue() for q in Queue}
        self.telemetry_pub = ctx.publisher(Stream.TELEMETRY)

    def on_command(self, cmd: Command) -> None:
        admitted = self.ctl.on_command(cmd)
        if admitted.outcome:
            self.publish_telemetry()
        if admitted.run is not None:
            self.jobs[admitted.queue].put(admitted.run)
        if admitted.write:
            self.ctl.output(published=published_at(cmd))

    def on_gcs_request(self, req: GcsRequest) -> None:
        self.on_command(self.ctl.ground_station_command(req.action, req.mode, req.height, req.what))

    def on_alive(self, service: str, alive: bool) -> None:
        if not alive:
            self.ctl.source_gone(CommandSource(service))

    def worker(self, jobs: queue.Queue[Command]) -> None:
        while not self.ctx.stop.is_set():
            try:
                cmd = jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                ok, message = self.ctl.run(cmd)
            except Exception as e:
                ok, message = False, f"{cmd.action.value} failed: {type(e).__name__}: {e}"
                self.ctx.counters.error(self.log, "action", e)
            (self.log.info if ok else self.log.warning)("%s #%d: %s", cmd.action.value, cmd.command_id, message)
            self.ctl.add_outcome(cmd, ok, message)
            self.publish_telemetry()

    def setpoint_thread(self) -> None:
        while not self.ctx.stop.is_set():
            try:
                tick = self.ctl.tick()
                if tick.land is not None:
                    self.jobs[Queue.URGENT].put(tick.land)
                if tick.interruption:
                    self.publish_telemetry()
            except Exception as e:
                self.ctx.counters.error(self.log, "setpoints", e)
            self.wake.wait(self.ctl.wait_s())
            self.wake.clear()

    def publish_telemetry(self) -> None:
        self.telemetry_pub.put(self.ctl.telemetry())

    def details(self) -> dict[str, Any]:
        return {**self.ctl.details(), "mavlink": dict(self.ap.counters), "signing": bool(self.ap.signing_key)}

    def stop(self) -> None:
        self.ctl.stop()
        self.ap.close()


def setup(ctx: ServiceContext) -> None:
    cfg: FlightlinkConfig = ctx.cfg
    fl = Flightlink(ctx, cfg)
    ctx.on_stop(fl.stop)
    fl.ap.start()
    ctx.subscribe(Stream.COMMAND, fl.on_command)
    # the arbiter is a service with a liveliness token (a console is a tool without one)
    ctx.watch_alive([Service.ARBITER, Service.RC], fl.on_alive)
    ctx.status_details(fl.details)
    ctx.thread(lambda: fl.worker(fl.jobs[Queue.ACTIONS]), "actions")
    ctx.thread(lambda: fl.worker(fl.jobs[Queue.URGENT]), "urgent-actions")
    ctx.every(1.0, fl.ap.send_heartbeat, "gcs-heartbeat")
    ctx.thread(fl.setpoint_thread, "setpoints")
    ctx.on_stop(fl.wake.set)
    ctx.every(1.0 / cfg.telemetry_hz, fl.publish_telemetry, "telemetry")
    ctx.log.info("MAVLink link %s, control %s", cfg.link, cfg.control.value)
    if cfg.allow_no_gcs_failsafe:
        ctx.log.warning("--allow-no-gcs-failsafe: arming even without the autopilot's GCS failsafe; if flightlink "
                        "dies in flight, the vehicle will not land by itself")


def main(argv: list[str] | None = None) -> int:
    cfg = load(FlightlinkConfig, argv, "omnirace flightlink",
               "The MAVLink bridge: executes Command (arm, takeoff, land, hover, set mode, set-points) on an "
               "ArduPilot autopilot and publishes Telemetry with each action's outcome.")
    return run_service(Service.FLIGHTLINK, cfg, cfg.bus, setup)
