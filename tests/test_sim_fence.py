"""The simulated ArduCopter's fences against the real ArduCopter 4.7 SITL recordings 9 and 9b (avoidance on, the
default: GUIDED set-points stop FENCE_MARGIN inside) and 9c and 9d (AVOID_ENABLE=0: a breach, RTL, manual
recovery). The scenarios run on the pure core with a fake clock, configured with the PARAM_SETs the recording
client sent; one test goes through the sim process's MAVLink endpoint."""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from common.autopilot import FenceAction
from common.mavlink import CopterMode, MavResult
from services.sim.core import Copter, Landed, Severity
from tests.support import Mesh
from tests.test_sim_core import DT, SETPOINT_PERIOD, flying, near, run
from tests.test_sim_link import ack, connect, free_tcp_port, mav, send

SEVERITY = {int(getattr(mav, f"MAV_SEVERITY_{s.value}")): s for s in Severity}


@pytest.fixture(scope="module")
def char(shared: Path) -> dict:
    return json.loads((shared / "ardupilot" / "characteristics.json").read_text())


def recorded_texts(shared: Path, scenario: str) -> list[tuple[float, str, Severity]]:
    with (shared / "ardupilot" / f"{scenario}.csv").open() as f:
        return [(float(r["t_s"]), r["text"], SEVERITY[int(r["severity"])]) for r in csv.DictReader(f)
                if r["msg"] == "STATUSTEXT" and int(r["severity"]) in SEVERITY]


def fenced(rec: dict) -> Copter:
    """Flying at 2 m with the parameters the recording set before its legs (the last FENCE_ENABLE=0 is after)."""
    c = flying()
    sets = [s[0].split()[0].split("=") for s in rec["param_set"]]
    for name, value in sets[:-1]:
        assert c.set_param(name, float(value)) == float(value), name
    assert sets[-1] == ["FENCE_ENABLE", "0"]
    c.drain_texts()
    return c


class Track:
    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float, float, float, CopterMode, Any]] = []  # t, n, e, alt, |v_h|, mode, flown

    def __call__(self, c: Copter, t: float) -> None:
        self.rows.append((t, c.pos[0], c.pos[1], c.altitude, math.hypot(c.vel[0], c.vel[1]), c.mode,
                          c.velocity_flown))


def stream(c: Copter, north: float, down: float, seconds: float, track: Track | None = None) -> list[bool]:
    """GUIDED velocity set-points at 10 Hz, as the recordings sent them; what each set_velocity answered."""
    answers = []
    t0 = c.now
    while c.now - t0 < seconds - 1e-9:
        answers.append(c.set_velocity(north, 0.0, down, None))
        if track is None:
            run(c, SETPOINT_PERIOD)
        else:
            run(c, SETPOINT_PERIOD, lambda c, t, base=c.now - t0: track(c, base + t))
    return answers


def test_altitude_fence_with_avoidance_levels_off_at_the_margin(char: dict) -> None:
    rec = char["9_fence_altitude"]
    c = fenced(rec)
    track = Track()
    stream(c, 0.0, -1.0, rec["climb_leg_duration_s"], track)
    alts = [r[3] for r in track.rows]
    assert near(max(alts), rec["alt_max"], 0.01) and near(alts[-1], rec["alt_end_of_leg"], 0.01)
    assert max(alts) < c.param("FENCE_ALT_MAX") - c.param("FENCE_MARGIN") + 0.05
    within = next(r[0] for r in track.rows if r[3] > rec["alt_max"] - 0.1)
    assert near(within, rec["alt_within_0.1m_of_cap_after_s"], 0.2)
    climb = [(alts[i + 1] - alts[i]) / DT for i in range(len(alts) - 1)]
    assert near(max(climb), rec["climb_rate_peak_mps"], 0.15)
    for t, vz in rec["position_target_vz_every_0.5s"][1:6]:  # the limited target, as POSITION_TARGET showed it
        flown = min(track.rows, key=lambda r: abs(r[0] - t))[6]
        assert flown[2] == pytest.approx(vz, abs=0.12), t
    assert c.mode is CopterMode.GUIDED and c.drain_texts() == [] and c.fence_breach_count == 0
    assert rec["statustext_during_climb"] == [t for t in rec["statustext_during_climb"] if t.startswith("EKF3")]


def test_circle_fence_with_avoidance_stops_at_the_margin(char: dict) -> None:
    rec = char["9b_fence_circle"]
    c = fenced(rec)
    track = Track()
    stream(c, 2.0, 0.0, rec["leg_duration_s"], track)
    norths = [r[1] for r in track.rows]
    assert near(max(norths), rec["north_max_m"], 0.02)
    assert near(norths[-1], rec["north_end_of_leg_m"], 0.01)
    stopped = next(r[0] for r in track.rows if r[0] > 3 and r[4] < 0.1)
    assert near(stopped, rec["speed_below_0.1_after_leg_start_s"], 0.1)
    for t, vx in rec["position_target_vx_every_0.5s"]:
        if t < 5.5:
            flown = min(track.rows, key=lambda r: abs(r[0] - t))[6]
            assert flown[0] == pytest.approx(vx, abs=0.3), t
    assert c.mode is CopterMode.GUIDED and rec["statustext_during_leg"] == [] and c.drain_texts() == []


