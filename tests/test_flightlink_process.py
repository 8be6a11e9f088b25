"""flightlink and the simulated ArduCopter as real processes: Command over Zenoh, real MAVLink bytes between
flightlink and the sim, Telemetry back. Expected motion is derived from the real SITL recordings."""

from __future__ import annotations

import csv
import json
import math
import random
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from common import autopilot
from common.bus import Bus
from common.mavlink import CopterMode, mavutil
from common.messages import (
    Action,
    Command,
    CommandSource,
    LinkState,
    Outcome,
    ServiceStatus,
    Setpoint,
    Telemetry,
    decode,
)
from services.flightlink.console import Console
from tests.support import REPO, Mesh

mavutil = mavutil()


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Pilot(Console):
    """A test's console on the product's own Console: keeps every Telemetry, and its helpers assert."""

    def __init__(self, bus: Bus, source: CommandSource = CommandSource.CONSOLE):
        self.history: list[Telemetry] = []
        super().__init__(bus, source)

    def _on_telemetry(self, t: Telemetry) -> None:
        with self.changed:
            self.history.append(t)
        super()._on_telemetry(t)

    @property
    def tele(self) -> Telemetry | None:
        return self.telemetry

    @property
    def cond(self) -> threading.Condition:
        return self.changed

    def command(self, action: Action = Action.NONE, command_id: int = 0, **kw) -> Command:
        return super().command(action, command_id, **kw)

    def do(self, action: Action, timeout: float = 20.0, **kw) -> Outcome:
        """Send a discrete action at 20 Hz until its outcome shows in Telemetry. The test's operator acts:
        it consents to flightlink's current control epoch first."""
        self.consent()
        cid = random.randrange(1, 2**31)
        cmd = self.command(action, cid, **kw)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pub.put(self.fresh(cmd))
            with self.cond:
                self.cond.wait(0.05)
                t = self.tele
            for o in t.outcomes if t else []:
                if o.command_id == cid and o.source is self.source:
                    return o
        raise AssertionError(f"no outcome for {action.value}; last telemetry {self.tele}")

    def stream(self, sp: Setpoint, duration: float) -> None:
        """Continuous set-points at 20 Hz (the send rate is the point here, not a synchronisation)."""
        end = time.monotonic() + duration
        while time.monotonic() < end:
            self.pub.put(self.command(setpoint=sp))
            time.sleep(0.05)

    def keep_streaming(self, sp: Setpoint | None = None) -> Callable[[], None]:
        """Stream `sp` (default zero) at 20 Hz in the background, as the arbiter does; returns the stop."""
        done = threading.Event()

        def run() -> None:
            while not done.is_set():
                self.pub.put(self.command(setpoint=sp or Setpoint()))
                done.wait(0.05)

        th = threading.Thread(target=run, daemon=True)
        th.start()

        def stop() -> None:
            done.set()
            th.join(1)

        return stop


def start_pair(mesh: Mesh, *flightlink_args: str, sim_args: tuple[str, ...] = (),
               mavlink: str | None = None, link: str | None = None) -> tuple[str, str]:
    port = free_tcp_port()
    mavlink = mavlink or f"tcp:127.0.0.1:{port}"
    link = link or mavlink
    mesh.start("sim", "--mavlink", mavlink, "--position-estimate-s", "0", *autopilot.sim_args(), *sim_args)
    mesh.start("flightlink", "--link", link, "--link-timeout", "1.0", *flightlink_args)
    return mavlink, link


def connected(t: Telemetry) -> bool:
    return t.link is LinkState.CONNECTED and t.has_position


def altitude(t: Telemetry) -> float:
    return -t.position_ned[2]


def speed(t: Telemetry) -> float:
    return math.hypot(t.velocity_ned[0], t.velocity_ned[1])


def dump(mesh: Mesh) -> None:
    for p in mesh.procs:
        print(f"--- {p.name} ---\n{p.output[-3000:]}")


@pytest.fixture
def char(shared: Path) -> dict:
    return json.loads((shared / "ardupilot" / "characteristics.json").read_text())


