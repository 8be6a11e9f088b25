"""`omnirace flightlink`: Command in from the bus, MAVLink out to ArduPilot, Telemetry back on the bus."""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import zenoh

from common.autopilot import DEFAULT_MAX_ALTITUDE, DEFAULT_MAX_RADIUS, signing_key, signing_key_file
from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.credentials import CredentialsError
from common.keys import Stream
from common.mavlink import parse_endpoint
from common.messages import (
    Action,
    Command,
    CommandSource,
    LinkState,
    Outcome,
    Telemetry,
    new_header,
    new_session_id,
)
from common.service import ServiceContext, StartupError, run_service
from services.flightlink import core, envelope, safety
from services.flightlink.core import GUIDED, HOLDING_MODES, LAND, LOITER, PILOT_MODES, ControlOutput, Silence
from services.flightlink.mavlink_io import GcsRequest, MavlinkAutopilot

OUTCOMES_KEPT = 8
PARAMS_WAIT_S = 3.0  # the longest an ARM waits for the parameters read at connect (two tries take about 1 s)


@dataclass(frozen=True)
class FlightlinkConfig:
    bus: BusConfig = option(factory=BusConfig)
    link: str = option("tcp:127.0.0.1:5760", "MAVLink connection as pymavlink takes it: tcp:HOST:PORT, "
                                             "udpin:HOST:PORT, udpout:HOST:PORT, or a serial device /dev/ttyACM0,921600")
    control: ControlOutput = option(ControlOutput.VELOCITY, "set-point output: velocity (GUIDED velocity), rc "
                                                            "(RC override in LOITER) or attitude (GUIDED attitude)")
    source_system: int = option(255, "our MAVLink system id (ArduPilot's MAV_GCS_SYSID; RC override needs it)")
    target_system: int = option(0, "the autopilot's system id; 0 = the first autopilot heard")
    max_speed: float = option(3.0, "horizontal speed limit, m/s")
    max_climb: float = option(1.0, "vertical speed limit, m/s")
    max_yaw_rate: float = option(1.0, "yaw-rate limit, rad/s")
    max_angle_deg: float = option(20.0, "lean limit of the attitude output, degrees")
    max_altitude: float = option(DEFAULT_MAX_ALTITUDE, "ceiling above home, m: no climb (nor take-off) above it, "
                                                       "a descent back to it from above")
    max_radius: float = option(DEFAULT_MAX_RADIUS, "how far from home (where it armed) it may fly, m; 0 = no limit")
    takeoff_height: float = option(1.5, "take-off height when a Command gives none, m")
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
    def limits(self) -> core.Limits:
        return core.Limits(horizontal=self.max_speed, vertical=self.max_climb, yaw_rate=self.max_yaw_rate,
                           angle=math.radians(self.max_angle_deg), max_height=self.max_altitude)


