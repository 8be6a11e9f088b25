"""flightlink's MAVLink side: one pymavlink connection, kept alive and reconnected, as an `Autopilot`.

A reader thread owns all receiving; any thread may send (one lock). The vehicle's state is kept in a
`VehicleState` that the reader updates and others copy.

Signing: with a key (by default the one `omnirace autopilot signing` stored), every packet sent is signed and only
packets signed with that key are heard. The ground-station forward sends the autopilot's stream out; what the
ground station sends back reaches the autopilot only as one of flightlink's own Commands (`gcs_request`), through
the same gate as the operator's, and everything else it sends is dropped: its raw bytes would be unsigned (refused
by a signed autopilot anyway) and would bypass every rule flightlink applies. Its heartbeats are dropped too:
flightlink's own are the ground station the autopilot's GCS failsafe counts, and a forwarded one (a ground station
using the same system id 255) would keep that failsafe quiet after flightlink died.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from common.mavlink import ARM_DISARM_FORCE, CopterMode, MavResult, mavutil, signing_secret
from common.messages import Action, LinkState
from services.flightlink.envelope import track_home
from services.flightlink.gate import BurstLog
from services.flightlink.procedures import Cmd
from services.flightlink.safety import confirmed
from services.flightlink.vehicle import VehicleState, link_state

mavutil = mavutil()
mavlink = mavutil.mavlink
log = logging.getLogger("omnirace.flightlink.mavlink")

_CMD = {c: getattr(mavlink, f"MAV_CMD_{c.value}") for c in Cmd}
_CMD_BY_NUMBER = {v: k for k, v in _CMD.items()}
_ACK = {getattr(mavlink, f"MAV_RESULT_{a.value}"): a for a in MavResult}
_LANDED = {getattr(mavlink, f"MAV_LANDED_STATE_{n}"): n for n in ("ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING")}
# the streams flightlink asks for (ArduPilot sends none by default)
STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 10.0,  # mode and armed flag; ArduPilot honours this for HEARTBEAT too
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 10.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
}
POSITION_FRESH_S = 2.0
# ArduPilot answers a PARAM_REQUEST_READ in 0.03-0.1 s and echoes a PARAM_SET in 1-6 ms (SOURCES.md, 7-11)
PARAM_TIMEOUT_S = 0.5
PARAM_RETRIES = 1
# reconnects after a failed attempt: quick at first (a SITL restarting), then at most one a second (an endpoint that
# accepts and closes at once must not become a busy loop)
BACKOFF_S = (0.1, 0.25, 0.5, 1.0)


SIGNING_LINK_ID = 1  # our signing stream's link id (the autopilot tells streams apart by link, system, component)


def mode_name(number: int) -> str:
    """The mode a heartbeat's custom_mode names; one ArduCopter does not fly shows as its number."""
    mode = CopterMode.of_number(number)
    return mode.value if mode is not None else f"MODE_{number}"


def mode_number(name: str) -> int | None:
    """ArduCopter's custom_mode for a mode name, None if it flies no such mode."""
    try:
        return CopterMode(name.strip().upper()).number
    except ValueError:
        return None


def backoff_s(failures: int) -> float:
    """The wait before the next connection attempt after `failures` failed ones in a row (0: none)."""
    if failures <= 0:
        return 0.0
    return BACKOFF_S[min(failures, len(BACKOFF_S)) - 1]


def _param_name(raw: Any) -> str:
    text = raw if isinstance(raw, str) else bytes(raw).decode(errors="replace")
    return text.rstrip("\x00")


def split_link(link: str) -> tuple[str, dict[str, Any]]:
    """pymavlink's device string and options: a serial "/dev/ttyACM0,921600" carries its baud after a comma."""
    if link.startswith("tcp:"):
        return link, {"autoreconnect": False, "retries": 0}  # we reconnect ourselves, without pymavlink's sleeps
    if link.startswith(("udp:", "udpin:", "udpout:", "udpbcast:", "tcpin:")):
        return link, {}
    device, sep, baud = link.rpartition(",")
    if sep and baud.isdigit():
        return device, {"baud": int(baud)}
    return link, {}