def test_arm_refused_then_accepted_takeoff_velocity_hover_silence_land(mesh: Mesh, char: dict) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "3", *autopilot.sim_args())
    mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", "--land-after", "2.0", "--console-hold", "0.5")
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", lambda t: t.link is LinkState.CONNECTED, 15)
            # arm refused while the EKF has no position, with ArduPilot's reason
            o = pilot.do(Action.ARM)
            assert not o.ok and "Need Position Estimate" in o.message, o
            pilot.until("a position estimate", lambda t: t.has_position, 10)
            o = pilot.do(Action.ARM)
            assert o.ok and pilot.tele.armed and pilot.tele.mode == "GUIDED", o
            o = pilot.do(Action.TAKEOFF, height=1.0)
            assert o.ok, o
            t = pilot.until("at 1 m", lambda t: abs(altitude(t) - 1.0) < 0.1 and abs(t.velocity_ned[2]) < 0.1, 10)
            assert t.airborne

            # 1 m/s forward for 2 s: the recording moved distance_during_leg in 4 s, then drifted a stop distance
            north = char["2_guided_velocity_steps"]["responses"]["north"]
            leg = 2.0
            expected = (north["step"]["distance_during_leg_m"] - (4.0 - leg) * north["step"]["steady_mean_last_1s"]
                        + north["stop"]["distance_after_stop_cmd_m"])
            start = list(t.position_ned)
            pilot.stream(Setpoint(forward=1.0), leg)
            o = pilot.do(Action.HOVER)
            assert o.ok, o
            stop = pilot.keep_streaming()
            try:
                t = pilot.until("stopped", lambda t: speed(t) < 0.05, 5)
            finally:
                stop()
            moved = math.dist(start[:2], t.position_ned[:2])
            assert moved == pytest.approx(expected, abs=0.3)
            assert abs(altitude(t) - 1.0) < 0.15 and t.airborne

            # the commands stop: an explicit zero at once (not ArduPilot's 3 s GUID_TIMEOUT), LAND after 2 s
            pilot.source = CommandSource.ARBITER
            pilot.stream(Setpoint(forward=1.0), 1.0)
            last = time.monotonic()
            start = list(pilot.tele.position_ned)
            t = pilot.until("LAND after the silence", lambda t: t.mode == "LAND", 6)
            waited = time.monotonic() - last
            assert 1.8 <= waited <= 3.5
            drift = math.dist(start[:2], t.position_ned[:2])
            assert drift < char["3_guided_timeout"]["distance_after_last_tx_m"] / 2  # it did not keep flying
            auto = [o for o in t.outcomes if o.action is Action.LAND and o.command_id == 0]
            assert auto and auto[-1].ok
            pilot.until("landed and disarmed", lambda t: not t.armed and not t.airborne, 15)
    except AssertionError:
        dump(mesh)
        raise


def test_console_command_cli_prints_outcome_and_exit_codes(mesh: Mesh) -> None:
    start_pair(mesh, sim_args=("--position-estimate-s", "0"))
    env = mesh.env()

    def console(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", "import sys; from services.flightlink.console import main; "
                               "sys.exit(main(sys.argv[1:]))", *args, "--timeout", "15"],
                              env=env, cwd=REPO, capture_output=True, text=True, timeout=40)

    try:
        r = console("mode", "NO_SUCH")
        assert r.returncode == 1 and "REFUSED" in r.stdout and "no such ArduCopter mode" in r.stdout, r
        r = console("takeoff", "--height", "1")
        assert r.returncode == 1 and "not armed" in r.stdout, r
        r = console("arm")
        assert r.returncode == 0 and "armed in GUIDED" in r.stdout, r
        r = console("disarm")
        assert r.returncode == 0 and "disarmed" in r.stdout, r
        r = console("arm", "--vehicle", "nobody-here")
        assert r.returncode == 3 and "no telemetry from flightlink within 10 s" in r.stdout, r
    except AssertionError:
        dump(mesh)
        raise


