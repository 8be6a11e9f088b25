"""The simulated ArduCopter's GCS failsafe against the real ArduCopter 4.7 SITL recordings 7 (FS_GCS_ENABLE=5,
Land) and 8 (FS_GCS_ENABLE=1, RTL): what makes it fire, when, what the copter then does, and how it clears.

The pure core runs the recorded scenarios on a fake clock; one test goes through the sim process's MAVLink
endpoint with pymavlink and reads what the copter did from its trajectory CSV."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from common.autopilot import GcsFailsafe
from common.mavlink import CopterMode, MavResult
from services.sim.core import Copter, Landed, Severity
from services.sim.link import SimEndpoint
from tests.support import Mesh
from tests.test_sim_core import DT, SETPOINT_PERIOD, flying, near, run
from tests.test_sim_link import connect, free_tcp_port, mav, send

HEARTBEAT_PERIOD = 1.0  # the recording client's GCS heartbeat


@pytest.fixture(scope="module")
def char(shared: Path) -> dict:
    return json.loads((shared / "ardupilot" / "characteristics.json").read_text())


@pytest.fixture(scope="module")
def texts_7(shared: Path) -> dict[str, int]:
    """STATUSTEXT -> severity, as recording 7 received them."""
    with (shared / "ardupilot" / "7_gcs_failsafe_land.csv").open() as f:
        return {r["text"]: int(r["severity"]) for r in csv.DictReader(f) if r["msg"] == "STATUSTEXT"}


class Track:
    """What the copter did after a moment: (time since, north, east, altitude, velocity, mode, armed, landed)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float, float, list[float], CopterMode, bool, Landed]] = []

    def __call__(self, c: Copter, t: float) -> None:
        self.rows.append((t, c.pos[0], c.pos[1], c.altitude, list(c.vel), c.mode, c.armed, c.landed_state))

    def first(self, cond: Any) -> float:
        return next(r[0] for r in self.rows if cond(r))


def with_gcs(c: Copter, seconds: float, setpoints: bool = True) -> None:
    """The recording's client: heartbeats at 1 Hz and zero set-points at 10 Hz."""
    t0 = c.now
    next_hb = 0.0
    while c.now - t0 < seconds - 1e-9:
        if c.now - t0 >= next_hb - 1e-9:
            c.gcs_seen()
            next_hb += HEARTBEAT_PERIOD
        if setpoints:
            c.set_velocity(0, 0, 0, None)
        run(c, SETPOINT_PERIOD)


def failsafe_copter(char: dict, action: GcsFailsafe) -> Copter:
    c = flying()
    assert c.param("FS_GCS_ENABLE") == char["7_gcs_failsafe_land"]["param_defaults_before_set"]["FS_GCS_ENABLE"]
    assert c.param("FS_GCS_TIMEOUT") == char["7_gcs_failsafe_land"]["params"]["FS_GCS_TIMEOUT"]
    assert c.set_param("FS_GCS_ENABLE", float(action)) == float(action)
    return c