def test_altitude_breach_without_avoidance_rtl_then_manual_recovery(char: dict, shared: Path) -> None:
    rec = char["9c_fence_altitude_no_avoid"]
    texts = recorded_texts(shared, "9c_fence_altitude_no_avoid")
    c = fenced(rec)
    track = Track()
    answers = stream(c, 0.0, -1.0, rec["breach_statustext_s"] - rec["climb_leg_start_s"] + 4.0, track)
    breach = next(r for r in track.rows if r[5] is CopterMode.RTL)
    assert breach[3] == pytest.approx(rec["alt_at_breach_mode_change_m"], abs=0.1)
    got = c.drain_texts()
    assert [t.text for t in got[:2]] == rec["breach_statustext"]
    want = [(text, sev) for t, text, sev in texts if abs(t - rec["breach_statustext_s"]) < 0.1]
    assert [(t.text, t.severity) for t in got[:2]] == want
    assert c.fence_breach_count == 1 and c.mode.value == rec["mode_after_breach"]
    # the climb set-points sent in RTL are refused and not flown
    assert not any(answers[-30:]) and rec["command_ack_rows_after_breach_before_guided_cmd"] == 0
    after = [r for r in track.rows if r[0] >= breach[0]]
    top = max(after, key=lambda r: r[3])
    assert top[3] == pytest.approx(rec["max_alt_after_breach_m"], abs=0.3)
    assert top[0] - breach[0] == pytest.approx(rec["max_alt_after_breach_at_s"], abs=0.4)
    assert after[-1][3] == pytest.approx(rec["alt_every_0.5s_from_breach"][-1][1], abs=0.05)
    cleared = next(t for t, text, _ in texts if text == "Fence breach cleared")
    ours = [t for t in got if t.text == "Fence breach cleared"]
    assert len(ours) == 1
    # back to GUIDED while RTL is still the fence's action: accepted; the climb now goes on well past the fence
    assert rec["guided_again_ack"] == "ACCEPTED" and cleared < rec["guided_again_cmd_s"]
    assert c.set_mode("GUIDED", 4) is MavResult.ACCEPTED
    stream(c, 0.0, 0.0, rec["second_climb_start_s"] - rec["guided_again_cmd_s"])
    stream(c, 0.0, -1.0, rec["second_climb_mode_change_s"] - rec["second_climb_start_s"])
    assert c.mode is CopterMode.GUIDED and c.altitude == pytest.approx(rec["second_climb_alt_at_mode_change"], rel=0.05)
    assert c.fence_breach_count == 2  # counted (FENCE_STATUS), but no text and no action in the recovery window
    assert [t.text for t in c.drain_texts()] == []
    assert c.set_mode("LAND", 9) is MavResult.ACCEPTED
    assert [t.text for t in c.drain_texts()] == ["Manual recovery started"]
    assert [text for t, text, _ in texts if abs(t - rec["second_climb_mode_change_s"]) < 0.1] == [
        "Manual recovery started"]


def test_circle_breach_without_avoidance_returns_home_and_lands(char: dict, shared: Path) -> None:
    rec = char["9d_fence_circle_no_avoid"]
    texts = recorded_texts(shared, "9d_fence_circle_no_avoid")
    c = fenced(rec)
    track = Track()
    answers = stream(c, 2.0, 0.0, 12.0, track)
    breach = next(r for r in track.rows if r[5] is CopterMode.RTL)
    assert breach[1] == pytest.approx(rec["dist_from_home_at_breach_m"], abs=0.25)
    got = [(t.text, t.severity) for t in c.drain_texts()]
    assert got == [(text, sev) for t, text, sev in texts if abs(t - rec["mode_change_s"]) < 0.1]
    assert c.mode.value == rec["mode_after_breach"] and not any(answers[-40:])
    t0 = c.now - track.rows[-1][0]
    run(c, 60.0, lambda c, t: track(c, c.now - t0))
    after = [(r[0] - breach[0], *r[1:]) for r in track.rows if r[0] >= breach[0]]
    assert max(math.hypot(r[1], r[2]) for r in after) == pytest.approx(rec["max_dist_from_home_m"], abs=0.8)
    assert near(max(r[3] for r in after), rec["alt_max_after_breach"], 0.03)
    assert near(max(r[4] for r in after), rec["return_horiz_speed_max_mps"], 0.1)
    home = next(r[0] for r in after if math.hypot(r[1], r[2]) < 0.5)
    assert near(home, rec["within_0.5m_of_home_after_breach_s"], 0.12)
    assert not c.armed and c.landed_state is Landed.ON_GROUND
    disarmed = next(t for t, text, _ in texts if text == "Disarming motors")
    assert near(disarmed - rec["mode_change_s"], rec["disarmed_after_breach_s"], 0.1)
    assert math.hypot(c.pos[0], c.pos[1]) < rec["touchdown_offset_from_home_m"] + 0.1
    for t, n, e, alt in rec["path_every_1s_rel_breach"]:
        if t < 0:
            continue
        r = min(after, key=lambda r: abs(r[0] - t))
        assert math.dist((r[1], r[2], r[3]), (n, e, alt)) < 2.0, (t, r[1:4], (n, e, alt))


