"""kill -9 of capture, handpose, gesture, arbiter or flightlink while flying in CONTROL (faults).

Every service is a real process on a private mesh: sim <- (MAVLink tap) <- flightlink <- arbiter <- gesture, plus
capture and handpose. The operator's hand is the gesture package's parametric hand published as Hand messages,
so the real gesture service classifies the shapes and the real arbiter flies them. capture runs the synthetic
source at a rate so low (one frame per 100 s) that handpose holds its liveliness token without putting "no hand"
messages into the operator's stream: the arbiter watches both tokens, which is what these tests kill.

What is asserted is what reached the vehicle: the velocity set-points on the MAVLink wire (the tap) and the
vehicle's state in Telemetry, timed from the kill by message and wire time stamps. With flightlink itself killed
there is no Telemetry: what the vehicle did is read from the simulated copter's own trajectory file.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import pytest

from common.autopilot import RECOMMENDED_FAILSAFE
from common.messages import Action
from tools.bench.flying import (
    G,
    arm_and_take_off,
    enter_control,
    fly_forward,
    horizontal_speed,
    missing_models,
)
from tools.bench.rig import Rig

HOVER_WITHIN_S = 0.25
STALE_LAND_S = 6.0  # arbiter --stale-land-s: long enough for a restarted handpose to load MediaPipe first
FLIGHTLINK_LAND_S = 4.0  # flightlink --land-after: the timeout that lands when the arbiter is gone
PERCEPTION_ARGS = {"capture": ("--source", "synthetic", "--fps", "0.01", "--width", "160", "--height", "120"),
                   "handpose": ()}


@pytest.fixture(autouse=True)
def _models():
    why = missing_models(handpose=True)
    if why:
        pytest.skip(why)


def _rig(mesh) -> Rig:
    rig = Rig(mesh, arbiter_args=("--stale-land-s", str(STALE_LAND_S), "--takeoff-height", "1.0"),
              flightlink_args=("--land-after", str(FLIGHTLINK_LAND_S)))
    rig.start_core()
    hp = rig.start("handpose", *PERCEPTION_ARGS["handpose"], wait=False)
    cap = rig.start("capture", *PERCEPTION_ARGS["capture"], wait=False)
    mesh.wait_alive("handpose", 60, hp)
    mesh.wait_alive("capture", 60, cap)
    return rig


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["capture", "handpose", "gesture", "arbiter"])
def test_kill_9_while_flying_in_control_hovers_then_lands_and_never_resumes_by_itself(mesh, victim):
    rig = _rig(mesh)
    late: list[str] = []  # the timing checks are reported after the whole scenario has run
    with rig.flying() as (op, watch):
        tap = rig.tap
        assert tap is not None
        arm_and_take_off(op, watch, height=1.0)
        enter_control(op, watch)
        fly_forward(op, watch, tap)

        # 1. kill -9: the vehicle gets a zero set-point within 250 ms, then only zeros, and stops
        t_kill = time.time()
        rig.procs[victim].kill9()
        tap.until("hover (zero velocity)", lambda w: w.is_zero(), after=t_kill, timeout=3)
        watch.until("the vehicle stopped", lambda t, c: t is not None and horizontal_speed(t) < 0.15, 8)
        t_stopped = time.time()
        # the hover that counts starts after the last non-zero write: a one-frame classifier flicker may hover
        # for a frame just before the kill takes effect, and flying on after the 250 ms would be the failure
        moving = [w.t for w in tap.since(t_kill) if not w.is_zero()]
        zero = next(w for w in tap.since(max(moving, default=t_kill)) if w.is_zero())
        hover_s = zero.t - t_kill
        last_cmd = max((w.t for w in tap.since(t_kill - 1.0) if w.t < t_kill), default=t_kill)
        print(f"kill -9 {victim}: from {hover_s * 1000:.0f} ms after the kill only zero set-points on the wire "
              f"({(zero.t - last_cmd) * 1000:.0f} ms after the last write before it)")
        if hover_s > HOVER_WITHIN_S:
            late.append(f"non-zero set-points reached the autopilot until {hover_s * 1000:.0f} ms after kill -9 of "
                        f"{victim} (target: only zeros from {HOVER_WITHIN_S * 1000:.0f} ms)")
        tele = watch.tele
        assert tele is not None and tele.airborne and tele.armed, "hovering in the air, not landed"

        # 2. restart it: the operator still shows five tilted forward, but CONTROL does not come back by itself
        t_alive = rig.restart(victim)
        watch.until("1.5 s of commands after the restart",
                    lambda t, c: c is not None and c.header.stamps.get("arbiter", 0.0) > t_alive + 1.5, 10)
        after = watch.commands_since(t_alive)
        assert after, "the arbiter commands after the restart"
        assert all(c.state != "CONTROL" for c in after), f"CONTROL resumed by itself: {after[-1].note}"
        assert all(c.setpoint.is_zero() for c in after), "a set-point without the operator re-entering CONTROL"
        assert all(w.is_zero() for w in tap.since(zero.t)), "a non-zero set-point on the wire after the restart"
        held = [s.msg.position_ned for s in watch.telemetry_since(t_stopped)]
        drift = max(math.dist(held[0][:2], p[:2]) for p in held)
        assert drift < 0.5, f"position not held while hovering: drifted {drift:.2f} m"

        # 3. the operator re-enters CONTROL: the hand flies again
        op.show(G.FIVE)
        enter_control(op, watch)
        fly_forward(op, watch, tap)

        # 4. kill -9 again and leave it dead: hover, then LAND after the configured timeout, then stay down
        timeout = FLIGHTLINK_LAND_S if victim == "arbiter" else STALE_LAND_S
        t_kill2 = time.time()
        rig.procs[victim].kill9()
        zero2 = tap.until("hover after the second kill", lambda w: w.is_zero(), after=t_kill2, timeout=3)
        if zero2.t - t_kill2 > HOVER_WITHIN_S:
            late.append(f"second kill: zero set-point after {(zero2.t - t_kill2) * 1000:.0f} ms")
        t_land = watch.until("mode LAND", lambda t, c: t is not None and t.mode == "LAND", timeout + 6)
        waited = t_land - t_kill2
        print(f"kill -9 {victim} again: zero set-point after {(zero2.t - t_kill2) * 1000:.0f} ms, "
              f"LAND after {waited:.2f} s (timeout {timeout:g} s)")
        assert waited >= timeout - 0.3, f"landed {waited:.1f} s after the kill, before the {timeout:g} s timeout"
        assert waited <= timeout + 2.0, f"landed only {waited:.1f} s after the kill (timeout {timeout:g} s)"
        t_down = watch.until("landed and disarmed", lambda t, c: t is not None and not t.armed and not t.airborne, 40)
        # the operator keeps showing five: nothing may arm or lift the vehicle again
        watch.until("2 s of telemetry on the ground", lambda t, c: bool(watch.teles) and watch.teles[-1].t > t_down + 2, 5)
        since_land = watch.telemetry_since(t_land)
        armed_again = [s for s in since_land if s.t > t_down and s.msg.armed]
        assert not armed_again, "re-armed by itself after landing"
        climbs = [s for s in since_land if s.msg.velocity_ned[2] < -0.3]
        assert not climbs, "climbed (took off) by itself after the landing began"
        assert not [c for c in watch.commands_since(t_kill2) if c.action in (Action.ARM, Action.TAKEOFF)]
    assert not late, "; ".join(late)


def _trajectory(path: Path) -> list[dict[str, str]]:
    """The simulated copter's rows so far (it flushes once a second; a half-written last line is left out)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return [r for r in rows if r.get("landed_state")]


