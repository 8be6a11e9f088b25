"""flightlink's safety envelope with real processes: a simulated ArduCopter, flightlink, and the test's own
command senders over Zenoh. flightlink restarted, the autopilot link lost and back, flightlink suspended, a
command storm, another ground station taking the vehicle. What is asserted is what the simulated copter did
(its own status) and what reached its MAVLink port (a tap between flightlink and the sim)."""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from common.autopilot import RECOMMENDED_FAILSAFE, sim_args
from common.bus import Bus
from common.mavlink import CopterMode, mavutil
from common.messages import Action, CommandSource, LinkState, Setpoint, Telemetry
from tests.support import Mesh
from tests.test_flightlink_process import Pilot, _status, altitude, connected, dump, free_tcp_port
from tools.bench.flying import MavlinkTap

mavutil = mavutil()
ARB = CommandSource.ARBITER


def sim_state(session, mesh: Mesh) -> dict:
    return _status(session, mesh, "sim").details


def target_speed(details: dict) -> float:
    """The horizontal speed of the velocity target the simulated copter obeys (0 without one)."""
    vt = details["velocity_target"]
    return 0.0 if vt is None else math.hypot(vt[0], vt[1])


def poll(what: str, pred: Callable[[], bool], timeout: float, every: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out after {timeout:g} s waiting for {what}"
        time.sleep(every)  # polling another process's status: there is no event to wait on


def hold(what: str, pred: Callable[[], bool], seconds: float, every: float = 0.05) -> int:
    """Assert `pred` on every poll for `seconds`; returns how many polls checked it."""
    end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < end:
        assert pred(), f"{what} stopped holding after {n} checks"
        n += 1
        time.sleep(every)
    return n


@contextmanager
def tapped_pair(mesh: Mesh, *flightlink_args: str) -> Iterator[MavlinkTap]:
    """sim and flightlink with a MAVLink tap between them that records every velocity set-point written."""
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", *sim_args())
    tap = MavlinkTap(port)
    try:
        mesh.start("flightlink", "--link", tap.link, "--link-timeout", "1.0", *flightlink_args)
        yield tap
    finally:
        tap.close()


def proc(mesh: Mesh, name: str):
    return [p for p in mesh.procs if p.name == name][-1]


def take_off(pilot: Pilot) -> Telemetry:
    pilot.until("link", connected, 15)
    o = pilot.do(Action.ARM)
    assert o.ok, o
    o = pilot.do(Action.TAKEOFF, height=1.0)
    assert o.ok, o
    return pilot.until("hovering at 1 m", lambda t: abs(altitude(t) - 1.0) < 0.15 and abs(t.velocity_ned[2]) < 0.1, 10)


def test_a_restarted_flightlink_does_not_land_the_flying_vehicle(mesh: Mesh) -> None:
    """Restarted with nobody commanding (the deterministic case) and with a sender streaming (the race of the
    first Command with the first silence check): the vehicle keeps flying in GUIDED."""
    args = ("--link-timeout", "3", "--land-after", "4")
    port = free_tcp_port()
    # the autopilot's own GCS failsafe is not under test: a slow restart on a loaded machine must not trip it
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0",
               *sim_args({**RECOMMENDED_FAILSAFE, "FS_GCS_TIMEOUT": 10.0}))
    mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", *args)
    try:
        with mesh.session() as s:
            bus = Bus(s, mesh.cfg)
            pilot = Pilot(bus, ARB)
            take_off(pilot)
            for streaming in (False, True, True):
                stop = pilot.keep_streaming() if streaming else (lambda: None)
                try:
                    proc(mesh, "flightlink").kill9()
                    t_restart = time.time()
                    mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", *args)
                    pilot.until("the new flightlink connected", lambda t, since=t_restart: t.header.stamps.get("flightlink", 0.0)
                                > since and t.link is LinkState.CONNECTED, 15)
                    checks = hold("the vehicle flying in GUIDED after the restart",
                                  lambda: (d := sim_state(s, mesh))["mode"] == "GUIDED" and d["armed"], 1.0)
                    assert checks >= 5
                finally:
                    stop()
            d = sim_state(s, mesh)
            assert d["mode"] == "GUIDED" and d["armed"] and -d["position_ned"][2] > 0.8
    except AssertionError:
        dump(mesh)
        raise


