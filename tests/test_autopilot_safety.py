"""The policy of services/flightlink/safety.py: when a vehicle may be armed, what `omnirace autopilot setup` writes.

The expected values are ArduCopter's (common/autopilot.py, from ../shared/data/ardupilot/params.csv), written out
here rather than taken from the code under test.
"""

from __future__ import annotations

import pytest

from common.autopilot import ARDUCOPTER_DEFAULTS, sim_args
from services.flightlink import safety

LINK = "tcp:127.0.0.1:5760"
SETUP_HINT = "run `omnirace autopilot setup --link tcp:127.0.0.1:5760`"
FAILSAFE_LAND = {"FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 3.0, "MAV_GCS_SYSID": 255.0}


def test_a_vehicle_as_it_comes_from_the_factory_is_not_armed_and_the_line_says_what_to_run():
    reason = safety.arm_refusal(ARDUCOPTER_DEFAULTS, 255, LINK)
    assert reason == f"arm refused: FS_GCS_ENABLE is 0 (no GCS failsafe): {SETUP_HINT}"
    assert "\n" not in reason


@pytest.mark.parametrize("enable", [1.0, 3.0, 4.0, 5.0, 7.0])
def test_any_failsafe_action_with_our_system_id_may_arm(enable):
    assert safety.arm_refusal({**FAILSAFE_LAND, "FS_GCS_ENABLE": enable}, 255, LINK) == ""


@pytest.mark.parametrize(("params", "why"), [
    ({"FS_GCS_TIMEOUT": 3.0, "MAV_GCS_SYSID": 255.0}, "FS_GCS_ENABLE could not be read"),
    ({**FAILSAFE_LAND, "FS_GCS_ENABLE": None}, "FS_GCS_ENABLE could not be read"),
    ({**FAILSAFE_LAND, "FS_GCS_ENABLE": 0.0}, "FS_GCS_ENABLE is 0 (no GCS failsafe)"),
    ({**FAILSAFE_LAND, "FS_GCS_ENABLE": 9.0}, "FS_GCS_ENABLE is 9, not a failsafe action"),
    ({**FAILSAFE_LAND, "MAV_GCS_SYSID": 200.0}, "MAV_GCS_SYSID is 200, not our --source-system 255"),
    ({**FAILSAFE_LAND, "MAV_GCS_SYSID": None}, "MAV_GCS_SYSID could not be read"),
])
def test_without_a_failsafe_that_counts_our_heartbeats_arm_is_refused_naming_the_parameter(params, why):
    reason = safety.arm_refusal(params, 255, LINK)
    assert reason.startswith(f"arm refused: {why}")
    assert reason.endswith(SETUP_HINT)
    assert "\n" not in reason


def test_the_system_id_compared_is_our_own():
    params = {**FAILSAFE_LAND, "MAV_GCS_SYSID": 200.0}
    assert safety.arm_refusal(params, 200, LINK) == ""
    assert "not our --source-system 201" in safety.arm_refusal(params, 201, LINK)


def test_allow_no_gcs_failsafe_lets_it_arm_anyway():
    assert safety.arm_refusal(ARDUCOPTER_DEFAULTS, 255, LINK, allow_no_failsafe=True) == ""


def test_setup_writes_the_failsafe_for_our_system_id_and_a_fence_one_margin_outside_the_envelope():
    plan = safety.setup_plan(ARDUCOPTER_DEFAULTS, 30.0, 0.0, 255)
    # FENCE_MARGIN is 2 m on ArduCopter 4.7: the fence sits 2 m above flightlink's 30 m ceiling; no radius: no circle
    assert plan == {"MAV_GCS_SYSID": 255.0, "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 3.0, "FENCE_TYPE": 1.0,
                    "FENCE_ACTION": 1.0, "FENCE_ALT_MAX": 32.0, "FENCE_ENABLE": 1.0}
    # who counts, then the failsafe; the fence's shape, then its switch
    names = list(plan)
    assert names.index("MAV_GCS_SYSID") < names.index("FS_GCS_ENABLE")
    assert names[-1] == "FENCE_ENABLE"


def test_setup_with_a_radius_adds_the_circle():
    plan = safety.setup_plan(ARDUCOPTER_DEFAULTS, 20.0, 50.0, 7)
    assert plan["FENCE_TYPE"] == 3.0  # ALT_MAX | CIRCLE
    assert plan["FENCE_RADIUS"] == 52.0
    assert plan["FENCE_ALT_MAX"] == 22.0
    assert plan["MAV_GCS_SYSID"] == 7.0


def test_setup_leaves_the_fence_alone_on_an_autopilot_without_one():
    plan = safety.setup_plan({"FS_GCS_ENABLE": 0.0, "FENCE_ENABLE": None}, 30.0, 0.0, 255)
    assert plan == {"MAV_GCS_SYSID": 255.0, "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 3.0}


def test_a_value_is_confirmed_through_float32_but_not_when_it_differs_or_is_missing():
    assert safety.confirmed(32.1, 32.099998474121094)  # 32.1 as a float32 comes back so
    assert safety.confirmed(5.0, 5.0)
    assert not safety.confirmed(3.0, 5.0)
    assert not safety.confirmed(3.0, None)
    assert not safety.confirmed(0.0, 0.01)


def test_descriptions_say_what_the_autopilot_does_without_us():
    assert safety.describe_failsafe(FAILSAFE_LAND, 255) == "LAND after 3 s without our heartbeat"
    assert safety.describe_failsafe(ARDUCOPTER_DEFAULTS, 255).startswith("none: FS_GCS_ENABLE is 0")
    assert safety.describe_fence(ARDUCOPTER_DEFAULTS) == "off"
    assert safety.describe_fence({"FENCE_ENABLE": 1.0, "FENCE_TYPE": 3.0, "FENCE_ALT_MAX": 32.0,
                                  "FENCE_RADIUS": 52.0, "FENCE_ACTION": 1.0}) == \
        "ceiling 32 m, radius 52 m, RTL_OR_LAND"
    assert safety.describe_fence({}) == "unknown"


def test_the_simulated_copter_of_the_launchers_starts_with_the_recommended_failsafe():
    assert sim_args() == ["--param", "FS_GCS_ENABLE=5", "--param", "FS_GCS_TIMEOUT=3"]
    assert safety.arm_refusal({"MAV_GCS_SYSID": 255.0, "FS_GCS_ENABLE": float(sim_args()[1].split("=")[1])},
                              255, LINK) == ""


def test_launchers_hand_the_stored_signing_key_to_their_sim_and_flightlink(tmp_path, monkeypatch):
    from common import autopilot, credentials

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    monkeypatch.delenv("OMNIRACE_SIGNING_KEY", raising=False)
    assert autopilot.stored_signing_env() == {}, "no stored key: the sim and flightlink stay unsigned"
    key = "ab" * 32
    assert credentials.create_private(autopilot.signing_key_file(), key + "\n")
    assert autopilot.stored_signing_env() == {"OMNIRACE_SIGNING_KEY": key}
    monkeypatch.setenv("OMNIRACE_SIGNING_KEY", "chosen")
    assert autopilot.stored_signing_env() == {}, "an explicit key in the environment wins"