def test_gcs_failsafe_land_matches_recording_7(char: dict, texts_7: dict[str, int]) -> None:
    rec = char["7_gcs_failsafe_land"]
    c = failsafe_copter(char, GcsFailsafe.LAND)
    with_gcs(c, 5.0)
    c.drain_texts()
    c.gcs_seen()  # the last heartbeat
    last_hb = c.now
    track = Track()
    # silence from the GCS; the set-points go on (they do not keep the failsafe off) until the mode changes
    run(c, 20.0, lambda c, t: (c.set_velocity(0, 0, 0, None) if c.mode is CopterMode.GUIDED else None, track(c, t)))
    t_land = track.first(lambda r: r[5] is CopterMode.LAND)
    assert t_land == pytest.approx(rec["mode_LAND_heartbeat_after_last_hb_s"], abs=0.25)
    texts = c.drain_texts()
    failsafe = next(t for t in texts if t.text == rec["failsafe_statustext"])
    assert failsafe.severity is Severity.WARNING and texts_7[failsafe.text] == 4  # MAV_SEVERITY_WARNING
    after = [r for r in track.rows if r[0] >= t_land]
    alt0 = after[0][3]
    assert near(alt0, rec["alt_at_mode_change"], 0.05)
    assert after[0 + round(0.1 / DT)][7] is Landed.LANDING
    descent = track.first(lambda r: r[0] > t_land and r[4][2] > 0.05) - t_land
    assert near(descent, rec["descent_starts_after_mode_change_s"], 0.1)
    assert all(abs(r[3] - alt0) < 0.05 for r in after if r[0] - t_land < 0.9 * rec["descent_starts_after_mode_change_s"])
    assert near(max(r[4][2] for r in after), rec["descent_rate_steady_mps"], 0.1)
    below = track.first(lambda r: r[0] > t_land and r[3] < 0.05) - t_land
    assert near(below, rec["alt_below_0.05m_after_mode_change_s"], 0.1)
    disarmed = track.first(lambda r: r[0] > t_land and not r[6]) - t_land
    assert near(disarmed, rec["disarmed_heartbeat_after_mode_change_s"], 0.1)
    assert math.hypot(c.pos[0], c.pos[1]) < rec["touchdown_offset_from_home_m"] + 0.1
    assert c.gcs_failsafe and c.now - last_hb > 15
    # heartbeats again, on the ground, disarmed: cleared at once, the mode stays
    with_gcs(c, 0.1, setpoints=False)
    cleared = [t for t in c.drain_texts() if t.text == "GCS Failsafe Cleared"]
    assert len(cleared) == 1 and texts_7["GCS Failsafe Cleared"] == 4 and cleared[0].severity is Severity.WARNING
    assert rec["failsafe_cleared_text_after_resume_s"] < 0.1
    assert c.mode.value == rec["mode_after_resume"] and not c.armed and not c.gcs_failsafe


def test_gcs_failsafe_rtl_matches_recording_8(char: dict) -> None:
    rec = char["8_gcs_failsafe_rtl"]
    c = failsafe_copter(char, GcsFailsafe.RTL)
    assert c.param("RTL_ALT") == rec["params"]["RTL_ALT"] and c.param("LAND_ALT_LOW") == rec["params"]["LAND_ALT_LOW"]
    assert c.param("RTL_LOIT_TIME") == rec["params"]["RTL_LOIT_TIME"]
    assert c.param("WPNAV_SPEED_UP") == rec["params"]["WPNAV_SPEED_UP"]
    assert c.param("WPNAV_SPEED_DN") == rec["params"]["WPNAV_SPEED_DN"]
    # as recorded: north at 1 m/s until 7.25 m from home, then zero for 4 s
    t0 = c.now
    while c.pos[0] < 7.25:
        assert c.now - t0 < 15
        if round((c.now - t0) / SETPOINT_PERIOD) % 10 == 0:
            c.gcs_seen()
        c.set_velocity(1.0, 0, 0, None)
        run(c, SETPOINT_PERIOD)
    with_gcs(c, 4.0)
    c.gcs_seen()  # the last heartbeat
    assert near(c.pos[0], rec["pos_at_failsafe"][0], 0.05)
    track = Track()
    run(c, 60.0, track)
    t_rtl = track.first(lambda r: r[5] is CopterMode.RTL)
    assert t_rtl == pytest.approx(rec["mode_RTL_heartbeat_after_last_hb_s"], abs=0.25)
    assert rec["failsafe_statustext"] in [t.text for t in c.drain_texts()]
    rows = [(r[0] - t_rtl, *r[1:]) for r in track.rows if r[0] >= t_rtl]

    def first(cond: Any) -> float:
        return next(r[0] for r in rows if cond(r))

    alts = [r[3] for r in rows]
    assert near(max(alts), rec["rtl_max_alt_m"], 0.03)
    climb = [-r[4][2] for r in rows]
    assert near(max(climb), rec["rtl_climb_rate_max_mps"], 0.05)
    assert near(first(lambda r: r[3] > 14.5), rec["rtl_alt_14.5m_after_mode_change_s"], 0.1)
    leaving = first(lambda r: r[1] < rec["pos_at_failsafe"][0] - 0.1)
    assert near(leaving, rec["return_starts_after_mode_change_s"], 0.12)
    assert near(next(r[3] for r in rows if r[0] >= leaving), rec["alt_when_return_starts_m"], 0.05)
    assert near(max(math.hypot(r[4][0], r[4][1]) for r in rows), rec["return_horiz_speed_max_mps"], 0.1)
    assert max(abs(r[2]) for r in rows) < rec["return_max_east_deviation_m"] + 0.05  # a straight line home
    home_at = first(lambda r: math.hypot(r[1], r[2]) < 0.5)
    assert near(home_at, rec["within_0.5m_of_home_after_mode_change_s"], 0.1)
    descent = first(lambda r: r[0] > home_at and r[4][2] > 0.1)
    assert near(descent, rec["final_descent_starts_after_mode_change_s"], 0.1)
    high = [r[4][2] for r in rows if 11 < r[3] < 13.5 and r[0] > descent]
    assert near(sum(high) / len(high), rec["descent_rate_above_10m_steady_mps"], 0.1)
    assert near(first(lambda r: r[0] > descent and r[3] < 10), rec["alt_below_10m_after_mode_change_s"], 0.05)
    low = [r[4][2] for r in rows if 1 < r[3] < 8 and r[0] > descent]
    assert near(sum(low) / len(low), rec["descent_rate_below_10m_steady_mps"], 0.05)
    assert near(first(lambda r: not r[6]), rec["disarmed_heartbeat_after_mode_change_s"], 0.1)
    assert math.hypot(c.pos[0], c.pos[1]) < rec["touchdown_offset_from_home_m"] + 0.1
    for t, n, e, alt in rec["path_every_2s_rel_mode_change"]:
        r = min(rows, key=lambda r: abs(r[0] - t))
        assert math.dist((r[1], r[2], r[3]), (n, e, alt)) < 1.5, (t, r[1:4], (n, e, alt))
    with_gcs(c, 0.1, setpoints=False)
    assert "GCS Failsafe Cleared" in [t.text for t in c.drain_texts()]
    assert c.mode.value == rec["mode_after_resume"]