@dataclass(frozen=True)
class GcsRequest:
    """A discrete request of a ground station, in flightlink's vocabulary."""

    action: Action
    mode: str = ""
    height: float = 0.0
    what: str = ""  # the MAVLink it came as, for the log


def gcs_request(m: Any, autopilot_system: int) -> GcsRequest | None:
    """The discrete request a ground station's packet carries, if flightlink knows it; None for anything else
    (set-points, RC overrides, parameters, missions, heartbeats, an unknown mode, another vehicle's: dropped). A
    forced disarm becomes a plain DISARM: flightlink never forces one, so in flight the autopilot refuses it."""
    kind = m.get_type()
    if getattr(m, "target_system", 0) not in (0, autopilot_system):
        return None
    if kind == "SET_MODE":
        mode = CopterMode.of_number(m.custom_mode)
        if not m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or mode is None:
            return None
        return GcsRequest(Action.SET_MODE, mode=mode.value, what=f"SET_MODE {mode}")
    if kind != "COMMAND_LONG":
        return None
    cmd = m.command
    if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        forced = " (forced)" if round(m.param2) == ARM_DISARM_FORCE else ""
        if m.param1 >= 0.5:
            return GcsRequest(Action.ARM, what=f"ARM{forced}")
        return GcsRequest(Action.DISARM, what=f"DISARM{forced}")
    if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
        return GcsRequest(Action.TAKEOFF, height=max(0.0, float(m.param7)), what="NAV_TAKEOFF")
    if cmd == mavlink.MAV_CMD_NAV_LAND:
        return GcsRequest(Action.LAND, what="NAV_LAND")
    if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return GcsRequest(Action.SET_MODE, mode=CopterMode.RTL.value, what="NAV_RETURN_TO_LAUNCH")
    if cmd == mavlink.MAV_CMD_DO_SET_MODE:
        mode = CopterMode.of_number(int(m.param2))
        if not int(m.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or mode is None:
            return None
        return GcsRequest(Action.SET_MODE, mode=mode.value, what=f"DO_SET_MODE {mode}")
    return None


class MavlinkAutopilot:
    """The connection to one autopilot. `start()` runs the reader; call `close()` to stop."""

    def __init__(self, link: str, *, source_system: int = 255, source_component: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
                 target_system: int = 0, link_timeout_s: float = 3.0, signing_key: str = "",
                 forward: str = "", on_connected: Callable[[], None] | None = None,
                 watch_params: tuple[str, ...] = (), accept_unsigned: bool = False,
                 on_gcs_request: Callable[[GcsRequest], None] | None = None):
        self.link = link
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system  # 0: the first autopilot heard
        self.link_timeout_s = link_timeout_s
        self.signing_key = signing_key
        # hear unsigned packets too while signing (the signing tool, which may find the autopilot still unsigned)
        self.accept_unsigned = accept_unsigned
        self.forward_spec = forward
        self.on_gcs_request = on_gcs_request  # None: what the ground station sends is dropped
        self._gcs_drops = BurstLog()
        self.on_connected = on_connected
        self.conn: Any = None
        self.forward: Any = None
        self.state = VehicleState()
        self._lock = threading.Lock()  # state
        self._send_lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._acks: dict[Cmd, tuple[float, MavResult]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = {"connects": 0, "received": 0, "sent": 0, "ignored_other_system": 0, "bad": 0,
                         "bad_signature": 0, "forwarded": 0, "gcs_dropped": 0, "gcs_requests": 0}
        self._signature_warned = False  # this connection's rejected signatures have been logged
        self.last_unsigned = -math.inf  # when the autopilot last sent an unsigned packet that was heard
        self._failures = 0  # connection attempts in a row that ended without an autopilot heartbeat
        self._failure_logged = ""  # the failure last logged: the same one again is not repeated
        self._session_heard = False  # the current session has heard an autopilot heartbeat
        # parameters: the last PARAM_VALUE heard per name (ArduPilot broadcasts one when a parameter changes)
        self.params: dict[str, float] = {}
        self._param_types: dict[str, int] = {}
        self._param_heard: dict[str, float] = {}
        self.watch_params = watch_params  # read at every connect
        self.params_ready = threading.Event()  # the connect's read of watch_params is done
        self.on_write: Callable[[str], None] | None = None  # called after each set-point write (for metrics)

    # --- connection
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mavlink-reader", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._close_conn()
        if self.forward is not None:
            with contextlib.suppress(Exception):
                self.forward.close()

    def _open(self) -> bool:
        device, kwargs = split_link(self.link)
        try:
            conn = mavutil.mavlink_connection(device, source_system=self.source_system,
                                              source_component=self.source_component, use_native=False, **kwargs)
        except Exception as e:
            self._failed(f"cannot open {self.link}: {e}")
            return False
        if self.link.startswith("tcp:"):
            # make a closed TCP session an exception here instead of pymavlink's print-and-spin
            def dropped() -> None:
                raise ConnectionError("TCP connection closed by the autopilot")

            conn.handle_eof = dropped
            conn.handle_disconnect = dropped
        self._apply_signing(conn)
        conn.mav.robust_parsing = True
        self._signature_warned = False
        self.conn = conn
        self.counters["connects"] += 1
        self._session_heard = False
        (log.debug if self._failures else log.info)("opened %s", self.link)
        if self.forward_spec and self.forward is None:
            try:
                self.forward = mavutil.mavlink_connection(self.forward_spec, source_system=self.source_system,
                                                          input=False, use_native=False)
            except Exception as e:
                log.warning("cannot open ground-station forwarding %s: %s", self.forward_spec, e)
        return True

    def _apply_signing(self, conn: Any) -> None:
        if self.signing_key:
            unsigned = (lambda _mav, _msg_id: True) if self.accept_unsigned else None
            conn.setup_signing(signing_secret(self.signing_key), sign_outgoing=True, link_id=SIGNING_LINK_ID,
                               allow_unsigned_callback=unsigned)
        else:
            conn.disable_signing()

    def use_signing(self, key: str, accept_unsigned: bool = False) -> None:
        """Sign with `key` from the next packet on ("" = unsigned), on this connection and the next ones."""
        with self._send_lock:
            self.signing_key = key
            self.accept_unsigned = accept_unsigned
            if self.conn is not None:
                self._apply_signing(self.conn)

    def _close_conn(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()

    def _failed(self, what: str) -> None:
        """One more attempt without an autopilot: logged when it differs from the last one logged."""
        self._failures += 1
        if what != self._failure_logged:
            log.warning("%s (retrying, at most once every %g s)", what, BACKOFF_S[-1])
            self._failure_logged = what
        else:
            log.debug("%s (attempt %d)", what, self._failures)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._update_link(time.monotonic())
            if self.conn is None:
                if self._stop.wait(backoff_s(self._failures)):
                    break
                if not self._open():
                    continue
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except Exception as e:  # the link dropped (EOF, reset, serial unplugged)
                if self._session_heard:
                    log.warning("link error on %s: %s", self.link, e)
                    self._failure_logged = ""
                else:
                    self._failed(f"{self.link} closed before any autopilot heartbeat: {e}")
                self._close_conn()
                continue
            if msg is not None:
                self._handle(msg, time.monotonic())
            self._forward_from_gcs()

    def _update_link(self, now: float) -> None:
        ls = link_state(self.state, now, self.link_timeout_s)
        with self._cond:
            if ls is not self.state.link:
                (log.info if ls is LinkState.CONNECTED else log.warning)("link %s", ls.value)
                self.state.link = ls
                self._cond.notify_all()
        if ls is LinkState.LOST and self.link.startswith("tcp:") and self.conn is not None \
                and now - self.state.last_heartbeat > 2 * self.link_timeout_s:
            # a TCP session that went silent without closing (a hung SITL): start a new one
            self._close_conn()

    def _forward_from_gcs(self) -> None:
        """What the ground station sent: a known discrete request goes to `on_gcs_request` (flightlink's gate),
        the rest is dropped and counted, one log line per burst."""
        if self.forward is None or self.conn is None:
            return
        try:
            m = self.forward.recv_msg()
        except Exception:
            return
        if m is None or m.get_type() == "BAD_DATA":
            return
        request = gcs_request(m, self.target()) if self.on_gcs_request is not None else None
        if request is None:
            self.counters["gcs_dropped"] += 1
            unlogged = self._gcs_drops.note("dropped", time.monotonic())
            if unlogged is not None:
                more = f" ({unlogged} more since the last such line)" if unlogged else ""
                why = "not a request flightlink takes" if self.on_gcs_request is not None else \
                    "ground-station commands are off (--gcs-commands)"
                log.warning("ground station %s from system %d dropped: %s%s", m.get_type(), m.get_srcSystem(),
                            why, more)
            return
        self.counters["gcs_requests"] += 1
        log.info("ground station system %d asks %s", m.get_srcSystem(), request.what)
        self.on_gcs_request(request)

    # --- receive
    def _handle(self, m: Any, now: float) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA":
            if "signature" in str(getattr(m, "reason", "")).lower():
                self._bad_signature()
            else:
                self.counters["bad"] += 1
            return
        src = m.get_srcSystem()
        if kind == "HEARTBEAT" and self.target_system == 0 and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID \
                and m.type != mavlink.MAV_TYPE_GCS:
            self.target_system = src
            log.info("autopilot is system %d", src)
        if src != self.target_system:
            self.counters["ignored_other_system"] += 1
            return
        self.counters["received"] += 1
        if not m.get_signed():
            with self._cond:
                self.last_unsigned = now
        if self.forward is not None:
            with contextlib.suppress(Exception):
                self.forward.write(m.get_msgbuf())
                self.counters["forwarded"] += 1
        with self._cond:
            s = self.state
            if kind == "HEARTBEAT":
                if m.get_srcComponent() != mavlink.MAV_COMP_ID_AUTOPILOT1:
                    return
                # a new session (a TCP reconnect) may be another autopilot or a restarted one, however quick
                first = not self._session_heard or s.last_heartbeat == -math.inf \
                    or now - s.last_heartbeat > self.link_timeout_s
                if not self._session_heard:
                    self._session_heard = True
                    self._failures = 0
                    if self._failure_logged:
                        log.info("autopilot heard on %s again", self.link)
                    self._failure_logged = ""
                s.last_heartbeat = now
                s.system_id = src
                s.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                s.mode_number = m.custom_mode
                s.mode = mode_name(m.custom_mode)
                if first:
                    s.connected_at = now
                s.link = link_state(s, now, self.link_timeout_s)
                if first:
                    self.params_ready.clear()
                    threading.Thread(target=self._on_first_heartbeat, daemon=True).start()
            elif kind == "LOCAL_POSITION_NED":
                s.position_ned = [m.x, m.y, m.z]
                s.position_time = m.time_boot_ms / 1000.0
                s.velocity_ned = [m.vx, m.vy, m.vz]
                s.last_position = now
                s.has_position = True
            elif kind == "GLOBAL_POSITION_INT":
                s.relative_alt = m.relative_alt / 1000.0
                if now - s.last_position > POSITION_FRESH_S:
                    s.velocity_ned = [m.vx / 100.0, m.vy / 100.0, m.vz / 100.0]
            elif kind == "ATTITUDE":
                s.attitude = [m.roll, m.pitch, m.yaw]
            elif kind == "SYS_STATUS":
                s.battery_voltage = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else 0.0
                s.battery_remaining = m.battery_remaining
            elif kind == "EXTENDED_SYS_STATE":
                s.landed_state = _LANDED.get(m.landed_state, "")
                s.last_landed_state = now
            elif kind == "EKF_STATUS_REPORT":
                good = bool(m.flags & mavlink.EKF_POS_HORIZ_ABS) and not m.flags & mavlink.EKF_CONST_POS_MODE
                s.has_position = good or now - s.last_position <= POSITION_FRESH_S
            elif kind == "STATUSTEXT":
                text = m.text if isinstance(m.text, str) else bytes(m.text).decode(errors="replace")
                text = text.rstrip("\x00")
                s.status_text = text
                s.texts.append((now, text))
                log.info("autopilot: %s", text)
            elif kind == "PARAM_VALUE":
                name = _param_name(m.param_id)
                old = self.params.get(name)
                if name in self.watch_params and old is not None and old != m.param_value:
                    log.warning("autopilot parameter %s changed: %g -> %g", name, old, m.param_value)
                self.params[name] = float(m.param_value)
                self._param_types[name] = m.param_type
                self._param_heard[name] = now
            elif kind == "COMMAND_ACK":
                if m.target_system not in (0, self.source_system):
                    return
                cmd = _CMD_BY_NUMBER.get(m.command)
                ack = _ACK.get(m.result)
                if cmd is not None and ack is not None:
                    self._acks[cmd] = (now, ack)
            if now - s.last_position > POSITION_FRESH_S and kind == "LOCAL_POSITION_NED":
                s.has_position = False
            track_home(s)
            self._cond.notify_all()

    def _bad_signature(self) -> None:
        self.counters["bad_signature"] += 1
        if not self._signature_warned:
            self._signature_warned = True
            log.warning("packets on %s are unsigned or signed with another key and are ignored: the autopilot has "
                        "not this key (run `omnirace autopilot signing` over a trusted link) or someone else is "
                        "talking on the link", self.link)

    def _on_first_heartbeat(self) -> None:
        """A new link (or the autopilot came back): ask for the streams, which ArduPilot does not send unasked."""
        if not self.signing_key:
            # said for the simulated copter too: nothing it reports sets it apart from a real one
            log.warning("MAVLink on %s is unsigned: anything that can reach the link can command the vehicle "
                        "(run `omnirace autopilot signing` over a trusted link)", self.link)
        for msg_id, hz in STREAMS_HZ.items():
            self.send_command_number(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 1e6 / hz, 0, 0, 0, 0, 0))
        if self.on_connected is not None:
            self.on_connected()
        if self.watch_params:
            with self._cond:
                for name in self.watch_params:  # a new link may be another autopilot, or one restarted
                    self.params.pop(name, None)
            got = self.read_params(self.watch_params)
            log.info("autopilot parameters: %s",
                     " ".join(f"{n}={'?' if v is None else f'{v:g}'}" for n, v in got.items()))
        self.params_ready.set()

    # --- parameters
    def _wait_param(self, name: str, sent_at: float, deadline: float, want: float | None = None) -> float | None:
        """The value of the first PARAM_VALUE of `name` heard after `sent_at` (equal to `want` if given)."""
        with self._cond:
            while True:
                if self._param_heard.get(name, -math.inf) >= sent_at:
                    value = self.params[name]
                    if want is None or confirmed(want, value):
                        return value
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return self.params[name] if self._param_heard.get(name, -math.inf) >= sent_at else None
                self._cond.wait(left)

    def read_params(self, names: tuple[str, ...], timeout: float = PARAM_TIMEOUT_S,
                    retries: int = PARAM_RETRIES) -> dict[str, float | None]:
        """Read parameters by name (all requested at once; the unanswered asked again); None = no answer."""
        got: dict[str, float | None] = dict.fromkeys(names)
        for _ in range(1 + retries):
            missing = [n for n in names if got[n] is None]
            if not missing:
                break
            sent = time.monotonic()
            for name in missing:
                self._write(lambda mav, n=name: mav.param_request_read_send(
                    self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, n.encode(), -1))
            deadline = sent + timeout
            for name in missing:
                got[name] = self._wait_param(name, sent, deadline)
        return got

    def read_param(self, name: str, timeout: float = PARAM_TIMEOUT_S, retries: int = PARAM_RETRIES) -> float | None:
        return self.read_params((name,), timeout, retries)[name]

    def write_param(self, name: str, value: float, timeout: float = PARAM_TIMEOUT_S,
                    retries: int = PARAM_RETRIES) -> float | None:
        """PARAM_SET, then the autopilot's PARAM_VALUE echo: the value it now holds (compare it with `value`:
        an out-of-range value comes back changed or unchanged), None if nothing came back. Sent again only
        when no echo came: a different value is the autopilot's answer."""
        kind = self._param_types.get(name, mavlink.MAV_PARAM_TYPE_REAL32)
        echoed: float | None = None
        for _ in range(1 + retries):
            sent = time.monotonic()
            self._write(lambda mav: mav.param_set_send(self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(),
                                                       value, kind))
            echoed = self._wait_param(name, sent, sent + timeout, want=value)
            if echoed is not None:
                break
        return echoed

    def wait_params(self, timeout: float) -> bool:
        """Wait for the connect's read of the watched parameters (True: done)."""
        return self.params_ready.wait(timeout)

    def watched_params(self) -> dict[str, float | None]:
        """The watched parameters as last heard (None: not answered since this link came up)."""
        with self._lock:
            return {name: self.params.get(name) for name in self.watch_params}

    # --- send
    def _write(self, fn: Callable[[Any], None], what: str = "") -> bool:
        with self._send_lock:
            conn = self.conn
            if conn is None:
                return False
            try:
                fn(conn.mav)
            except Exception as e:
                log.debug("send failed: %s", e)
                return False
            self.counters["sent"] += 1
        if what and self.on_write is not None:
            self.on_write(what)
        return True

    def send_message(self, fn: Callable[[Any], None]) -> bool:
        """Send what `fn` writes with the connection's pymavlink encoder (a message with no helper of its own)."""
        return self._write(fn)

    def heard_unsigned_since(self, since: float, timeout: float) -> bool:
        """True once an unsigned packet from the autopilot is heard after `since` (monotonic), within `timeout`."""
        return self.wait_until(lambda _s: self.last_unsigned >= since, timeout)

    def target(self) -> int:
        return self.target_system or 1

    def send_heartbeat(self) -> None:
        self._write(lambda mav: mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   mavlink.MAV_STATE_ACTIVE))

    def send_command_number(self, number: int, params: tuple[float, ...]) -> float:
        sent = time.monotonic()
        self._write(lambda mav: mav.command_long_send(self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, number, 0,
                                                      *params))
        return sent

    def send_velocity(self, forward: float, right: float, down: float, yaw_rate: float) -> bool:
        mask = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        return self._write(lambda mav: mav.set_position_target_local_ned_send(
            0, self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, mavlink.MAV_FRAME_BODY_OFFSET_NED, mask,
            0, 0, 0, forward, right, down, 0, 0, 0, 0, yaw_rate), "velocity")

    def send_rc(self, roll: int, pitch: int, throttle: int, yaw: int) -> bool:
        ignore = 65535  # UINT16_MAX: leave this channel as it is
        return self._write(lambda mav: mav.rc_channels_override_send(
            self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, roll, pitch, throttle, yaw, ignore, ignore, ignore,
            ignore), "rc")

    def release_rc(self) -> bool:
        return self._write(lambda mav: mav.rc_channels_override_send(
            self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, 0, 0, 0, 0, 0, 0, 0, 0))

    def send_attitude(self, q: list[float], thrust: float) -> bool:
        mask = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
        return self._write(lambda mav: mav.set_attitude_target_send(
            0, self.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, mask, q, 0, 0, 0, thrust), "attitude")

    # --- Autopilot protocol
    def send_command(self, cmd: Cmd, params: tuple[float, ...]) -> float:
        return self.send_command_number(_CMD[cmd], params)

    def mode_number(self, name: str) -> int | None:
        return mode_number(name)

    def wait_ack(self, cmd: Cmd, sent_at: float, timeout: float) -> MavResult | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                got = self._acks.get(cmd)
                if got is not None and got[0] >= sent_at:
                    return got[1]
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return None
                self._cond.wait(left)

    def wait_until(self, predicate: Callable[[VehicleState], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self.state):
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return False
                self._cond.wait(left)
            return True

    def snapshot(self) -> VehicleState:
        with self._lock:
            return self.state.copy()
