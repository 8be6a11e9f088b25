"""The simulated ArduCopter's pure core against the real ArduCopter 4.7 SITL recordings.

Every expected figure is read from shared/data/ardupilot (characteristics.json, *_events.csv); the tolerances
are the ones services/sim/core.py states: step timing within 25 %, speeds, stick gains, timeouts and landing
within 10-15 %.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path

import pytest

from common.mavlink import CopterMode, MavResult, mavutil
from services.sim.core import Copter, Landed

DT = 0.01
SETPOINT_PERIOD = 0.1  # the recordings sent set-points and overrides at 10 Hz


@pytest.fixture(scope="module")
def char(shared: Path) -> dict:
    return json.loads((shared / "ardupilot" / "characteristics.json").read_text())


def run(c: Copter, duration: float, each: Callable[[Copter, float], None] | None = None) -> None:
    """Step the copter for `duration` seconds; `each(c, t_rel)` is called before every step."""
    t0 = c.now
    n = round(duration / DT)
    for i in range(1, n + 1):
        t = t0 + i * DT
        if each is not None:
            each(c, t - t0)
        c.step(t)


def every(period: float, fn: Callable[[Copter], None]) -> Callable[[Copter, float], None]:
    state = {"next": 0.0}

    def each(c: Copter, t: float) -> None:
        if t + 1e-9 >= state["next"]:
            fn(c)
            state["next"] += period

    return each


def crossing(ts: list[float], vs: list[float], v0: float, target: float, frac: float) -> float:
    thr = v0 + frac * (target - v0)
    for t, v in zip(ts, vs, strict=True):
        if (v - thr) * (target - v0) >= 0:
            return t
    raise AssertionError(f"never crossed {thr}")


def flying(height: float = 2.0) -> Copter:
    c = Copter()
    assert c.set_mode("GUIDED", 4) is MavResult.ACCEPTED
    assert c.arm() is MavResult.ACCEPTED
    assert c.takeoff(height) is MavResult.ACCEPTED
    run(c, 6.0 + 1.5 * height)
    assert abs(c.altitude - height) < 0.1 and c.landed_state is Landed.IN_AIR
    return c


def near(actual: float, expected: float, rel: float, abs_: float = 0.0) -> bool:
    return abs(actual - expected) <= max(rel * abs(expected), abs_)


def test_takeoff_matches_recording(char: dict) -> None:
    rec = char["1_boot_and_arm"]
    c = Copter()
    c.set_mode("GUIDED", 4)
    c.arm()
    c.takeoff(2.0)
    ts, hs = [], []
    run(c, 10.0, lambda c, t: (ts.append(t), hs.append(c.altitude)))
    assert near(crossing(ts, hs, 0, 2, 0.05), rec["takeoff_t05_s"], 0.15)
    assert near(crossing(ts, hs, 0, 2, 0.50), rec["takeoff_t50_s"], 0.15)
    assert near(crossing(ts, hs, 0, 2, 0.95), rec["takeoff_t95_s"], 0.15)
    assert near(max(hs), rec["takeoff_alt_max"], 0.05)
    climb = [(hs[i + 1] - hs[i]) / DT for i in range(len(hs) - 1)]
    assert near(max(climb), rec["takeoff_climb_rate_max"], 0.1)


@pytest.mark.parametrize("axis", ["north", "east"])
def test_guided_velocity_step_and_stop(char: dict, axis: str) -> None:
    rec = char["2_guided_velocity_steps"]["responses"][axis]
    c = flying()
    i = 0 if axis == "north" else 1
    vel = (1.0, 0.0) if axis == "north" else (0.0, 1.0)
    ts, vs, ps = [], [], []

    def rec_(c: Copter, t: float) -> None:
        ts.append(t)
        vs.append(c.vel[i])
        ps.append(c.pos[i])

    cmd = every(SETPOINT_PERIOD, lambda c: c.set_velocity(vel[0], vel[1], 0.0, None))
    run(c, 4.0, lambda c, t: (cmd(c, t), rec_(c, t)))
    step = rec["step"]
    assert near(crossing(ts, vs, 0, 1, 0.632), step["t63_s"], 0.15)
    assert near(crossing(ts, vs, 0, 1, 0.95), step["t95_s"], 0.25)
    assert near(ps[-1] - ps[0], step["distance_during_leg_m"], 0.08)
    ts.clear(), vs.clear(), ps.clear()
    stop_from = c.pos[i]
    cmd = every(SETPOINT_PERIOD, lambda c: c.set_velocity(0.0, 0.0, 0.0, None))
    run(c, 3.0, lambda c, t: (cmd(c, t), rec_(c, t)))
    stop = rec["stop"]
    assert near(crossing(ts, vs, 1, 0, 0.632), stop["t63_s"], 0.15)
    assert near(c.pos[i] - stop_from, stop["distance_after_stop_cmd_m"], 0.15)
    if axis == "east":  # with yaw ignored the nose turns toward the travel direction
        assert math.degrees(c.yaw) == pytest.approx(step["yaw_change_deg_autoyaw"], abs=10)


def test_guided_climb_and_yaw_rate_steps(char: dict) -> None:
    resp = char["2_guided_velocity_steps"]["responses"]
    c = flying()
    ts, vs = [], []
    cmd = every(SETPOINT_PERIOD, lambda c: c.set_velocity(0, 0, -0.5, None))
    run(c, 3.0, lambda c, t: (cmd(c, t), ts.append(t), vs.append(-c.vel[2])))
    assert near(crossing(ts, vs, 0, 0.5, 0.632), resp["up"]["step"]["t63_s"], 0.15)
    assert near(crossing(ts, vs, 0, 0.5, 0.95), resp["up"]["step"]["t95_s"], 0.15)
    ts.clear(), vs.clear()
    cmd = every(SETPOINT_PERIOD, lambda c: c.set_velocity(1, 0, 0, 0.5, body=True))
    run(c, 4.0, lambda c, t: (cmd(c, t), ts.append(t), vs.append(c.yaw_rate)))
    step = resp["yaw_rate"]["step"]
    assert near(crossing(ts, vs, 0, 0.5, 0.632), step["t63_s"], 0.15)
    assert near(vs[-1], step["steady_mean_last_1s"], 0.05)


def test_guided_timeout_keeps_velocity_then_stops(char: dict) -> None:
    rec = char["3_guided_timeout"]
    c = flying()
    n = rec["burst_n_msgs"]
    period = (rec["burst_last_tx_s"] - rec["burst_first_tx_s"]) / (n - 1)
    for _ in range(n - 1):
        c.set_velocity(1, 0, 0, None)
        run(c, period)
    c.set_velocity(1, 0, 0, None)
    start = list(c.pos)
    ts, speeds = [], []
    run(c, 8.0, lambda c, t: (ts.append(t), speeds.append(math.hypot(c.vel[0], c.vel[1]))))
    # still flying the last set-point just before GUID_TIMEOUT, stopped a little later
    at_29 = speeds[round(2.9 / DT) - 1]
    assert near(at_29, rec["vx_at_last_tx_plus_2.9s"], 0.08)
    below = next(t for t, v in zip(ts, speeds, strict=True) if t > 2.0 and v < 0.1)
    assert near(below, rec["horiz_speed_below_0.1_after_last_tx_s"], 0.1)
    assert near(math.dist(start[:2], c.pos[:2]), rec["distance_after_last_tx_m"], 0.1)
    assert c.mode is CopterMode.GUIDED and c.armed


def _loiter(c: Copter) -> None:
    neutral = every(SETPOINT_PERIOD, lambda c: c.override_rc([1500, 1500, 1500, 1500, None, None, None, None]))
    run(c, 1.0, neutral)
    assert c.set_mode("LOITER", 5) is MavResult.ACCEPTED
    run(c, 2.0, neutral)


def _body(c: Copter) -> tuple[float, float]:
    cy, sy = math.cos(c.yaw), math.sin(c.yaw)
    return cy * c.vel[0] + sy * c.vel[1], -sy * c.vel[0] + cy * c.vel[1]


@pytest.mark.parametrize("stick", ["pitch_1350", "roll_1650"])
def test_loiter_stick_speed_and_brake(char: dict, stick: str) -> None:
    rec = char["4_loiter_rc"]["sticks"][stick]
    c = flying()
    _loiter(c)
    sticks = [1500, 1350, 1500, 1500] if stick == "pitch_1350" else [1650, 1500, 1500, 1500]
    axis = 0 if stick == "pitch_1350" else 1
    ts, vs = [], []
    cmd = every(SETPOINT_PERIOD, lambda c: c.override_rc(sticks + [None] * 4))
    start = list(c.pos)
    run(c, 4.0, lambda c, t: (cmd(c, t), ts.append(t), vs.append(_body(c)[axis])))
    assert near(vs[-1], rec["value_at_end_of_leg"], 0.08)
    assert near(crossing(ts, vs, 0, rec["target"], 0.5), rec["t50_s"], 0.2)
    assert near(math.dist(start[:2], c.pos[:2]), rec["distance_m"], 0.1)
    assert abs(c.altitude - 2.0) < 0.05  # throttle 1500 holds the height
    ts.clear(), vs.clear()
    brake_from = list(c.pos)
    centre = every(SETPOINT_PERIOD, lambda c: c.override_rc([1500] * 4 + [None] * 4))
    run(c, 5.0, lambda c, t: (centre(c, t), ts.append(t), vs.append(_body(c)[axis])))
    after = rec["after_centre"]
    below = next(t for t, v in zip(ts, vs, strict=True) if v < after["threshold"])
    assert near(below, after["time_to_below_threshold_s"], 0.15)
    assert near(math.dist(brake_from[:2], c.pos[:2]), after["stopping_distance_m"], 0.1)
    assert min(vs) > -0.1  # no reverse motion


def test_loiter_throttle_and_yaw_sticks(char: dict) -> None:
    sticks = char["4_loiter_rc"]["sticks"]
    c = flying()
    _loiter(c)
    ts, vs = [], []
    cmd = every(SETPOINT_PERIOD, lambda c: c.override_rc([1500, 1500, 1700, 1500] + [None] * 4))
    run(c, 3.0, lambda c, t: (cmd(c, t), ts.append(t), vs.append(-c.vel[2])))
    thr = sticks["throttle_1700"]
    assert near(vs[-1], thr["steady_climb_mps"], 0.05)
    assert near(crossing(ts, vs, 0, vs[-1], 0.632), thr["t63_s"], 0.15)
    run(c, 5.0, every(SETPOINT_PERIOD, lambda c: c.override_rc([1500] * 4 + [None] * 4)))
    ts.clear(), vs.clear()
    cmd = every(SETPOINT_PERIOD, lambda c: c.override_rc([1500, 1500, 1500, 1700] + [None] * 4))
    run(c, 2.0, lambda c, t: (cmd(c, t), ts.append(t), vs.append(c.yaw_rate)))
    yaw = sticks["yaw_1700"]
    assert near(vs[-1], yaw["steady_yaw_rate_radps"], 0.05)
    assert near(crossing(ts, vs, 0, vs[-1], 0.632), yaw["t63_s"], 0.15)


def test_rc_override_timeout_falls_back_to_the_receiver(char: dict) -> None:
    rec = char["4_loiter_rc"]
    c = flying(height=5.0)
    _loiter(c)
    c.override_rc([1500] * 4 + [None] * 4)
    ts, chans, vd = [], [], []
    run(c, 10.0, lambda c, t: (ts.append(t), chans.append(c.rc_channels()), vd.append(c.vel[2])))
    fell_back = next(t for t, ch in zip(ts, chans, strict=True) if ch[2] != 1500)
    # RC_CHANNELS is sampled at 10 Hz in the recording: allow one sample
    assert fell_back == pytest.approx(rec["rc_channels_fallback_after_last_override_s"], abs=0.12)
    assert chans[-1] == rec["rc_channels_after_fallback"]
    assert near(max(vd), rec["descent_rate_max_after_fallback"], 0.05)
    assert c.mode is CopterMode.LOITER and c.armed and c.landed_state is Landed.ON_GROUND  # as recorded: still armed


def test_land_descends_and_disarms(char: dict) -> None:
    rec = char["5_land"]
    c = flying(height=rec["alt_at_land_cmd"])
    assert c.set_mode("LAND", 9) is MavResult.ACCEPTED
    ts, vd, armed = [], [], []
    run(c, 9.0, lambda c, t: (ts.append(t), vd.append(c.vel[2]), armed.append(c.armed)))
    assert near(max(vd), rec["descent_rate_steady_mps"], 0.1)
    disarmed_at = ts[armed.index(False)]
    assert near(disarmed_at, rec["disarmed_after_land_cmd_s"], 0.1)
    texts = [t.text for t in c.drain_texts()]
    assert any(t.startswith("SIM Hit ground at 0.5") for t in texts) and "Disarming motors" in texts


def _params(s: str) -> dict[str, float]:
    return {k: float(v) for k, v in (p.split("=") for p in s.split())}


def test_command_results_match_the_recorded_acks(shared: Path) -> None:
    """Replay what the recording sent in scenarios 5 and 6 (refusals, modes, arming) and compare every ACK."""
    pymavlink = mavutil()  # only for ArduCopter's mode numbers; the core itself has no MAVLink
    mav = pymavlink.mavlink
    compared = 0
    for scenario in ("5_land", "6_bad_commands"):
        c = Copter()
        if scenario == "5_land":  # scenario 4 left it on the ground in LOITER, still armed
            c.set_mode("GUIDED", 4)
            c.arm()
            c.set_mode("LOITER", 5)
        with (shared / "ardupilot" / f"{scenario}_events.csv").open() as f:
            rows = [r for r in csv.DictReader(f) if r["action"] == "COMMAND_LONG" and r["ack_result_name"]]
        for r in rows:
            cmd, p = int(r["command"]), _params(r["params"])
            if cmd == mav.MAV_CMD_DO_SET_MODE:
                got = c.set_mode(pymavlink.mode_mapping_acm.get(int(p["p2"])), int(p["p2"]))
            elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                got = c.arm() if p["p1"] else c.disarm()
            elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
                got = c.takeoff(p["p7"])
                if got is MavResult.ACCEPTED:
                    run(c, 9.0)
            else:
                got = MavResult.UNSUPPORTED
            assert got.value == r["ack_result_name"], f"{scenario} t={r['t_s']} {r['msg']} {r['note']}"
            compared += 1
            run(c, 0.5)
    assert compared >= 15
    texts = [t.text for t in c.drain_texts()]
    assert "No such mode 99" in texts and "No such mode 8" in texts


def test_a_mode_it_does_not_fly_is_refused_like_an_unknown_number() -> None:
    c = Copter()
    for mode in (CopterMode.ACRO, CopterMode.AUTO, CopterMode.BRAKE):
        assert c.set_mode(mode, mode.number) is MavResult.FAILED and c.mode is CopterMode.STABILIZE
        assert [t.text for t in c.drain_texts()] == [f"No such mode {mode.number}"]
    for mode in (CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.POSHOLD, CopterMode.GUIDED):
        assert c.set_mode(mode, mode.number) is MavResult.ACCEPTED and c.mode is mode


def test_need_position_estimate_then_arm(char: dict) -> None:
    boot = char["1_boot_and_arm"]
    delay = 5.0
    c = Copter(position_estimate_after_s=delay)
    assert c.set_mode("GUIDED", 4) is MavResult.ACCEPTED  # allowed without a position, as recorded
    assert c.arm() is MavResult.FAILED
    assert "Arm: Need Position Estimate" in boot["refusal_texts"]
    assert [t.text for t in c.drain_texts()] == ["Arm: Need Position Estimate"]
    run(c, delay)
    assert c.arm() is MavResult.ACCEPTED and c.armed


def test_disarm_delay_on_the_ground_and_forced_disarm() -> None:
    c = Copter()
    c.set_mode("GUIDED", 4)
    c.arm()
    run(c, 9.5)
    assert c.armed
    run(c, 1.0)
    assert not c.armed  # DISARM_DELAY with the receiver's throttle low
    c = flying()
    assert c.disarm(force=False) is MavResult.FAILED and c.armed
    assert c.disarm(force=True) is MavResult.ACCEPTED and not c.armed


def test_stabilize_needs_low_throttle_to_arm_and_no_position() -> None:
    c = Copter(position_estimate_after_s=100)
    c.override_rc([1500, 1500, 1500, 1500, None, None, None, None])
    assert c.arm() is MavResult.FAILED
    assert [t.text for t in c.drain_texts()] == ["Arm: Throttle too high"]
    c.override_rc([None, None, 0, None, None, None, None, None])  # release: the receiver's 1000 again
    assert c.arm() is MavResult.ACCEPTED  # STABILIZE needs no position estimate


def test_guided_attitude_target_leans_and_times_out() -> None:
    c = flying()
    pitch = math.radians(-10)  # nose down: forward
    cmd = every(SETPOINT_PERIOD, lambda c: c.set_attitude(0.0, pitch, c.yaw, 0.5))
    run(c, 2.0, cmd)
    fwd, _ = _body(c)
    assert fwd > 1.0 and abs(c.altitude - 2.0) < 0.1
    run(c, 10.0)  # no target: after GUID_TIMEOUT it levels and drag slows it
    assert _body(c)[0] < fwd / 2


def test_guided_attitude_thrust_climbs_and_yaw_is_followed() -> None:
    c = flying()
    target_yaw = c.yaw + 0.5
    cmd = every(SETPOINT_PERIOD, lambda c: c.set_attitude(0.0, 0.0, target_yaw, 0.6))
    run(c, 2.0, cmd)
    assert c.altitude > 2.3 and -c.vel[2] > 0.3  # thrust above 0.5 climbs
    assert abs(c.yaw - target_yaw) < 0.05


def test_mode_change_by_another_gcs_then_the_guided_stream_resumes(char: dict) -> None:
    """Recording 10: A streams N 1 m/s in GUIDED (with centred RC overrides); B switches to LOITER, later back to
    GUIDED. LOITER ignores A's set-points and brakes; GUIDED flies A's stream again from A's next set-point."""
    rec = char["10_mode_change_by_other"]
    c = flying()
    sticks = [1500, 1500, 1500, 1500, None, None, None, None]
    answers: list[bool] = []
    ts, vx, flown = [], [], []

    def a_sends(north: float) -> Callable[[Copter], None]:
        def send(c: Copter) -> None:
            c.override_rc(sticks)
            answers.append(c.set_velocity(north, 0.0, 0.0, None))
        return send

    def leg(seconds: float, north: float, offset: float = 0.0) -> None:
        cmd = every(SETPOINT_PERIOD, a_sends(north))
        ts.clear(), vx.clear(), flown.clear()
        if offset:
            run(c, offset, lambda c, t: (ts.append(t), vx.append(c.vel[0]), flown.append(c.velocity_flown)))
        run(c, seconds - offset, lambda c, t: (cmd(c, t), ts.append(offset + t), vx.append(c.vel[0]),
                                               flown.append(c.velocity_flown)))

    c.drain_texts()
    leg(2.0, 0.0)
    leg(4.0, 1.0)  # the recording's protocol: zero 2 s, then N 1 m/s; B's LOITER 4 s later
    assert near(c.vel[0], rec["vx_at_loiter_cmd"], 0.05)
    assert c.set_mode("LOITER", 5) is MavResult.ACCEPTED  # from B: commands are not restricted to the GCS sysid
    answers.clear()
    leg(rec["B_guided_cmd_s"] - rec["B_loiter_cmd_s"], 1.0)
    assert answers and not any(answers) and c.drain_texts() == []  # ignored, silently
    below = next(t for t, v in zip(ts, vx, strict=True) if v < 0.1)
    assert near(below, rec["loiter_speed_below_0.1_after_s"], 0.2)
    assert abs(c.vel[0]) < 0.05
    assert c.set_mode("GUIDED", 4) is MavResult.ACCEPTED
    answers.clear()
    leg(5.0, 1.0, offset=rec["first_A_setpoint_after_guided_cmd_s"])
    assert all(answers)
    assert all(f is None for t, f in zip(ts, flown, strict=True) if t < rec["first_A_setpoint_after_guided_cmd_s"])
    assert flown[-1] == (1.0, 0.0, 0.0)
    for key, level in (("vx_ge_0.5_after_guided_s", 0.5), ("vx_ge_0.9_after_guided_s", 0.9)):
        assert near(next(t for t, v in zip(ts, vx, strict=True) if v >= level), rec[key], 0.2), key