def test_link_back_does_not_resume_the_old_demand(mesh: Mesh) -> None:
    """The autopilot's heartbeats stop for longer than the link timeout and come back while the operator's old
    consent still demands forward: the vehicle stays put until the operator consents again."""
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{(port := free_tcp_port())}", "--position-estimate-s", "0",
               *sim_args())
    mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", "--link-timeout", "1.0", "--land-after", "30")
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg), ARB)
            take_off(pilot)
            epoch = pilot.epoch
            poll("hovering", lambda: target_speed(sim_state(s, mesh)) == 0.0, 3)
            sim = proc(mesh, "sim")
            stop = pilot.keep_streaming()  # hovering under the operator's consent
            try:
                sim.proc.send_signal(signal.SIGSTOP)
                try:
                    t = pilot.until("link lost", lambda t: t.link is LinkState.LOST, 5)
                    assert t.control_epoch != epoch and t.interruption.startswith("link lost"), t
                    # the hand demands forward from now on, still under the consent given before the outage
                    # (not earlier: what flightlink wrote before it saw the loss waits in the TCP buffer, and a
                    # radio would have lost it)
                    stop()
                    stop = pilot.keep_streaming(Setpoint(forward=1.0))
                    time.sleep(0.3)  # the rest of the outage: its length is the scenario
                finally:
                    sim.proc.send_signal(signal.SIGCONT)
                t = pilot.until("link back", lambda t: t.link is LinkState.CONNECTED, 10)
                assert t.interruption.startswith("link back"), t.interruption
                start = sim_state(s, mesh)["position_ned"]
                hold("no velocity target after the link came back",
                     lambda: target_speed(sim_state(s, mesh)) == 0.0, 1.5)
                moved = math.dist(start[:2], sim_state(s, mesh)["position_ned"][:2])
                assert moved < 0.15, f"the vehicle moved {moved:.2f} m on the old epoch's demand"
                # the operator re-enters CONTROL: the same demand flies again
                pilot.consent()
                poll("the consented demand obeyed", lambda: target_speed(sim_state(s, mesh)) > 0.9, 3)
            finally:
                stop()
    except AssertionError:
        dump(mesh)
        raise


def test_suspended_flightlink_writes_no_stale_setpoint_after_it_resumes(mesh: Mesh) -> None:
    """SIGSTOP for 1.2 s while the operator flies forward, then hovers: the forward Commands queued meanwhile
    are stale when flightlink resumes and none is written."""
    with tapped_pair(mesh, "--link-timeout", "3", "--land-after", "30") as tap:
        try:
            with mesh.session() as s:
                pilot = Pilot(Bus(s, mesh.cfg), ARB)
                take_off(pilot)
                fl = proc(mesh, "flightlink")
                stop = pilot.keep_streaming(Setpoint(forward=1.0))
                try:
                    tap.until("forward set-points", lambda w: w.forward > 0.9, after=time.time(), timeout=5)
                    fl.proc.send_signal(signal.SIGSTOP)
                    try:
                        time.sleep(0.6)  # the length of the suspension is the scenario
                    finally:
                        stop()
                    stop = pilot.keep_streaming()  # the operator now hovers
                    try:
                        time.sleep(0.6)
                    finally:
                        t_cont = time.time()
                        fl.proc.send_signal(signal.SIGCONT)
                    tap.until("a set-point after SIGCONT", lambda w: True, after=t_cont, timeout=3)
                    tap.until("0.5 s of set-points after SIGCONT", lambda w: w.t > t_cont + 0.5, after=t_cont,
                              timeout=3)
                finally:
                    stop()
                after = tap.since(t_cont)
                stale = [w for w in after if not w.is_zero()]
                assert not stale, f"{len(stale)} stale forward set-point(s) written after SIGCONT: {stale[:3]}"
                refused = _status(s, mesh, "flightlink").details["commands_refused"]
                assert refused["stale"] > 0, refused
        except AssertionError:
            dump(mesh)
            raise