def test_rc_override_mode_flies_and_brakes_in_loiter(mesh: Mesh, char: dict) -> None:
    start_pair(mesh, "--control", "rc", "--land-after", "30")
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)
            assert pilot.do(Action.ARM).ok
            o = pilot.do(Action.TAKEOFF, height=1.0)
            assert o.ok and "LOITER" in o.message, o
            t = pilot.until("LOITER", lambda t: t.mode == "LOITER", 3)
            h0 = altitude(t)
            # LOITER's speed grows slowly (measured 0.68 m/s after 1 s at pitch 1350); ask for 2 m/s for 2 s
            pilot.stream(Setpoint(forward=2.0), 2.0)
            t = pilot.tele
            fwd = t.velocity_ned[0] * math.cos(t.attitude[2]) + t.velocity_ned[1] * math.sin(t.attitude[2])
            assert fwd > 0.5
            assert abs(altitude(t) - h0) < 0.15  # throttle 1500: height held, no sinking
            stop_s = char["4_loiter_rc"]["sticks"]["pitch_1350"]["after_centre"]["time_to_below_threshold_s"]
            t0 = time.monotonic()
            stop = pilot.keep_streaming()  # centred sticks keep flowing
            try:
                pilot.until("braked", lambda t: speed(t) < 0.1, stop_s + 3)
            finally:
                stop()
            assert time.monotonic() - t0 < stop_s + 3
            assert pilot.tele.mode == "LOITER" and pilot.tele.airborne
    except AssertionError:
        dump(mesh)
        raise


def test_link_loss_is_reported_and_recovered(mesh: Mesh) -> None:
    mavlink, _ = start_pair(mesh)
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)
            sim = next(p for p in mesh.procs if p.name == "sim")
            sim.kill9()
            t = pilot.until("link lost", lambda t: t.link is LinkState.LOST, 5)
            assert t.heartbeat_age > 1.0
            o = pilot.do(Action.ARM)
            assert not o.ok and "no link" in o.message
            mesh.start("sim", "--mavlink", mavlink, "--position-estimate-s", "0", *autopilot.sim_args())
            pilot.until("link back", lambda t: t.link is LinkState.CONNECTED, 15)
            # the streams were asked for again on the new link: positions flow
            pilot.until("position again", lambda t: t.has_position and 0 <= t.heartbeat_age < 1.0, 5)
            assert pilot.do(Action.ARM).ok
    except AssertionError:
        dump(mesh)
        raise


def _status(session, mesh: Mesh, service: str) -> ServiceStatus:
    replies = list(session.get(mesh.cfg.keys.status(service), timeout=3.0))
    for r in replies:
        if r.ok is not None:
            return decode(r.ok.payload.to_bytes(), ServiceStatus)
    raise AssertionError(f"no status from {service}")


def test_signing_rejects_unsigned_injected_commands(mesh: Mesh) -> None:
    mav = mavutil.mavlink
    port = free_udp_port()
    key = "correct horse battery staple"
    start_pair(mesh, "--signing-key", key, sim_args=("--signing-key", key),
               mavlink=f"udpin:127.0.0.1:{port}", link=f"udpout:127.0.0.1:{port}")
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("signed link", connected, 15)
            assert pilot.do(Action.ARM).ok  # signed both ways: commands and ACKs get through
            before = _status(s, mesh, "sim").details["mavlink_stats"]["rejected_signature"]
            attacker = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                                  source_component=190)
            try:
                attacker.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
                attacker.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0)
                deadline = time.monotonic() + 5
                while _status(s, mesh, "sim").details["mavlink_stats"]["rejected_signature"] < before + 2:
                    assert time.monotonic() < deadline, "the sim never saw the injected packets"
                    time.sleep(0.1)
            finally:
                attacker.close()
            t = pilot.until("fresh telemetry", lambda t: t.heartbeat_age < 0.6, 3)
            assert t.armed and t.mode == "GUIDED"  # neither the forced disarm nor LAND took effect
            wrong = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
            try:
                wrong.setup_signing(b"\x01" * 32, sign_outgoing=True)
                wrong.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
                deadline = time.monotonic() + 5
                while _status(s, mesh, "sim").details["mavlink_stats"]["rejected_signature"] < before + 3:
                    assert time.monotonic() < deadline, "the sim never saw the wrongly signed packet"
                    time.sleep(0.1)
            finally:
                wrong.close()
            assert pilot.until("fresh telemetry", lambda t: t.heartbeat_age < 0.6, 3).armed
    except AssertionError:
        dump(mesh)
        raise


