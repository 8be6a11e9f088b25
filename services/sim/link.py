"""The simulated ArduCopter's MAVLink side: transports (TCP server, UDP) and packets <-> `Copter` calls.

Thin on purpose: every decision is in `services.sim.core`; this module only maps MAVLink enums onto the
vocabulary the core shares with flightlink (`common.mavlink`: results, modes and their numbers) and the
core's own (landed states, severities, parameter types), answers the parameter protocol from the copter's
parameters, tells the copter when MAV_GCS_SYSID is heard (the GCS failsafe), and schedules the streams a client
asked for with MAV_CMD_SET_MESSAGE_INTERVAL (plus FENCE_STATUS, unasked, at a breach).
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import socket
import time
from dataclasses import dataclass
from typing import Any, Protocol

from common.autopilot import FenceType
from common.mavlink import (
    ARM_DISARM_FORCE,
    CopterMode,
    MavResult,
    mavutil,
    parse_endpoint,
    signing_secret,
    signing_timestamp,
)
from common.stats import RateMeter
from services.sim.core import PARAM_TYPES, Copter, Landed, ParamType, Severity

mavlink = mavutil().mavlink
log = logging.getLogger("omnirace.sim.link")

DEFAULT_SYSTEM_ID = 1  # ArduPilot's MAV_SYSID default
DEFAULT_CHANNEL = 1  # a radio's, not the trusted USB port's 0 (see SimEndpoint.channel)
DEFAULT_HOME = (-35.363261, 149.165230, 584.0)  # SITL's default location: latitude, longitude, altitude (m)
MAX_DATAGRAM = 65535
PARAM_INDEX_NONE = 65535  # ArduPilot's param_index in a PARAM_VALUE answering a read by name or a set


# ---------------------------------------------------------------------------------------------------------
# Transports


class Transport(Protocol):
    def poll(self, timeout: float) -> bytes:
        """Bytes received within `timeout` seconds (possibly none)."""

    def send(self, data: bytes) -> None: ...

    @property
    def connected(self) -> bool: ...

    def close(self) -> None: ...


class TcpServer:
    """Listens like SITL's serial0: one client at a time; a new one is accepted after the old one leaves."""

    def __init__(self, host: str, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(1)
        self.client: socket.socket | None = None
        self.on_connect: Any = None

    @property
    def connected(self) -> bool:
        return self.client is not None

    def poll(self, timeout: float) -> bytes:
        watched = [self.sock] + ([self.client] if self.client else [])
        ready, _, _ = select.select(watched, [], [], max(0.0, timeout))
        data = b""
        # the current client first: when it has just left and a new one knocks in the same round, the new one
        # must find the place free (a restarted flightlink reconnecting), not be refused as a second client
        if self.client is not None and self.client in ready:
            try:
                data = self.client.recv(65536)
            except OSError:
                data = b""
            if not data:
                self._drop()
        if self.sock in ready:
            conn, addr = self.sock.accept()
            if self.client is None:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.client = conn
                log.info("client connected from %s:%d", *addr)
                if self.on_connect:
                    self.on_connect()
            else:
                log.warning("refusing a second client from %s:%d (one at a time)", *addr)
                conn.close()
        return data

    def _drop(self) -> None:
        if self.client is not None:
            log.info("client disconnected")
            with contextlib.suppress(OSError):
                self.client.close()
        self.client = None

    def send(self, data: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.sendall(data)
        except OSError:
            self._drop()

    def close(self) -> None:
        self._drop()
        self.sock.close()


class Udp:
    """udpin: listen and answer whoever spoke last; udpout: send to a fixed address (SITL's 14550 style)."""

    def __init__(self, kind: str, host: str, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.listening = kind == "udpin"
        self.last_sender: tuple[str, int] | None = None
        if self.listening:
            self.sock.bind((host, port))
            self.peer: tuple[str, int] | None = None
        else:
            self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
            self.peer = (host, port)

    def adopt_sender(self) -> None:
        """Answer whoever sent the last datagram that held an accepted packet (not any sender: an injected,
        rejected packet must not redirect the stream)."""
        if self.listening and self.last_sender is not None:
            self.peer = self.last_sender

    @property
    def connected(self) -> bool:
        return self.peer is not None

    def poll(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not ready:
            return b""
        try:
            data, addr = self.sock.recvfrom(MAX_DATAGRAM)
        except OSError:
            return b""
        self.last_sender = addr
        return data

    def send(self, data: bytes) -> None:
        if self.peer is not None:
            with contextlib.suppress(OSError):
                self.sock.sendto(data, self.peer)

    def close(self) -> None:
        self.sock.close()


def open_transport(spec: str) -> TcpServer | Udp:
    kind, host, port = parse_endpoint(spec)
    if kind == "tcp":
        return TcpServer(host, port)
    return Udp(kind, host, port)


# ---------------------------------------------------------------------------------------------------------
# The endpoint


class _Writer:
    def __init__(self, transport: Transport):
        self.transport = transport
        self.bytes = 0

    def write(self, data: bytes) -> None:
        self.bytes += len(data)
        self.transport.send(bytes(data))


@dataclass
class LinkStats:
    setpoints: int = 0  # SET_POSITION_TARGET / SET_ATTITUDE_TARGET / RC override packets obeyed
    received: int = 0
    sent: int = 0
    bad: int = 0
    rejected_signature: int = 0
    ignored_other_target: int = 0
    ignored_rc_from: int = 0


_RESULT = {r: getattr(mavlink, f"MAV_RESULT_{r.value}") for r in MavResult}
_LANDED = {s: getattr(mavlink, f"MAV_LANDED_STATE_{s.value}") for s in Landed}
_SEVERITY = {s: getattr(mavlink, f"MAV_SEVERITY_{s.value}") for s in Severity}
_PARAM_TYPE = {t: getattr(mavlink, f"MAV_PARAM_TYPE_{t.value}") for t in ParamType}
_FENCE_BREACH = {FenceType.ALT_MAX: mavlink.FENCE_BREACH_MAXALT, FenceType.CIRCLE: mavlink.FENCE_BREACH_BOUNDARY}
_EKF_GOOD = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT | mavlink.EKF_POS_HORIZ_REL
             | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS | mavlink.EKF_PRED_POS_HORIZ_REL
             | mavlink.EKF_PRED_POS_HORIZ_ABS)
_EKF_CONST_POS = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
                  | mavlink.EKF_POS_VERT_ABS | mavlink.EKF_CONST_POS_MODE)
_POS_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VEL_IGNORED = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD)
_LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
            | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink.MAV_SYS_STATUS_AHRS)
