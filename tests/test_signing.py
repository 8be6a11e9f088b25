"""MAVLink 2 signing provisioned by `omnirace autopilot signing` and used by flightlink by default, and the
ground-station forward that no longer lets a second ground station command the vehicle behind flightlink's back.

Real processes (sim, flightlink, the tool), real MAVLink bytes; what the vehicle did is read from the simulated
copter's own status."""

from __future__ import annotations

import contextlib
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from common import autopilot
from common.bus import Bus
from common.mavlink import ARM_DISARM_FORCE as FORCE
from common.mavlink import CopterMode, mavutil
from common.messages import Action, CommandSource, Outcome, Telemetry
from tests.support import REPO, Mesh
from tests.test_flightlink_process import (
    Pilot,
    _status,
    connected,
    dump,
    free_tcp_port,
    free_udp_port,
    start_pair,
)

mavutil = mavutil()
mav = mavutil.mavlink
GUIDED, LAND = CopterMode.GUIDED.number, CopterMode.LAND.number
UNSIGNED_WARNING = "is unsigned: anything that can reach the link can command the vehicle"


@pytest.fixture
def config_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private configuration directory for the test and every process it starts (inherited environment)."""
    home = tmp_path / "config"
    monkeypatch.setenv("XDG_CONFIG_HOME", str(home))
    return home


@pytest.fixture
def mesh(config_home: Path) -> Iterator[Mesh]:
    """The mesh, created after the configuration directory moved, so that it and its processes agree."""
    m = Mesh()
    try:
        yield m
    finally:
        m.close()


def tool(mesh: Mesh, *args: str, timeout: float = 40.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.cli", "autopilot", *args], cwd=REPO, env=mesh.env(),
                          capture_output=True, text=True, timeout=timeout)


def output_of(mesh: Mesh, name: str) -> str:
    return next(p for p in mesh.procs if p.name == name).output


def sim_state(session: Any, mesh: Mesh) -> dict:
    return _status(session, mesh, "sim").details


def wait_for(what: str, cond: Callable[[], bool], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"never: {what}"
        time.sleep(0.05)


def outcome_of(pilot: Pilot, source: CommandSource, action: Action, timeout: float) -> Outcome:
    """The first outcome of `source`'s `action` that Telemetry shows."""
    def found(t: Telemetry) -> bool:
        return any(o.source is source and o.action is action for o in t.outcomes)

    t = pilot.until(f"an outcome of {source.value}'s {action.value}", found, timeout)
    return next(o for o in t.outcomes if o.source is source and o.action is action)


def test_the_stored_key_is_the_default_an_explicit_one_wins_and_a_readable_file_is_refused(
        config_home: Path) -> None:
    from common.autopilot import signing_key, signing_key_file
    from common.credentials import CredentialsError

    assert signing_key() == ""  # no file: unsigned
    stored = "ab" * 32
    path = signing_key_file()
    path.write_text(stored + "\n")
    path.chmod(0o600)
    assert signing_key() == stored
    assert signing_key("my passphrase") == "my passphrase"
    path.chmod(0o644)
    with pytest.raises(CredentialsError, match="accessible to other users"):
        signing_key()