def test_telemetry_rate_and_following(mesh: Mesh) -> None:
    start_pair(mesh)
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)
            n0 = len(pilot.history)
            t0 = time.monotonic()
            pilot.until("1 s of telemetry", lambda t: time.monotonic() - t0 >= 1.0, 3)
            assert len(pilot.history) - n0 >= 10  # >= 10 Hz
            pilot.source = CommandSource.ARBITER
            pilot.stream(Setpoint(), 0.2)
            assert pilot.until("following the arbiter", lambda t: t.following == "arbiter", 2)
    except AssertionError:
        dump(mesh)
        raise



def test_ground_station_forward_sends_telemetry_and_drops_what_comes_back(mesh: Mesh) -> None:
    mav = mavutil.mavlink
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(5.0)
    start_pair(mesh, "--gcs-forward", f"udpout:127.0.0.1:{gcs.getsockname()[1]}")
    parser = mav.MAVLink(None)
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)

            def receive(kind: str, pred: Callable[[object], bool] = lambda m: True) -> tuple[object, tuple[str, int]]:
                deadline = time.monotonic() + 5
                while time.monotonic() < deadline:
                    data, addr = gcs.recvfrom(65535)
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == kind and pred(m):
                            return m, addr
                raise AssertionError(f"no {kind} forwarded to the ground station")

            hb, flightlink_addr = receive("HEARTBEAT")
            assert hb.get_srcSystem() == 1 and hb.type == mav.MAV_TYPE_QUADROTOR  # the autopilot's own packets
            qgc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
            packet = qgc.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0).pack(qgc)
            gcs.sendto(packet, flightlink_addr)
            # what the ground station sends is dropped by default (--gcs-commands takes its requests via the gate)
            deadline = time.monotonic() + 5
            while _status(s, mesh, "flightlink").details["mavlink"]["gcs_dropped"] < 1:
                assert time.monotonic() < deadline, "flightlink never dropped the ground station's packet"
                time.sleep(0.05)
            assert _status(s, mesh, "sim").details["mode"] == "STABILIZE"
    except AssertionError:
        dump(mesh)
        raise
    finally:
        gcs.close()


def test_attitude_output_leans_the_copter_forward(mesh: Mesh) -> None:
    start_pair(mesh, "--control", "attitude", "--land-after", "30")
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)
            assert pilot.do(Action.ARM).ok
            assert pilot.do(Action.TAKEOFF, height=1.0).ok
            start = list(pilot.tele.position_ned)
            pilot.stream(Setpoint(forward=1.0), 1.5)
            t = pilot.tele
            # nose down: SET_ATTITUDE_TARGET reached the autopilot (near the demanded speed the speed loop only
            # leans against drag)
            assert t.attitude[1] < -0.02
            assert t.position_ned[0] - start[0] > 0.2 and abs(altitude(t) - 1.0) < 0.2  # thrust 0.5 holds height
    except AssertionError:
        dump(mesh)
        raise


def test_console_land_wins_over_the_arbiters_takeoff(mesh: Mesh) -> None:
    start_pair(mesh)
    try:
        with mesh.session() as s:
            bus = Bus(s, mesh.cfg)
            arbiter = Pilot(bus, CommandSource.ARBITER)
            console = Pilot(bus, CommandSource.CONSOLE)
            arbiter.until("link", connected, 15)
            assert arbiter.do(Action.ARM).ok
            cid = random.randrange(1, 2**31)
            done = threading.Event()

            def arbiter_takeoff() -> None:  # the arbiter repeats its take-off at 20 Hz, as it does
                while not done.is_set():
                    arbiter.pub.put(arbiter.command(Action.TAKEOFF, cid, height=3.0))
                    done.wait(0.05)

            th = threading.Thread(target=arbiter_takeoff, daemon=True)
            th.start()
            try:
                arbiter.until("climbing", lambda t: altitude(t) > 0.3, 10)
                t0 = time.monotonic()
                o = console.do(Action.LAND)
                assert o.ok and time.monotonic() - t0 < 2.0, o  # not queued behind the take-off
                t = arbiter.until("the take-off's outcome",
                                  lambda t: any(o.command_id == cid for o in t.outcomes), 5)
                takeoff = next(o for o in t.outcomes if o.command_id == cid)
                assert not takeoff.ok and "interrupted" in takeoff.message
                assert t.following == "console" and t.mode == "LAND"
            finally:
                done.set()
                th.join(1)
            arbiter.until("landed", lambda t: not t.armed, 15)
    except AssertionError:
        dump(mesh)
        raise