def test_no_failsafe_before_the_gcs_is_heard_or_when_disabled(char: dict) -> None:
    timeout = char["7_gcs_failsafe_land"]["params"]["FS_GCS_TIMEOUT"]
    never_heard = failsafe_copter(char, GcsFailsafe.LAND)
    run(never_heard, 3 * timeout)
    disabled = flying()
    disabled.gcs_seen()
    run(disabled, 3 * timeout)
    for c in (never_heard, disabled):
        assert c.mode is CopterMode.GUIDED and c.armed and not c.gcs_failsafe and c.altitude > 1.9


def test_failsafe_timeout_parameter_and_rc_override_keep_it_off(char: dict) -> None:
    c = failsafe_copter(char, GcsFailsafe.LAND)
    c.set_param("FS_GCS_TIMEOUT", 2.0)
    c.gcs_seen()
    # RC overrides from the GCS count as contact (heartbeats do not come here)
    run(c, 6.0, lambda c, t: c.override_rc([None] * 8) if round(t / DT) % 50 == 0 else None)
    assert c.mode is CopterMode.GUIDED
    run(c, 1.9)
    assert c.mode is CopterMode.GUIDED
    run(c, 0.2)
    assert c.mode is CopterMode.LAND and c.gcs_failsafe
    assert c.rc_override == [None] * 8  # the failsafe hands control back to the receiver