def test_autopilot_signing_provisions_the_autopilot_and_flightlink_and_an_injector_is_ignored(
        mesh: Mesh, config_home: Path) -> None:
    port = free_udp_port()
    link = f"udpout:127.0.0.1:{port}"
    mesh.start("sim", "--mavlink", f"udpin:127.0.0.1:{port}", "--position-estimate-s", "0", *autopilot.sim_args())
    done = tool(mesh, "signing", "--link", link)
    assert done.returncode == 0, done.stdout + done.stderr
    key_file = config_home / "omnirace" / "mavlink-signing.key"
    assert stat.S_IMODE(key_file.stat().st_mode) == 0o600
    key = bytes.fromhex(key_file.read_text().strip())
    assert len(key) == 32
    try:
        with mesh.session() as s:
            assert sim_state(s, mesh)["signing"] is True
            mesh.start("flightlink", "--link", link, "--link-timeout", "1.0")  # no --signing-key: the stored one
            pilot = Pilot(Bus(s, mesh.cfg))
            pilot.until("signed link", connected, 15)
            assert _status(s, mesh, "flightlink").details["signing"] is True
            assert pilot.do(Action.ARM).ok  # signed both ways with the stored key
            before = sim_state(s, mesh)
            assert before["armed"] and before["mode"] == "GUIDED"
            rejected = before["mavlink_stats"]["rejected_signature"]
            injector = mavutil.mavlink_connection(link, source_system=255, source_component=190)
            try:
                injector.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE, 0, 0, 0, 0, 0)
                injector.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, LAND, 0, 0, 0, 0, 0)
                injector.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LAND)
                wait_for("the sim rejected the three injected packets",
                         lambda: sim_state(s, mesh)["mavlink_stats"]["rejected_signature"] >= rejected + 3, 5)
            finally:
                injector.close()
            after = sim_state(s, mesh)
            assert after["armed"] and after["mode"] == "GUIDED"  # neither the forced disarm nor LAND took effect
            # and flightlink still has the vehicle (the injector did not pull its downlink away)
            assert pilot.until("fresh telemetry", lambda t: t.heartbeat_age < 0.6, 3).armed
            assert UNSIGNED_WARNING not in output_of(mesh, "flightlink")
    except AssertionError:
        dump(mesh)
        raise


def test_autopilot_signing_clear_lost_key_and_refusal_when_armed(mesh: Mesh, config_home: Path) -> None:
    port = free_tcp_port()
    link = f"tcp:127.0.0.1:{port}"
    mesh.start("sim", "--mavlink", link, "--position-estimate-s", "0")  # channel 1, as a radio
    key_file = config_home / "omnirace" / "mavlink-signing.key"
    with mesh.session() as s:
        done = tool(mesh, "signing", "--link", link)
        assert done.returncode == 0, done.stdout + done.stderr
        assert sim_state(s, mesh)["signing"] is True
        # the key lost: over this radio-like link (channel 1) the autopilot ignores an unsigned SETUP_SIGNING
        held = key_file.read_text()
        key_file.unlink()
        lost = tool(mesh, "signing", "--link", link)
        assert lost.returncode == 1
        lines = lost.stdout.strip().splitlines()
        assert len(lines) == 1 and "no signed answer" in lines[0], lost.stdout
        key_file.unlink()
        key_file.write_text(held)
        key_file.chmod(0o600)
        cleared = tool(mesh, "signing", "--clear", "--link", link)
        assert cleared.returncode == 0, cleared.stdout + cleared.stderr
        assert not key_file.exists()
        assert sim_state(s, mesh)["signing"] is False
        # armed: refused with one line, nothing stored, the autopilot's signing untouched
        c = mavutil.mavlink_connection(link, source_system=255, source_component=190, retries=0)
        try:
            c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0)
            c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            wait_for("armed", lambda: sim_state(s, mesh)["armed"], 5)
        finally:
            c.close()
        refused = tool(mesh, "signing", "--link", link)
        assert refused.returncode == 1
        lines = refused.stdout.strip().splitlines()
        assert len(lines) == 1 and "armed" in lines[0], refused.stdout
        assert not key_file.exists()
        assert sim_state(s, mesh)["signing"] is False