def test_arbiter_liveliness_loss_hovers_before_the_silence_timeout(mesh: Mesh) -> None:
    start_pair(mesh, "--hover-after", "2.0", "--land-after", "30")
    try:
        with mesh.session() as s:
            arbiter = Pilot(Bus(s, mesh.cfg), CommandSource.ARBITER)
            arbiter.until("link", connected, 15)
            assert arbiter.do(Action.ARM).ok
            assert arbiter.do(Action.TAKEOFF, height=1.0).ok
            token = s.liveliness().declare_token(mesh.cfg.keys.alive("arbiter"))  # as the arbiter service holds
            arbiter.stream(Setpoint(forward=1.0), 0.5)
            target = _status(s, mesh, "sim").details["velocity_target"]
            assert math.hypot(target[0], target[1]) == pytest.approx(1.0, abs=0.01)
            gone = time.monotonic()
            token.undeclare()  # what kill -9 of the arbiter looks like to flightlink
            while math.hypot(*_status(s, mesh, "sim").details["velocity_target"][:2]) > 0.0:
                assert time.monotonic() - gone < 1.0, "no zero set-point within 1 s (silence alone takes 2 s)"
                time.sleep(0.02)
    except AssertionError:
        dump(mesh)
        raise


def test_packets_from_another_system_do_not_become_the_vehicle(mesh: Mesh) -> None:
    mav = mavutil.mavlink
    port = free_udp_port()
    land = CopterMode.LAND.number
    start_pair(mesh, mavlink=f"udpout:127.0.0.1:{port}", link=f"udpin:127.0.0.1:{port}")
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)
            before = _status(s, mesh, "flightlink").details["mavlink"]["ignored_other_system"]
            other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=42, source_component=1)
            try:
                for _ in range(3):  # another "autopilot", armed and landing, on the same link
                    other.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED,
                                             land, mav.MAV_STATE_ACTIVE)
                deadline = time.monotonic() + 5
                while _status(s, mesh, "flightlink").details["mavlink"]["ignored_other_system"] < before + 3:
                    assert time.monotonic() < deadline, "flightlink never saw the other system's packets"
                    time.sleep(0.05)
            finally:
                other.close()
            t = pilot.until("fresh telemetry", lambda t: t.heartbeat_age < 0.3, 3)
            assert not t.armed and t.mode == "STABILIZE"  # still the simulated vehicle, system 1
            assert _status(s, mesh, "flightlink").details["autopilot_system"] == 1
    except AssertionError:
        dump(mesh)
        raise


def test_the_envelope_stops_a_spoofed_climb_at_the_ceiling_and_a_run_at_the_radius(mesh: Mesh, tmp_path: Path) -> None:
    trajectory = tmp_path / "trajectory.csv"
    start_pair(mesh, "--max-altitude", "4", "--max-radius", "5", "--land-after", "30",
               sim_args=("--trajectory", str(trajectory)))
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("link", connected, 15)
            assert pilot.do(Action.ARM).ok
            home = list(pilot.tele.position_ned)
            assert pilot.do(Action.TAKEOFF, height=2.0).ok
            pilot.stream(Setpoint(forward=2.0, down=-1.0), 12.0)  # climbing and running away, far beyond both
        next(p for p in mesh.procs if p.name == "sim").terminate()  # flushes the trajectory
        with trajectory.open() as f:
            rows = [r for r in csv.DictReader(f) if r["armed"] == "1"]
        heights = [-float(r["down"]) for r in rows]
        away = [math.hypot(float(r["north"]) - home[0], float(r["east"]) - home[1]) for r in rows]
        assert 3.5 < max(heights) <= 4.0 + 0.3
        assert 4.0 < max(away) <= 5.0 + 0.5
    except AssertionError:
        dump(mesh)
        raise