class Flightlink:
    """The shell's state: the gate, the autopilot connection, the action worker and what we publish."""

    def __init__(self, ctx: ServiceContext, cfg: FlightlinkConfig):
        self.ctx = ctx
        self.cfg = cfg
        self.envelope = envelope.for_output(cfg.control, cfg.max_altitude, cfg.max_radius)
        self.log = ctx.log
        self.gate = core.Gate(cfg.hover_after, cfg.land_after, cfg.console_hold, cfg.limits,
                              max_age_s=cfg.max_command_age, future_skew_s=cfg.bus.max_clock_skew,
                              start=time.monotonic())
        self.actions_cfg = core.ActionConfig(default_height=cfg.takeoff_height)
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
        # the ground station's requests as Commands of our own: one session, rising seq, one id per request
        self.gcs_session = new_session_id()
        self.gcs_seq = 0
        self.lock = threading.Lock()  # gate, authority, cap
        self.authority = core.Authority()
        # the action procedures' view of the autopilot: what they ask for is not taken for an interruption
        self.actions_ap = core.Requesting(self.ap, self.authority, time.monotonic, self.lock)
        self.cap = core.RateCap(cfg.max_setpoint_hz)
        self.wake = threading.Event()  # a demand waits for the rate cap's next slot
        self.refusals = core.BurstLog()
        self.outcomes: deque[Outcome] = deque(maxlen=OUTCOMES_KEPT)
        self.jobs: queue.Queue[Command] = queue.Queue()
        self.urgent_jobs: queue.Queue[Command] = queue.Queue()
        self.busy = ""  # the action being run
        self.taking_off = False
        self.rc_active = False
        self.last_write = 0.0
        self.last_attempt = 0.0
        self.pending_published: float | None = None
        self.latency = core.Stats()
        self.setpoint_rate = core.RateMeter()
        self.telemetry_pub = ctx.publisher(Stream.TELEMETRY)

    # --- commands
    def on_command(self, cmd: Command) -> None:
        now, wall = time.monotonic(), time.time()
        if cmd.source is CommandSource.GROUND_STATION and cmd.session != self.gcs_session:
            # only flightlink makes these, from its forwarded ground station: one on the bus is an impostor
            if self.refusals.note("ground_station", now) is not None:
                self.log.warning("Command claiming the ground_station source dropped: only flightlink makes those")
            return
        with self.lock:
            decision = self.gate.on_command(cmd, now, wall)
        if decision.refused is not None:
            self.log_refusal(cmd, decision.refused, now, wall)
            return
        if decision.ignored:
            self.add_outcome(core.new_outcome(cmd, False, decision.ignored))
            self.log.info("%s from %s: %s", cmd.action.value, cmd.source.value, decision.ignored)
        if decision.execute is not None:
            self.log.info("%s #%d from %s", cmd.action.value, cmd.command_id, cmd.source.value)
            self.queue_for(decision.execute).put(decision.execute)
        self.output(now, published=core.published_at(cmd))

    def on_gcs_request(self, req: GcsRequest) -> None:
        """A ground station's request, through the gate like any Command. It carries no consent (epoch 0): the
        operator's processes alone give that, so it may land or disarm on the ground, not arm, take off or
        switch to a flying mode."""
        self.gcs_seq += 1
        cmd = Command(header=new_header("flightlink", self.gcs_seq), source=CommandSource.GROUND_STATION,
                      session=self.gcs_session, action=req.action, command_id=self.gcs_seq, mode=req.mode,
                      height=req.height, note=f"ground station {req.what}")
        self.on_command(cmd)

    def log_refusal(self, cmd: Command, why: core.Refusal, now: float, wall: float) -> None:
        unlogged = self.refusals.note(why.value, now)
        if unlogged is None:
            return
        more = f" ({unlogged} more since the last such line)" if unlogged else ""
        self.log.warning("Command dropped (%s) from %s session %x seq %d, published %.3f s ago%s", why.value,
                         cmd.source.value, cmd.session, cmd.header.seq, wall - core.published_at(cmd), more)

    def on_source_gone(self, source: CommandSource) -> None:
        with self.lock:
            followed = self.gate.source_gone(source)
        if followed:
            self.log.warning("%s is gone (liveliness): hovering", source.value)
            self.output(time.monotonic())

    def add_outcome(self, outcome: Outcome) -> None:
        with self.lock:
            self.outcomes.append(outcome)
        self.publish_telemetry()

    def queue_for(self, cmd: Command) -> queue.Queue[Command]:
        """An operator's hover or land (and the silence LAND) do not wait behind a running take-off."""
        urgent = cmd.action in (Action.LAND, Action.HOVER) and (cmd.source is CommandSource.CONSOLE or not cmd.command_id)
        return self.urgent_jobs if urgent else self.jobs

    def worker(self, jobs: queue.Queue[Command]) -> None:
        while not self.ctx.stop.is_set():
            try:
                cmd = jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            self.busy = cmd.action.value
            try:
                ok, message = self.run_action(cmd)
            except Exception as e:
                ok, message = False, f"{cmd.action.value} failed: {type(e).__name__}: {e}"
                self.ctx.counters.error(self.log, "action", e)
            finally:
                self.busy = ""
            (self.log.info if ok else self.log.warning)("%s #%d: %s", cmd.action.value, cmd.command_id, message)
            self.add_outcome(core.new_outcome(cmd, ok, message))

    def run_action(self, cmd: Command) -> tuple[bool, str]:
        ok, msg = self.run_procedure(cmd)
        if ok and cmd.action is not Action.HOVER:
            with self.lock:  # the operator acted through us: the vehicle's mode is ours again
                self.authority.take_back()
        return ok, msg

    def run_procedure(self, cmd: Command) -> tuple[bool, str]:
        ap, acfg = self.actions_ap, self.actions_cfg
        if ap.snapshot().link is not LinkState.CONNECTED:
            return False, f"{cmd.action.value} refused: no link to the autopilot"
        with self.lock:  # queued before an interruption: the consent it carries is void
            epoch, interruption, foreign = self.gate.epoch, self.gate.interruption, self.authority.foreign_mode
        if core.needs_consent(cmd) and cmd.control_epoch != epoch:
            return False, f"{cmd.action.value} refused: interrupted: {interruption}; re-enter CONTROL"
        if cmd.action is Action.ARM:
            refusal = self.arm_refusal()
            if refusal:
                return False, refusal
            return core.arm(ap, acfg)
        if cmd.action is Action.DISARM:
            return core.disarm(ap, acfg)
        if cmd.action is Action.LAND:
            return core.land(ap, acfg)
        if cmd.action is Action.SET_MODE:
            return core.set_mode(ap, acfg, cmd.mode)
        if cmd.action is Action.TAKEOFF:
            self.taking_off = True
            try:
                ok, msg = core.takeoff(ap, acfg, cmd.height, self.cfg.limits)
            finally:
                self.taking_off = False
            if ok and self.cfg.control is ControlOutput.RC:
                # let the climb finish in GUIDED, then centred sticks with throttle 1500 first, or the copter
                # sinks on entering LOITER
                ap.wait_until(lambda s: abs(s.velocity_ned[2]) < 0.1, 3.0)
                ap.send_rc(1500, 1500, 1500, 1500)
                self.rc_active = True
                ok2, msg2 = core.set_mode(ap, acfg, LOITER)
                return ok2, f"{msg}, {msg2}" if ok2 else f"{msg}, but {msg2}"
            return ok, msg
        if cmd.action is Action.HOVER:
            s = ap.snapshot()
            if not s.airborne:
                return True, "hover: on the ground, nothing to hold"
            if foreign:
                return False, f"hover: not switching back from {s.mode}, set by another, who has the vehicle"
            want = LOITER if self.cfg.control is ControlOutput.RC else GUIDED
            if s.mode not in HOLDING_MODES | {GUIDED}:
                if want == LOITER:
                    ap.send_rc(1500, 1500, 1500, 1500)
                ok, msg = core.set_mode(ap, acfg, want)
                if not ok:
                    return False, f"hover refused: {msg}"
            self.output(time.monotonic())
            return True, f"hovering in {ap.snapshot().mode}"
        return False, f"{cmd.action.value}: not an action flightlink knows"

    def arm_refusal(self) -> str:
        """Why the vehicle must not be armed: it would not land by itself if flightlink died ("" = it would)."""
        if self.ap.snapshot().armed:
            return ""
        self.ap.params_ready.wait(PARAMS_WAIT_S)  # an ARM right after connect waits for the connect's read
        return safety.arm_refusal(self.ap.watched_params(), self.cfg.source_system, self.cfg.link,
                                  self.cfg.allow_no_gcs_failsafe)

    # --- set-points
    def output(self, now: float, published: float | None = None) -> None:
        """Write the current set-point to the autopilot (on each Command, and at least at setpoint_hz), at most
        at max_setpoint_hz: a demand that comes sooner goes out at the cap's next slot, from the set-point thread."""
        s = self.ap.snapshot()
        if s.link is not LinkState.CONNECTED or not s.armed:
            return
        with self.lock:
            if not self.cap.take(now):
                self.pending_published = published or self.pending_published
                self.wake.set()
                return
            sp = self.gate.setpoint(now)
            foreign = self.authority.foreign_mode
        if foreign:  # another has the vehicle (RC pilot, ground station, failsafe): no set-point fights it
            if self.rc_active:
                self.ap.release_rc()
                self.rc_active = False
            return
        sp = envelope.shape(sp, s, self.envelope, self.cfg.limits)
        control = self.cfg.control
        sent = False
        if control is ControlOutput.RC:
            if s.mode in PILOT_MODES:
                sent = self.ap.send_rc(*core.setpoint_to_rc(sp))
                self.rc_active = True
            elif s.mode == GUIDED and s.airborne and not self.taking_off:
                sent = self.ap.send_rc(1500, 1500, 1500, 1500)
                self.rc_active = True
            elif self.rc_active:
                self.ap.release_rc()  # leaving the pilot modes (LAND, RTL): give the sticks back
                self.rc_active = False
        elif s.mode == GUIDED and s.airborne and not self.taking_off:
            if control is ControlOutput.VELOCITY:
                sent = self.ap.send_velocity(sp.forward, sp.right, sp.down, sp.yaw_rate)
            else:
                att = core.setpoint_to_attitude(sp, s.attitude[2], self.cfg.limits, s.velocity_ned)
                sent = self.ap.send_attitude(att.quaternion(), att.thrust)
        if sent:
            self.last_write = now
            self.setpoint_rate.tick(now)
            if published:
                self.latency.add(time.time() - published)

    def setpoint_loop(self) -> None:
        now = time.monotonic()
        s = self.ap.snapshot()
        if self.check_interruption(s, now):
            self.publish_telemetry()
        with self.lock:
            silence = self.gate.check_silence(now, s.airborne, pilot_has_it=bool(self.authority.foreign_mode))
            following = self.gate.following
        if silence is Silence.LAND and s.mode != LAND:
            age = self.gate.last_command_age(now)
            note = f"no command for {age:.1f} s: landing"
            self.log.warning(note)
            self.urgent_jobs.put(Command(header=new_header("flightlink", self.ctx.next_seq()),
                                         source=following or CommandSource.ARBITER, action=Action.LAND,
                                         command_id=0, note=note))
        if self.cap.pending and now >= self.cap.next_at():
            published, self.pending_published = self.pending_published, None
            self.output(now, published)
        elif now >= self.next_keepalive(now):
            self.last_attempt = now
            self.output(now)

    def check_interruption(self, s: core.VehicleState, now: float) -> str:
        """A new control epoch if the vehicle's state shows an interruption flightlink did not cause. Run on
        every state read that matters (set-points, Telemetry), so that no Telemetry shows a lost link under
        the old epoch."""
        with self.lock:
            why = self.authority.observe(s, now, time.time())
            if why:
                self.gate.interrupt(why)
        if why:
            self.log.warning("interrupted: %s: set-points hold zero until the operator re-enters CONTROL", why)
        return why

    def next_keepalive(self, now: float) -> float:
        """When the loop must write if no Command does: one period after the last write, with some slack
        while Commands stream (each writes at once), so that a slightly late Command is not doubled."""
        if self.cap.pending:
            return self.cap.next_at()
        period = 1.0 / self.cfg.setpoint_hz
        streaming = self.gate.last_command_age(now) < 2 * period
        return max(self.last_write, self.last_attempt) + (1.25 if streaming else 1.0) * period

    def setpoint_thread(self) -> None:
        period = 1.0 / self.cfg.setpoint_hz
        while not self.ctx.stop.is_set():
            try:
                self.setpoint_loop()
            except Exception as e:
                self.ctx.counters.error(self.log, "setpoints", e)
            now = time.monotonic()
            self.wake.wait(max(0.001, min(period, self.next_keepalive(now) - now)))
            self.wake.clear()

    # --- telemetry
    def publish_telemetry(self) -> None:
        now = time.monotonic()
        s = self.ap.snapshot()
        self.check_interruption(s, now)
        with self.lock:
            outcomes = list(self.outcomes)
            following = self.gate.following.value if self.gate.following else ""
            epoch, interruption = self.gate.epoch, self.gate.interruption
        self.telemetry_pub.put(Telemetry(
            header=new_header("flightlink", self.ctx.next_seq()), link=s.link, armed=s.armed, mode=s.mode,
            mode_number=s.mode_number, airborne=s.airborne, has_position=s.has_position,
            position_ned=list(s.position_ned), velocity_ned=list(s.velocity_ned), attitude=list(s.attitude),
            battery_voltage=s.battery_voltage, battery_remaining=s.battery_remaining,
            heartbeat_age=s.heartbeat_age(now), status_text=s.status_text, following=following,
            outcomes=outcomes, control_epoch=epoch, interruption=interruption))

    def details(self) -> dict[str, Any]:
        s = self.ap.snapshot()
        return {"link": s.link.value, "autopilot_system": s.system_id, "mode": s.mode, "armed": s.armed,
                "following": self.gate.following.value if self.gate.following else "", "busy": self.busy,
                "control": self.cfg.control.value, "mavlink": dict(self.ap.counters),
                "signing": bool(self.ap.signing_key),
                "control_epoch": self.gate.epoch, "interruption": self.gate.interruption,
                "foreign_mode": self.authority.foreign_mode,
                "commands_refused": {k.value: v for k, v in self.gate.refused.items()},
                **self.safety_details(),
                "cmd_to_mavlink_ms": self.latency.summary(), "setpoint_interval_ms": self.setpoint_rate.summary()}

    def safety_details(self) -> dict[str, Any]:
        params = self.ap.watched_params()
        return {"autopilot_params": params,
                "gcs_failsafe": safety.describe_failsafe(params, self.cfg.source_system),
                "fence": safety.describe_fence(params)}

    def stop(self) -> None:
        if self.rc_active:
            self.ap.release_rc()
        self.ap.close()


def setup(ctx: ServiceContext) -> None:
    cfg: FlightlinkConfig = ctx.cfg
    fl = Flightlink(ctx, cfg)
    ctx.on_stop(fl.stop)
    fl.ap.start()
    ctx.subscribe(Stream.COMMAND, fl.on_command)

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            fl.on_source_gone(CommandSource.ARBITER)

    # the arbiter is a service with a liveliness token (a console is a tool without one)
    alive = ctx.bus.session.liveliness().declare_subscriber(ctx.bus.keys.alive(CommandSource.ARBITER.value), on_alive)
    ctx.on_stop(alive.undeclare)
    ctx.status_details(fl.details)
    ctx.thread(lambda: fl.worker(fl.jobs), "actions")
    ctx.thread(lambda: fl.worker(fl.urgent_jobs), "urgent-actions")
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
    return run_service("flightlink", cfg, cfg.bus, setup)
