"""ArduCopter's safety parameters as OmniRace reads, checks and recommends them.

Shared by flightlink (which reads them at connect, refuses to arm without a GCS failsafe and writes them in
`omnirace autopilot setup`) and by the simulated copter (which implements them as ArduCopter does) and its
launchers. Names and defaults are ArduCopter 4.7's (`../shared/data/ardupilot/params.csv`).
"""

from __future__ import annotations

import enum
import os
from pathlib import Path

from common import credentials

SIGNING_KEY_FILE = "mavlink-signing.key"


def signing_key_file() -> Path:
    """Where `omnirace autopilot signing` keeps the MAVLink 2 signing key it gave the autopilot (64 hex digits,
    readable by this user only), for flightlink and the launchers."""
    return credentials.config_dir() / SIGNING_KEY_FILE


def signing_key(explicit: str = "") -> str:
    """The signing key to use: an explicit one, else the stored one, else "" (unsigned). Raises
    credentials.CredentialsError for a stored key file that others can read."""
    if explicit:
        return explicit
    path = signing_key_file()
    if not path.exists():
        return ""
    return credentials.read_private(path).strip()


def stored_signing_env() -> dict[str, str]:
    """The environment that gives a simulated copter and its flightlink the stored signing key, so that a
    launcher's sim speaks signed with a flightlink that signs by default. Empty without a stored key, or when
    OMNIRACE_SIGNING_KEY already chooses one. Raises credentials.CredentialsError like `signing_key`."""
    if os.environ.get("OMNIRACE_SIGNING_KEY"):
        return {}
    key = signing_key()
    # the environment, not argv: other users can read a command line
    return {"OMNIRACE_SIGNING_KEY": key} if key else {}


class GcsFailsafe(enum.IntEnum):
    """FS_GCS_ENABLE: what ArduCopter does when no heartbeat came from MAV_GCS_SYSID for FS_GCS_TIMEOUT."""

    DISABLED = 0
    RTL = 1
    CONTINUE_MISSION = 2  # in AUTO, else RTL
    SMARTRTL_OR_RTL = 3
    SMARTRTL_OR_LAND = 4
    LAND = 5
    AUTO_DO_LAND_START_OR_RTL = 6
    BRAKE_OR_LAND = 7


class FenceType(enum.IntFlag):
    """FENCE_TYPE bits."""

    ALT_MAX = 1
    CIRCLE = 2
    POLYGON = 4
    ALT_MIN = 8


class FenceAction(enum.IntEnum):
    """FENCE_ACTION."""

    REPORT_ONLY = 0
    RTL_OR_LAND = 1
    ALWAYS_LAND = 2
    SMARTRTL_OR_RTL_OR_LAND = 3
    BRAKE_OR_LAND = 4
    SMARTRTL_OR_LAND = 5


# ArduCopter 4.7 SITL defaults of the parameters OmniRace reads or the simulated copter implements.
ARDUCOPTER_DEFAULTS: dict[str, float] = {
    "FS_GCS_ENABLE": float(GcsFailsafe.DISABLED),
    "FS_GCS_TIMEOUT": 5.0,  # s
    "FS_OPTIONS": 16.0,
    "MAV_GCS_SYSID": 255.0,
    "FENCE_ENABLE": 0.0,
    "FENCE_TYPE": float(FenceType.ALT_MAX | FenceType.CIRCLE | FenceType.POLYGON),
    "FENCE_ACTION": float(FenceAction.RTL_OR_LAND),
    "FENCE_ALT_MAX": 100.0,  # m
    "FENCE_RADIUS": 150.0,  # m
    "FENCE_MARGIN": 2.0,  # m
    "AVOID_ENABLE": 3.0,
    "GUID_TIMEOUT": 3.0,
    "RC_OVERRIDE_TIME": 3.0,
    "DISARM_DELAY": 10.0,
    "LAND_SPEED": 50.0,  # cm/s
    "RTL_ALT": 1500.0,  # cm
    "RTL_CONE_SLOPE": 3.0,
    "RTL_LOIT_TIME": 5000.0,  # ms
    "LAND_ALT_LOW": 1000.0,  # cm
    "WPNAV_SPEED_UP": 250.0,  # cm/s
    "WPNAV_SPEED_DN": 150.0,  # cm/s
    "PILOT_SPEED_UP": 250.0,  # cm/s
}

# What `omnirace autopilot setup` writes: land when the ground station (flightlink) is silent for 3 s.
RECOMMENDED_FAILSAFE: dict[str, float] = {
    "FS_GCS_ENABLE": float(GcsFailsafe.LAND),
    "FS_GCS_TIMEOUT": 3.0,
}


# flightlink's envelope (--max-altitude above home, --max-radius from home; 0 = no radius limit), which
# `omnirace autopilot setup` puts the autopilot's fence just outside of
DEFAULT_MAX_ALTITUDE = 30.0  # m
DEFAULT_MAX_RADIUS = 0.0  # m


def sim_args(params: dict[str, float] | None = None) -> list[str]:
    """`omnirace sim` arguments that start the simulated copter configured like `omnirace autopilot setup` leaves
    a real one (the recommended GCS failsafe), or with `params` instead."""
    chosen = RECOMMENDED_FAILSAFE if params is None else params
    return [arg for name, value in chosen.items() for arg in ("--param", f"{name}={value:g}")]


def recommended_fence(max_altitude: float, max_radius: float) -> dict[str, float]:
    """The autopilot's fence as a backstop just outside flightlink's own limits.

    ArduCopter's avoidance stops GUIDED set-points FENCE_MARGIN inside the fence, so the fence is put one margin
    beyond flightlink's ceiling and radius: the vehicle stops at OmniRace's limit, and a breach (avoidance off,
    or another source flying) makes the autopilot return or land. `max_radius` 0 means no circle.
    """
    margin = ARDUCOPTER_DEFAULTS["FENCE_MARGIN"]
    kind = FenceType.ALT_MAX | (FenceType.CIRCLE if max_radius > 0 else 0)
    fence = {
        "FENCE_ENABLE": 1.0,
        "FENCE_TYPE": float(kind),
        "FENCE_ACTION": float(FenceAction.RTL_OR_LAND),
        "FENCE_ALT_MAX": max_altitude + margin,
    }
    if max_radius > 0:
        fence["FENCE_RADIUS"] = max_radius + margin
    return fence