def test_failsafe_on_the_ground_disarms_and_disarmed_does_nothing(char: dict) -> None:
    timeout = char["7_gcs_failsafe_land"]["params"]["FS_GCS_TIMEOUT"]
    c = failsafe_copter(char, GcsFailsafe.RTL)
    assert c.set_mode("LAND", 9) is MavResult.ACCEPTED
    with_gcs(c, 8.0, setpoints=False)
    assert c.landed and not c.armed
    c.drain_texts()
    run(c, 3 * timeout)
    assert c.mode is CopterMode.LAND and not c.armed and c.drain_texts() == []  # disarmed: no RTL, nothing
    armed_on_ground = Copter()
    armed_on_ground.set_param("FS_GCS_ENABLE", float(GcsFailsafe.RTL))
    armed_on_ground.set_param("DISARM_DELAY", 0.0)
    armed_on_ground.set_mode("GUIDED", 4)
    assert armed_on_ground.arm() is MavResult.ACCEPTED
    armed_on_ground.gcs_seen()
    run(armed_on_ground, timeout + 0.2)
    assert not armed_on_ground.armed and armed_on_ground.mode is CopterMode.GUIDED


def test_failsafe_during_a_landing_follows_fs_options(char: dict) -> None:
    """FS_GCS_ENABLE=1 while LAND is under way: ArduCopter returns (RTL) unless FS_OPTIONS has "continue if
    landing" (8) set; the default 16 has not."""
    assert char["7_gcs_failsafe_land"]["params"]["FS_OPTIONS"] == 16
    for options, mode in ((16, CopterMode.RTL), (16 | 8, CopterMode.LAND)):
        c = flying(height=8.0)
        c.set_param("FS_GCS_ENABLE", float(GcsFailsafe.RTL))
        c.set_param("FS_OPTIONS", options)
        c.gcs_seen()
        assert c.set_mode("LAND", 9) is MavResult.ACCEPTED
        run(c, c.param("FS_GCS_TIMEOUT") + 0.2)
        assert c.gcs_failsafe and c.mode is mode and c.armed, options


def test_failsafe_leaves_pilot_modes_alone_with_fs_options_16(char: dict) -> None:
    assert char["7_gcs_failsafe_land"]["params"]["FS_OPTIONS"] == 16
    for options, mode in ((16, CopterMode.LOITER), (0, CopterMode.LAND)):
        c = failsafe_copter(char, GcsFailsafe.LAND)
        # a pilot on the radio holds the throttle centred (SITL's own receiver gives 1000)
        c.params = dataclasses.replace(c.params, receiver=(1500, 1500, 1500, 1500, 1800, 1000, 1000, 1800))
        c.set_param("FS_OPTIONS", options)
        assert c.set_mode("LOITER", 5) is MavResult.ACCEPTED
        c.gcs_seen()
        run(c, 6.0)
        assert c.gcs_failsafe and c.mode is mode, options


def test_each_failsafe_option_lands_or_returns() -> None:
    for action in GcsFailsafe:
        if action is GcsFailsafe.DISABLED:
            continue
        c = flying()
        c.set_param("FS_GCS_ENABLE", float(action))
        c.gcs_seen()
        run(c, c.param("FS_GCS_TIMEOUT") + 0.2)
        assert c.mode in (CopterMode.RTL, CopterMode.LAND), action
        run(c, 90.0)
        assert not c.armed and c.landed_state is Landed.ON_GROUND, action


def _trajectory(path: Path) -> list[dict[str, str]]:
    """The rows the sim process has flushed so far (a last line may still be half written)."""
    if not path.exists():
        return []
    with path.open() as f:
        return [r for r in csv.DictReader(f) if r.get("landed_state") in {s.value for s in Landed}]


