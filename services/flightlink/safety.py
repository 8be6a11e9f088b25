"""The autopilot as the last line of defence: which of its parameters flightlink relies on, and what their values mean.

flightlink can die (kill -9, a crash, a pulled cable); only the autopilot is left then. ArduCopter lands on its
own when the ground station's heartbeats stop, but only if FS_GCS_ENABLE is set and only for heartbeats from
MAV_GCS_SYSID. So flightlink reads these parameters at each connect and does not arm a vehicle that would fly on
after flightlink is gone. Pure: parameter values in, decisions and one-line reasons out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from common.autopilot import RECOMMENDED_FAILSAFE, FenceAction, FenceType, GcsFailsafe, recommended_fence

# what flightlink reads at every connect, reports in its status and logs once per connect
SAFETY_PARAMS = ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "MAV_GCS_SYSID", "FENCE_ENABLE", "FENCE_TYPE", "FENCE_ALT_MAX",
                 "FENCE_RADIUS", "FENCE_ACTION")
# parameters travel as float32: a written 3 comes back as 3.0, a written 32.1 as 32.099998
PARAM_REL_TOLERANCE = 1e-5
PARAM_ABS_TOLERANCE = 1e-4

Params = Mapping[str, float | None]  # None: not read (no answer, or the autopilot has no such parameter)


def _values(kind: type[GcsFailsafe] | type[FenceAction]) -> set[int]:
    return {member.value for member in kind}


def setup_command(link: str) -> str:
    return f"omnirace autopilot setup --link {link}"


def gcs_failsafe_problem(params: Params, source_system: int) -> str:
    """Why the autopilot would not land by itself when our heartbeats stop; "" when it would."""
    enable = params.get("FS_GCS_ENABLE")
    if enable is None:
        return "FS_GCS_ENABLE could not be read (GCS failsafe unknown)"
    if round(enable) == GcsFailsafe.DISABLED:
        return f"FS_GCS_ENABLE is {enable:g} (no GCS failsafe)"
    if round(enable) not in _values(GcsFailsafe):
        return f"FS_GCS_ENABLE is {enable:g}, not a failsafe action ArduCopter knows"
    sysid = params.get("MAV_GCS_SYSID")
    if sysid is None:
        return "MAV_GCS_SYSID could not be read (whose heartbeats the GCS failsafe counts is unknown)"
    if round(sysid) != source_system:
        return (f"MAV_GCS_SYSID is {sysid:g}, not our --source-system {source_system} (the GCS failsafe ignores "
                "our heartbeats)")
    return ""


def arm_refusal(params: Params, source_system: int, link: str, allow_no_failsafe: bool = False) -> str:
    """The one line an ARM is refused with ("" = may arm): the parameter, and the command that sets it."""
    problem = gcs_failsafe_problem(params, source_system)
    if not problem or allow_no_failsafe:
        return ""
    return f"arm refused: {problem}: run `{setup_command(link)}`"


def describe_failsafe(params: Params, source_system: int) -> str:
    """What the autopilot does without us, in a few words, for the status and the connect log."""
    problem = gcs_failsafe_problem(params, source_system)
    if problem:
        return f"none: {problem}"
    action = GcsFailsafe(round(params["FS_GCS_ENABLE"] or 0)).name
    timeout = params.get("FS_GCS_TIMEOUT")
    after = f" after {timeout:g} s" if timeout is not None else ""
    return f"{action}{after} without our heartbeat"


def describe_fence(params: Params) -> str:
    enable = params.get("FENCE_ENABLE")
    if enable is None:
        return "unknown"
    if round(enable) == 0:
        return "off"
    kind = FenceType(round(params.get("FENCE_TYPE") or 0))
    parts = []
    if FenceType.ALT_MAX in kind and params.get("FENCE_ALT_MAX") is not None:
        parts.append(f"ceiling {params['FENCE_ALT_MAX']:g} m")
    if FenceType.CIRCLE in kind and params.get("FENCE_RADIUS") is not None:
        parts.append(f"radius {params['FENCE_RADIUS']:g} m")
    if FenceType.POLYGON in kind:
        parts.append("polygon")
    action = params.get("FENCE_ACTION")
    if action is not None:
        parts.append(FenceAction(round(action)).name if round(action) in _values(FenceAction) else f"action {action:g}")
    return ", ".join(parts) or "on"


def setup_plan(current: Params, max_altitude: float, max_radius: float, source_system: int) -> dict[str, float]:
    """What `omnirace autopilot setup` writes: the recommended GCS failsafe, counting our heartbeats, and the
    fence just outside flightlink's envelope when the autopilot has a fence (a build without one lacks
    FENCE_ENABLE)."""
    # whose heartbeats count before the failsafe is on, and the fence's shape before it is enabled
    plan = {"MAV_GCS_SYSID": float(source_system), **RECOMMENDED_FAILSAFE}
    if current.get("FENCE_ENABLE") is not None:
        fence = recommended_fence(max_altitude, max_radius)
        enable = fence.pop("FENCE_ENABLE")
        plan.update(fence)
        plan["FENCE_ENABLE"] = enable
    return plan


def confirmed(wanted: float, got: float | None) -> bool:
    return got is not None and math.isclose(got, wanted, rel_tol=PARAM_REL_TOLERANCE, abs_tol=PARAM_ABS_TOLERANCE)