def _until_row(path: Path, what: str, pred, after: float, timeout: float) -> dict[str, str]:
    deadline = time.monotonic() + timeout
    while True:
        row = next((r for r in _trajectory(path) if float(r["time"]) >= after and pred(r)), None)
        if row is not None:
            return row
        if time.monotonic() > deadline:
            rows = [r for r in _trajectory(path) if float(r["time"]) >= after]
            last = rows[-1] if rows else None
            raise AssertionError(f"the simulated copter: no {what} within {timeout:g} s; last row {last}")
        time.sleep(0.2)  # the file is written by another process: poll it


@pytest.mark.slow
def test_kill_9_of_flightlink_in_control_the_autopilot_lands_by_itself(mesh, tmp_path):
    """flightlink is the only one talking to the autopilot: when it dies, only the autopilot's own GCS failsafe
    (which the launchers configure as `omnirace autopilot setup` does) can bring the vehicle down."""
    traj = tmp_path / "trajectory.csv"
    timeout = RECOMMENDED_FAILSAFE["FS_GCS_TIMEOUT"]
    rig = Rig(mesh, arbiter_args=("--takeoff-height", "1.0"), sim_extra=("--trajectory", str(traj)))
    rig.start_core()
    with rig.flying() as (op, watch):
        tap = rig.tap
        assert tap is not None
        arm_and_take_off(op, watch, height=1.0)
        enter_control(op, watch)
        fly_forward(op, watch, tap)
        sim = rig.status("sim")
        assert sim is not None and sim.details["mode"] == "GUIDED" and sim.details["armed"]
        target = sim.details["velocity_target"]
        assert target is not None and math.hypot(*target[:2]) > 0.3, f"not flying a velocity demand: {target}"

        t_kill = time.time()
        rig.procs["flightlink"].kill9()
        land = _until_row(traj, "failsafe LAND or RTL", lambda r: r["mode"] in ("LAND", "RTL"), t_kill,
                          timeout + 6)
        waited = float(land["time"]) - t_kill
        print(f"kill -9 flightlink: the autopilot in {land['mode']} {waited:.2f} s after the kill "
              f"(FS_GCS_TIMEOUT {timeout:g} s)")
        assert waited <= timeout + 1.0, f"{land['mode']} only {waited:.1f} s after the kill (FS_GCS_TIMEOUT {timeout:g} s)"
        down = _until_row(traj, "touchdown and disarm", lambda r: r["armed"] == "0", float(land["time"]), 40)
        assert down["landed_state"] == "ON_GROUND" and abs(float(down["down"])) < 0.2, down
        # between the failsafe and the disarm the vehicle only went down
        rows = [r for r in _trajectory(traj) if float(land["time"]) <= float(r["time"]) <= float(down["time"])]
        assert all(r["mode"] == land["mode"] for r in rows), "the failsafe's mode was left before the disarm"
        if land["mode"] == "LAND":
            assert max(-float(r["down"]) for r in rows) < -float(land["down"]) + 0.3, "climbed while landing"