def test_gcs_failsafe_through_the_mavlink_endpoint(mesh: Mesh, tmp_path: Path) -> None:
    """Heartbeats from MAV_GCS_SYSID only: a second system's heartbeats and the set-points do not keep the failsafe
    off; the copter lands after the pause and disarms; the failsafe clears when the GCS is back."""
    port = free_tcp_port()
    traj = tmp_path / "trajectory.csv"
    timeout = 2.0
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", "--trajectory", str(traj),
               "--param", f"FS_GCS_ENABLE={int(GcsFailsafe.LAND)}", "--param", f"FS_GCS_TIMEOUT={timeout:g}")
    c = connect(port)
    texts: list[tuple[float, str, int]] = []
    last_gcs_heartbeat = [0.0]

    def pump(seconds: float, heartbeat_from: int | None, setpoints: bool = True) -> None:
        end = time.monotonic() + seconds
        next_hb = time.monotonic()
        while time.monotonic() < end:
            if heartbeat_from is not None and time.monotonic() >= next_hb:
                c.mav.srcSystem = heartbeat_from
                c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
                c.mav.srcSystem = 255
                next_hb += HEARTBEAT_PERIOD
                if heartbeat_from == 255:
                    last_gcs_heartbeat[0] = time.time()
            if setpoints:
                c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 0, 0, 0,
                                                         0, 0, 0, 0, 0)
            m = c.recv_match(type="STATUSTEXT", blocking=True, timeout=SETPOINT_PERIOD)
            if m is not None:
                texts.append((time.time(), m.text, m.severity))  # the trajectory's clock

    try:
        pump(0.5, 255, setpoints=False)
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 4)
        send(c, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        send(c, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2)
        deadline = time.monotonic() + 20
        while not (rows := _trajectory(traj)) or float(rows[-1]["down"]) > -1.9:
            assert time.monotonic() < deadline, "no take-off"
            pump(0.5, 255, setpoints=False)
        pump(1.0, 255)
        silence = last_gcs_heartbeat[0]
        pump(timeout + 6.5, 200)  # only another system's heartbeats, and set-points
        failsafe = [(t, s) for t, text, s in texts if text == "GCS Failsafe"]
        assert len(failsafe) == 1 and failsafe[0][1] == mav.MAV_SEVERITY_WARNING
        assert timeout - 0.2 < failsafe[0][0] - silence < timeout + 1.2
        deadline = time.monotonic() + 15
        while not (rows := _trajectory(traj)) or rows[-1]["armed"] == "1":
            assert time.monotonic() < deadline, "not disarmed"
            pump(0.5, 200, setpoints=False)
        pump(1.5, 255, setpoints=False)
        assert "GCS Failsafe Cleared" in [text for _, text, _ in texts]
    finally:
        c.close()
    rows = _trajectory(traj)
    t_fs = failsafe[0][0]
    land = [r for r in rows if r["mode"] == "LAND"]
    assert land and all(r["mode"] == "LAND" for r in rows[rows.index(land[0]):])  # the mode stays LAND
    start = float(land[0]["time"])
    assert abs(start - t_fs) < 0.5
    pause = [r for r in land if float(r["time"]) - start < 3.5]
    assert all(abs(float(r["down"]) - float(pause[0]["down"])) < 0.05 for r in pause)  # holds before descending
    assert float(rows[-1]["down"]) > -0.05 and rows[-1]["armed"] == "0" and rows[-1]["landed_state"] == "ON_GROUND"


class _Wire:
    """A transport that keeps what the endpoint sends and is always connected."""

    connected = True

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def poll(self, timeout: float) -> bytes:
        return b""

    def send(self, data: bytes) -> None:
        self.sent.append(data)

    def close(self) -> None:
        pass


def test_only_mav_gcs_sysid_heartbeats_rc_and_manual_control_count_as_the_gcs() -> None:
    copter = flying()
    endpoint = SimEndpoint(copter, _Wire())

    def packet(sysid: int, build: Any) -> bytes:
        m = mav.MAVLink(None, srcSystem=sysid, srcComponent=190)
        return build(m).pack(m)

    def heard(data: bytes) -> bool:
        copter.gcs_last_seen = None
        endpoint.feed(data)
        return copter.gcs_last_seen is not None

    def heartbeat(m: Any) -> Any:
        return m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)

    assert heard(packet(255, heartbeat))
    assert not heard(packet(200, heartbeat))
    assert heard(packet(255, lambda m: m.manual_control_encode(1, 0, 0, 500, 0, 0)))
    assert heard(packet(255, lambda m: m.rc_channels_override_encode(1, 1, *([65535] * 8))))
    assert not heard(packet(200, lambda m: m.rc_channels_override_encode(1, 1, *([65535] * 8))))
    assert not heard(packet(255, lambda m: m.set_position_target_local_ned_encode(
        0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
    copter.set_param("MAV_GCS_SYSID", 200)
    assert heard(packet(200, heartbeat)) and not heard(packet(255, heartbeat))