def test_fence_is_centred_on_where_it_armed_and_report_only_keeps_the_mode(char: dict) -> None:
    c = fenced(char["9d_fence_circle_no_avoid"])
    c.set_param("FENCE_ENABLE", 0)
    stream(c, 2.0, 0.0, 5.0)
    stream(c, 0.0, 0.0, 2.0)
    assert c.set_mode("LAND", 9) is MavResult.ACCEPTED
    run(c, 10.0)
    assert not c.armed
    away = c.pos[0]
    assert away > 8
    c.set_param("FENCE_ENABLE", 1)
    c.set_param("FENCE_ACTION", float(FenceAction.REPORT_ONLY))
    c.set_mode("GUIDED", 4)
    assert c.arm() is MavResult.ACCEPTED and c.takeoff(2.0) is MavResult.ACCEPTED
    run(c, 9.0)
    assert c.mode is CopterMode.GUIDED and c.fence_breach_count == 0  # 8+ m from the origin, at the new home
    stream(c, 2.0, 0.0, 8.0)
    assert c.pos[0] - away > c.param("FENCE_RADIUS")
    assert c.fence_breach_count == 1 and c.mode is CopterMode.GUIDED
    assert "Circle fence breached" in [t.text for t in c.drain_texts()]


def test_fence_breach_through_the_mavlink_endpoint(mesh: Mesh) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", "--param", "FENCE_ENABLE=1",
               "--param", "FENCE_TYPE=1", "--param", "FENCE_ALT_MAX=3", "--param", "AVOID_ENABLE=0")
    c = connect(port)
    try:
        send(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e5)
        assert ack(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL) is not None
        for command, params in ((mav.MAV_CMD_DO_SET_MODE, (1, 4)), (mav.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                                (mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 2))):
            send(c, command, *params)
            assert ack(c, command).result == mav.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 20
        while (m := c.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1)) is None \
                or m.relative_alt < 1900:
            assert time.monotonic() < deadline, "no take-off"
        seen: list[Any] = []
        deadline = time.monotonic() + 10
        while not any(m.get_type() == "HEARTBEAT" and m.custom_mode == 6 for m in seen):  # RTL
            assert time.monotonic() < deadline, "no fence action"
            c.mav.set_position_target_local_ned_send(0, 1, 1, mav.MAV_FRAME_LOCAL_NED, 3527, 0, 0, 0, 0, 0, -1,
                                                     0, 0, 0, 0, 0)
            end = time.monotonic() + SETPOINT_PERIOD
            while (m := c.recv_match(type=["FENCE_STATUS", "STATUSTEXT", "HEARTBEAT"], blocking=True,
                                     timeout=max(0.0, end - time.monotonic()))) is not None:
                seen.append(m)
        kinds = [m.get_type() for m in seen if m.get_type() != "HEARTBEAT"]
        assert kinds[:3] == ["FENCE_STATUS", "STATUSTEXT", "STATUSTEXT"]
        status = next(m for m in seen if m.get_type() == "FENCE_STATUS")
        assert status.breach_status == 1 and status.breach_count == 1
        assert status.breach_type == mav.FENCE_BREACH_MAXALT
        assert [m.text for m in seen if m.get_type() == "STATUSTEXT"][:2] == ["Max Alt fence breached",
                                                                           "Manual recovery started"]
    finally:
        c.close()


def test_after_manual_recovery_the_backup_fence_20_m_further_acts_again(char: dict) -> None:
    rec = char["9c_fence_altitude_no_avoid"]
    c = fenced(rec)
    stream(c, 0.0, -1.0, 4.0)
    assert c.mode is CopterMode.RTL and c.fence_breach_count == 1
    c.drain_texts()
    assert c.set_mode("GUIDED", 4) is MavResult.ACCEPTED  # still above FENCE_ALT_MAX: manual recovery
    assert [t.text for t in c.drain_texts()] == ["Manual recovery started"]
    track = Track()
    stream(c, 0.0, -1.0, 30.0, track)
    second = next(r for r in track.rows if r[5] is CopterMode.RTL)
    # the first breach was at about FENCE_ALT_MAX; the backup fence sits 20 m above where it was
    assert second[3] == pytest.approx(c.param("FENCE_ALT_MAX") + 20.0, abs=1.0)
    assert second[0] > 10.0  # not within the manual-recovery window
    assert [t.text for t in c.drain_texts()][:2] == ["Max Alt fence breached", "Manual recovery started"]