EARTH_RADIUS = 6378137.0


def quaternion_to_euler(q: list[float]) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


class SimEndpoint:
    """One copter behind one transport. `tick(now)` steps the copter and sends what is due. A copter with more
    links (SITL's serial0 and serial1) has one endpoint per link, joined with `join`."""

    def __init__(self, copter: Copter, transport: Transport, *, system_id: int = DEFAULT_SYSTEM_ID,
                 signing_key: str = "", channel: int = DEFAULT_CHANNEL,
                 home: tuple[float, float, float] = DEFAULT_HOME):
        self.copter = copter
        self.transport = transport
        self.system_id = system_id
        self.channel = channel  # ArduPilot's MAVLINK_COMM_n: 0 is SERIAL0 (USB; SITL's tcp:5760), trusted
        self.home = home
        self.writer = _Writer(transport)
        self.mav = mavlink.MAVLink(self.writer, srcSystem=system_id, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        self.group: list[SimEndpoint] = [self]  # every endpoint of this copter (one key, texts to all)
        if signing_key:
            self.start_signing(signing_secret(signing_key), signing_timestamp())
        self.stats = LinkStats()
        self.setpoint_rate = RateMeter(window_s=10.0)
        self.boot = time.monotonic()
        self.intervals: dict[int, float] = {}
        self._due: dict[int, float] = {}
        self._fence_breaches_sent = copter.fence_breach_count
        self.reset_streams()
        if isinstance(transport, TcpServer):
            transport.on_connect = self.reset_streams

    def join(self, other: SimEndpoint) -> None:
        """`other` is another link of the same copter: they share the signing key and the status texts."""
        group = self.group + [e for e in other.group if e not in self.group]
        for endpoint in group:
            endpoint.group = group
        if self.signing:
            other.start_signing(self.mav.signing.secret_key, self.mav.signing.timestamp)

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def start_signing(self, secret: bytes, timestamp: int) -> None:
        """Sign every packet from now on and check every one received, as ArduPilot does once it has a key."""
        s = self.mav.signing
        s.secret_key = secret
        s.sign_outgoing = True
        s.link_id = self.channel
        s.timestamp = max(timestamp, s.timestamp)
        s.stream_timestamps = {}
        s.allow_unsigned_callback = self._accept_unsigned

    def stop_signing(self) -> None:
        s = self.mav.signing
        s.secret_key = None
        s.sign_outgoing = False
        s.allow_unsigned_callback = None

    def _accept_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """ArduPilot's accept_unsigned_callback: channel 0 takes anything (it is assumed to be USB); the other
        channels take only what a radio itself sends."""
        return self.channel == 0 or msg_id in (mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO)

    def _setup_signing(self, m: Any) -> None:
        """SETUP_SIGNING as ArduPilot handles it: no ACK either way; refused while armed; a zero key clears."""
        if not self.copter.may_setup_signing():
            return
        key = bytes(m.secret_key)
        clear = not any(key) and m.initial_timestamp == 0
        for endpoint in self.group:  # ArduPilot keeps one key for all its links
            if clear:
                endpoint.stop_signing()
            else:
                endpoint.start_signing(key, m.initial_timestamp)
        log.info("signing cleared" if clear else "signing set up: every packet on every link is signed from now on")

    def reset_streams(self) -> None:
        """ArduPilot sends only its 1 Hz heartbeat until a client asks for streams."""
        self.intervals = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0}
        self._due = {}

    @property
    def gcs_sysid(self) -> int:
        """MAV_GCS_SYSID: the ground station whose heartbeats keep the GCS failsafe off and whose RC overrides
        are obeyed."""
        return round(self.copter.param("MAV_GCS_SYSID"))

    def time_boot_ms(self) -> int:
        # the time of the physics step the state comes from, as ArduPilot stamps a sample by when it was taken:
        # stamped when sent instead, a late send under load would date an old position late
        return int(max(0.0, self.copter.now - self.boot) * 1000) & 0xFFFFFFFF

    # --- receive
    def feed(self, data: bytes) -> None:
        if not data:
            return
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError as e:
            self._bad(str(e))
            return
        adopt = getattr(self.transport, "adopt_sender", None)
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self._bad(getattr(m, "reason", "bad data"))
                continue
            if adopt is not None:
                adopt()
            self.stats.received += 1
            try:
                self.handle(m)
            except Exception as e:  # a malformed field must not stop the simulator
                log.warning("error handling %s: %s", m.get_type(), e)

    def _bad(self, reason: str) -> None:
        if "signature" in reason.lower():
            self.stats.rejected_signature += 1
            if self.stats.rejected_signature in (1, 10, 100) or self.stats.rejected_signature % 1000 == 0:
                log.warning("rejected %d unsigned or badly signed packet(s)", self.stats.rejected_signature)
        else:
            self.stats.bad += 1

    def _for_me(self, m: Any) -> bool:
        target = getattr(m, "target_system", 0)
        if target not in (0, self.system_id):
            self.stats.ignored_other_target += 1
            return False
        return True

    def _setpoint_arrived(self) -> None:
        self.setpoint_rate.tick()
        self.stats.setpoints += 1

    def setpoint_summary(self) -> dict[str, float]:
        """Intervals between the set-point packets received over the last 10 s (ms), and their rate."""
        s = self.setpoint_rate.summary()
        if not s["n"]:
            return {"n": 0}
        return {"n": s["n"], "rate_hz": s["rate_hz"], "median_ms": s["median"], "p99_ms": s["p99"],
                "max_ms": s["max"], "std_ms": s["std"]}

    def handle(self, m: Any) -> None:
        kind = m.get_type()
        c = self.copter
        if kind == "COMMAND_LONG":
            if self._for_me(m):
                self._command(m)
        elif kind == "SETUP_SIGNING":
            if self._for_me(m):
                self._setup_signing(m)
        elif kind == "SET_MODE":
            if m.target_system == self.system_id:
                # legacy message: no COMMAND_ACK, only the status text on failure
                c.set_mode(CopterMode.of_number(m.custom_mode), m.custom_mode)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(m):
                self._setpoint_arrived()
                self._position_target(m)
        elif kind == "SET_ATTITUDE_TARGET":
            if self._for_me(m):
                self._setpoint_arrived()
                roll, pitch, yaw = quaternion_to_euler(list(m.q))
                c.set_attitude(roll, pitch, yaw, m.thrust)
        elif kind == "HEARTBEAT":
            if m.get_srcSystem() == self.gcs_sysid:
                c.gcs_seen()
        elif kind == "MANUAL_CONTROL":
            # not flown here, but ArduCopter counts it as the ground station being alive
            if self._for_me(m) and m.get_srcSystem() == self.gcs_sysid:
                c.gcs_seen()
        elif kind in ("PARAM_REQUEST_READ", "PARAM_SET", "PARAM_REQUEST_LIST"):
            if self._for_me(m):
                self._param(m)
        elif kind == "RC_CHANNELS_OVERRIDE":
            if not self._for_me(m):
                return
            if m.get_srcSystem() != self.gcs_sysid:
                self.stats.ignored_rc_from += 1  # ArduCopter takes overrides from MAV_GCS_SYSID only
                return
            self._setpoint_arrived()
            raw = [m.chan1_raw, m.chan2_raw, m.chan3_raw, m.chan4_raw, m.chan5_raw, m.chan6_raw, m.chan7_raw,
                   m.chan8_raw]
            c.override_rc([None if v == 65535 else v for v in raw])

    def _param(self, m: Any) -> None:
        """The parameter protocol as ArduPilot answers it: a read (by name, or by index when param_index is not
        -1) or a set gets one PARAM_VALUE, a list gets every parameter; an unknown name gets no answer."""
        c = self.copter
        names = list(c.parameters)
        kind = m.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for i, name in enumerate(names):
                self._param_value(name, i)
            return
        if kind == "PARAM_REQUEST_READ" and m.param_index >= 0:
            if m.param_index < len(names):
                self._param_value(names[m.param_index], m.param_index)
            return
        name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
        if name not in c.parameters:
            return
        if kind == "PARAM_SET" and c.set_param(name, m.param_value) is None:
            return
        self._param_value(name, PARAM_INDEX_NONE)

    def _param_value(self, name: str, index: int) -> None:
        self.mav.param_value_send(name.encode(), self.copter.param(name), _PARAM_TYPE[PARAM_TYPES[name]],
                                  len(self.copter.parameters), index)

    def _command(self, m: Any) -> None:
        c = self.copter
        cmd = m.command
        result = MavResult.UNSUPPORTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = round(m.param2) == ARM_DISARM_FORCE
            result = c.arm(force) if m.param1 >= 0.5 else c.disarm(force)
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            result = c.takeoff(m.param7)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if int(m.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                number = int(m.param2)
                result = c.set_mode(CopterMode.of_number(number), number)
            else:
                result = MavResult.FAILED
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            result = c.set_mode(CopterMode.LAND, CopterMode.LAND.number)
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = c.set_mode(CopterMode.RTL, CopterMode.RTL.number)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(m.param1), m.param2)
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result = MavResult.ACCEPTED if self._send_one(int(m.param1)) else MavResult.FAILED
        elif cmd == mavlink.MAV_CMD_DO_SEND_BANNER:
            self._banner()
            result = MavResult.ACCEPTED
        self._flush_texts()  # like ArduPilot: the reason first, then the ACK
        self.mav.command_ack_send(cmd, _RESULT[result], 0, 0, m.get_srcSystem(), m.get_srcComponent())

    def _set_interval(self, msg_id: int, interval_us: float) -> MavResult:
        if msg_id not in self._senders():
            return MavResult.FAILED
        if interval_us < 0:
            self.intervals.pop(msg_id, None)
        elif interval_us == 0:
            if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self.intervals[msg_id] = 1.0
            else:
                self.intervals.pop(msg_id, None)
        else:
            self.intervals[msg_id] = interval_us / 1e6
        self._due.pop(msg_id, None)
        return MavResult.ACCEPTED

    def _position_target(self, m: Any) -> None:
        mask = m.type_mask
        if mask & _VEL_IGNORED == _VEL_IGNORED or mask & _POS_IGNORED != _POS_IGNORED:
            return  # position targets are not simulated
        yaw_rate = None if mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE else m.yaw_rate
        if m.coordinate_frame in _BODY_FRAMES:
            self.copter.set_velocity(m.vx, m.vy, m.vz, yaw_rate, body=True)
        elif m.coordinate_frame in _LOCAL_FRAMES:
            self.copter.set_velocity(m.vx, m.vy, m.vz, yaw_rate)

    # --- send
    def _senders(self) -> dict[int, Any]:
        return {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_RC_CHANNELS: self._rc_channels,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target_out,
            mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._ekf_status,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    def _send_one(self, msg_id: int) -> bool:
        fn = self._senders().get(msg_id)
        if fn is None:
            return False
        fn()
        return True

    def tick(self, now_mono: float) -> None:
        self.copter.step(now_mono)
        if self.copter.fence_breach_count != self._fence_breaches_sent:
            self._fence_breaches_sent = self.copter.fence_breach_count
            if self.transport.connected:
                self._fence_status()  # unasked, ahead of the breach's texts, as ArduPilot sends it
        self._flush_texts()
        if not self.transport.connected:
            return
        senders = self._senders()
        for msg_id, period in list(self.intervals.items()):
            due = self._due.get(msg_id, now_mono)
            if now_mono + 1e-4 >= due:
                senders[msg_id]()
                nxt = due + period
                self._due[msg_id] = nxt if nxt > now_mono else now_mono + period

    def _flush_texts(self) -> None:
        """The copter's status texts, to every link (as ArduPilot sends them)."""
        for t in self.copter.drain_texts():
            log.info("statustext: %s", t.text)
            for endpoint in self.group:
                if endpoint.transport.connected:
                    endpoint.mav.statustext_send(_SEVERITY[t.severity], t.text.encode()[:50])

    def _banner(self) -> None:
        self.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"ArduCopter V4.7.0 (OmniRace sim)")
        self.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, b"Frame: QUAD/PLUS")

    def _heartbeat(self) -> None:
        c = self.copter
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        self.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
                                c.mode.number, status)

    def _sys_status(self) -> None:
        volts, remaining = self.copter.battery()
        health = _SENSORS | (mavlink.MAV_SYS_STATUS_PREARM_CHECK if self.copter.has_position else 0)
        self.mav.sys_status_send(_SENSORS | mavlink.MAV_SYS_STATUS_PREARM_CHECK, _SENSORS, health, 100,
                                 int(volts * 1000), 0, remaining, 0, 0, 0, 0, 0, 0)

    def _attitude(self) -> None:
        c = self.copter
        self.mav.attitude_send(self.time_boot_ms(), c.roll, c.pitch, c.yaw, 0.0, 0.0, c.yaw_rate)

    def _local_position(self) -> None:
        c = self.copter
        if not c.has_position:
            return  # ArduPilot sends none before the EKF has an origin and uses GPS
        self.mav.local_position_ned_send(self.time_boot_ms(), *c.pos, *c.vel)

    def _global_position(self) -> None:
        c = self.copter
        lat0, lon0, alt0 = self.home
        lat = lat0 + math.degrees(c.pos[0] / EARTH_RADIUS)
        lon = lon0 + math.degrees(c.pos[1] / (EARTH_RADIUS * math.cos(math.radians(lat0))))
        hdg = round(math.degrees(c.yaw) % 360 * 100) % 36000
        self.mav.global_position_int_send(self.time_boot_ms(), round(lat * 1e7), round(lon * 1e7),
                                          round((alt0 + c.altitude) * 1000), round(c.altitude * 1000),
                                          round(c.vel[0] * 100), round(c.vel[1] * 100), round(c.vel[2] * 100), hdg)

    def _extended_sys_state(self) -> None:
        self.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, _LANDED[self.copter.landed_state])

    def _rc_channels(self) -> None:
        ch = self.copter.rc_channels()
        self.mav.rc_channels_send(self.time_boot_ms(), len(ch), *ch, *([65535] * (18 - len(ch))), 255)

    def _position_target_out(self) -> None:
        c = self.copter
        if c.mode is not CopterMode.GUIDED:
            return  # ArduCopter reports its position target only in GUIDED
        vt = c.velocity_target
        flown = c.velocity_flown  # after avoidance has slowed it near a fence
        fresh = vt is not None and flown is not None and c.now - vt.time <= c.params.guid_timeout_s
        vn, ve, vd = flown if fresh and flown else (0.0, 0.0, 0.0)
        yr = (vt.yaw_rate or 0.0) if fresh and vt else 0.0
        mask = _POS_IGNORED | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE \
            | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        self.mav.position_target_local_ned_send(self.time_boot_ms(), mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                0, 0, 0, vn, ve, vd, 0, 0, 0, 0, yr)

    def _fence_status(self) -> None:
        c = self.copter
        kind = _FENCE_BREACH.get(c.fence_breach_type, mavlink.FENCE_BREACH_NONE)
        breach_ms = int((c.fence_breach_time - c.start) * 1000) & 0xFFFFFFFF
        self.mav.fence_status_send(int(bool(c.fence_breached)), c.fence_breach_count & 0xFFFF, kind, breach_ms,
                                   mavlink.FENCE_MITIGATE_NONE)

    def _ekf_status(self) -> None:
        flags = _EKF_GOOD if self.copter.has_position else _EKF_CONST_POS
        self.mav.ekf_status_report_send(flags, 0.1, 0.1, 0.1, 0.1, 0.0)

    def _autopilot_version(self) -> None:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
        self.mav.autopilot_version_send(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)