def test_a_command_storm_is_written_at_the_rate_cap(mesh: Mesh) -> None:
    with tapped_pair(mesh, "--land-after", "30", "--max-setpoint-hz", "50") as tap:
        try:
            with mesh.session() as s:
                pilot = Pilot(Bus(s, mesh.cfg), ARB)
                take_off(pilot)
                stop = pilot.keep_streaming()
                tap.until("hover set-points", lambda w: True, after=time.time(), timeout=5)
                stop()
                sent = 0
                t0 = time.time()
                while time.time() - t0 < 2.0:
                    for _ in range(20):  # ~2000 valid Commands a second, each a new demand
                        sent += 1
                        pilot.pub.put(pilot.command(setpoint=Setpoint(forward=0.1 + 0.001 * (sent % 100))))
                    time.sleep(0.01)
                t1 = time.time()
                stop = pilot.keep_streaming()
                try:
                    tap.until("set-points after the storm", lambda w: w.t > t1 + 0.3, after=t1, timeout=3)
                finally:
                    stop()
                during = [w for w in tap.since(t0) if w.t <= t1 + 0.05]
                assert sent > 2000, sent
                assert len(during) <= 50 * (t1 - t0 + 0.05) + 3, f"{len(during)} writes in {t1 - t0:.2f} s"
                assert len(during) >= 20 * (t1 - t0), "the storm's demand must still get through"
                assert any(w.forward > 0.09 for w in during)
        except AssertionError:
            dump(mesh)
            raise


def test_another_ground_stations_loiter_is_not_fought(mesh: Mesh) -> None:
    """A ground station on the autopilot's other link (SITL's tcp:5762, as QGroundControl would be) switches the
    flying vehicle to LOITER: flightlink does not switch it back, does not land it when its own commands stop, and
    says why."""
    mav = mavutil.mavlink
    port, other_port = free_tcp_port(), free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", *sim_args(),
               "--second-mavlink", f"tcp:127.0.0.1:{other_port}")
    mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", "--land-after", "1.5", "--console-hold", "0.5")
    gcs = mavutil.mavlink_connection(f"tcp:127.0.0.1:{other_port}", source_system=254, source_component=190,
                                     retries=0)
    try:
        with mesh.session() as s:
            pilot = Pilot(Bus(s, mesh.cfg), ARB)
            take_off(pilot)
            epoch = pilot.epoch
            stop = pilot.keep_streaming(Setpoint(forward=0.3))
            try:
                assert gcs.wait_heartbeat(timeout=5) is not None, "nothing from the autopilot's other link"
                loiter = CopterMode.LOITER.number
                gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, loiter, 0, 0, 0, 0, 0)
                poll("the sim in LOITER", lambda: sim_state(s, mesh)["mode"] == "LOITER", 3)
                t = pilot.until("the interruption reported", lambda t: "LOITER" in t.interruption, 2)
                assert t.control_epoch != epoch and "set by another" in t.interruption, t.interruption
                # the arbiter's hand is lost: its HOVER must not switch the mode back to GUIDED
                o = pilot.do(Action.HOVER)
                assert not o.ok and "not switching back" in o.message, o
            finally:
                stop()
            # flightlink's commands stop for longer than --land-after: the pilot has the vehicle, no LAND
            checks = hold("the vehicle in LOITER, armed, flying",
                          lambda: (d := sim_state(s, mesh))["mode"] == "LOITER" and d["armed"], 3.0)
            assert checks >= 10
            details = _status(s, mesh, "flightlink").details
            assert details["foreign_mode"] == "LOITER" and "LOITER" in details["interruption"], details
    except AssertionError:
        dump(mesh)
        raise
    finally:
        gcs.close()