def test_gcs_requests_map_to_the_actions_flightlink_knows_and_nothing_else() -> None:
    from services.flightlink.mavlink_io import gcs_request

    m = mav.MAVLink(None, srcSystem=254, srcComponent=190)
    custom = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def req(msg: Any) -> tuple[Action, str, float] | None:
        r = gcs_request(msg, autopilot_system=1)
        return None if r is None else (r.action, r.mode, r.height)

    cl = m.command_long_encode
    assert req(cl(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE, 0, 0, 0, 0, 0)) == (Action.DISARM, "", 0.0)
    assert req(cl(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)) == (Action.ARM, "", 0.0)
    assert req(cl(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 2.5)) == (Action.TAKEOFF, "", 2.5)
    assert req(cl(0, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)) == (Action.LAND, "", 0.0)
    assert req(cl(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, custom, 5, 0, 0, 0, 0, 0)) == (Action.SET_MODE, "LOITER", 0.0)
    assert req(m.set_mode_encode(1, custom, 9)) == (Action.SET_MODE, "LAND", 0.0)
    # another vehicle's, an unknown mode, and what is not a discrete request: dropped
    assert req(cl(7, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)) is None
    assert req(cl(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, custom, 99, 0, 0, 0, 0, 0)) is None
    assert req(cl(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 0, 5, 0, 0, 0, 0, 0)) is None
    assert req(cl(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 33, 1e5, 0, 0, 0, 0, 0)) is None
    assert req(m.param_set_encode(1, 1, b"FS_GCS_ENABLE", 0, mav.MAV_PARAM_TYPE_INT8)) is None
    assert req(m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)) is None
    assert req(m.rc_channels_override_encode(1, 1, 1500, 1500, 1000, 1500, 0, 0, 0, 0)) is None


@contextlib.contextmanager
def fly_with_gcs(mesh: Mesh, *flightlink_args: str) -> Iterator[tuple[Any, Pilot, Any]]:
    """sim + flightlink forwarding to a test ground station; the vehicle armed and hovering at 1.5 m under an
    arbiter-like source that streams zero set-points. Yields (session, pilot, ground station)."""
    gcs_port = free_udp_port()
    start_pair(mesh, "--gcs-forward", f"udpout:127.0.0.1:{gcs_port}", *flightlink_args)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=254, source_component=190)
    with mesh.session() as s:
        pilot = Pilot(Bus(s, mesh.cfg), CommandSource.ARBITER)
        stop = pilot.keep_streaming()
        try:
            pilot.until("link", connected, 15)
            assert pilot.do(Action.ARM).ok
            assert pilot.do(Action.TAKEOFF, height=1.5).ok
            pilot.until("airborne", lambda t: t.airborne and -t.position_ned[2] > 1.0, 10)
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=3)  # telemetry goes out to the station
            assert hb is not None and hb.get_srcSystem() == 1
            yield s, pilot, gcs
        except AssertionError:
            dump(mesh)
            raise
        finally:
            stop()
            gcs.close()


def gcs_disarm_forced(gcs: Any) -> None:
    gcs.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, FORCE, 0, 0, 0, 0, 0)


def test_gcs_forward_drops_what_the_ground_station_sends_by_default(mesh: Mesh) -> None:
    with fly_with_gcs(mesh) as (s, _pilot, gcs):
        gcs_disarm_forced(gcs)

        def dropped() -> int:
            return _status(s, mesh, "flightlink").details["mavlink"].get("gcs_dropped", 0)

        wait_for("the forced disarm dropped (or obeyed)", lambda: dropped() >= 1 or not sim_state(s, mesh)["armed"], 5)
        state = sim_state(s, mesh)
        assert state["armed"] and state["landed_state"] == "IN_AIR", state
        assert dropped() >= 1
        assert output_of(mesh, "flightlink").count(UNSIGNED_WARNING) == 1  # once for its one connection


def test_gcs_commands_go_through_the_gate_and_a_forced_disarm_in_flight_is_refused(mesh: Mesh) -> None:
    with fly_with_gcs(mesh, "--gcs-commands") as (s, pilot, gcs):
        gcs_disarm_forced(gcs)
        o = outcome_of(pilot, CommandSource.GROUND_STATION, Action.DISARM, 10)
        assert not o.ok and "flying" in o.message, o
        state = sim_state(s, mesh)
        assert state["armed"] and state["landed_state"] == "IN_AIR", state
        # a take-off or mode change needs the operator's consent, which the ground station never has
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0)  # LOITER
        o = outcome_of(pilot, CommandSource.GROUND_STATION, Action.SET_MODE, 10)
        assert not o.ok and "interrupted" in o.message, o
        assert sim_state(s, mesh)["mode"] == "GUIDED"
        # a LAND is a request flightlink takes from anyone: the vehicle lands
        gcs.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        wait_for("the sim in LAND", lambda: sim_state(s, mesh)["mode"] == "LAND", 10)
