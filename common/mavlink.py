"""The MAVLink vocabulary flightlink and the simulated copter both speak: command results, ArduCopter's flight
modes and their numbers, endpoint strings, MAVLink 2 signing keys and timestamps, ArduPilot's magic numbers.

Pure: pymavlink is imported only by `mavutil()`, which makes sure it speaks MAVLink 2.
"""

from __future__ import annotations

import enum
import hashlib
import os
import time
from types import ModuleType

# ArduPilot's "force" value in param2 of MAV_CMD_COMPONENT_ARM_DISARM (skips checks / disarms in flight)
ARM_DISARM_FORCE = 21196
SIGNING_EPOCH = 1420070400  # MAVLink 2 signing timestamps count 10 us units from 2015-01-01


class MavResult(enum.StrEnum):
    """A COMMAND_ACK's result, named like MAV_RESULT_* (the I/O layers map the names onto pymavlink's enum)."""

    ACCEPTED = "ACCEPTED"
    TEMPORARILY_REJECTED = "TEMPORARILY_REJECTED"
    DENIED = "DENIED"
    UNSUPPORTED = "UNSUPPORTED"
    FAILED = "FAILED"
    IN_PROGRESS = "IN_PROGRESS"


class CopterMode(enum.StrEnum):
    """ArduCopter's flight modes as its HEARTBEAT names them; `number` is the custom_mode on the wire."""

    STABILIZE = "STABILIZE"
    ACRO = "ACRO"
    ALT_HOLD = "ALT_HOLD"
    AUTO = "AUTO"
    GUIDED = "GUIDED"
    LOITER = "LOITER"
    RTL = "RTL"
    CIRCLE = "CIRCLE"
    LAND = "LAND"
    DRIFT = "DRIFT"
    SPORT = "SPORT"
    FLIP = "FLIP"
    AUTOTUNE = "AUTOTUNE"
    POSHOLD = "POSHOLD"
    BRAKE = "BRAKE"
    THROW = "THROW"
    AVOID_ADSB = "AVOID_ADSB"
    GUIDED_NOGPS = "GUIDED_NOGPS"
    SMART_RTL = "SMART_RTL"
    FLOWHOLD = "FLOWHOLD"
    FOLLOW = "FOLLOW"
    ZIGZAG = "ZIGZAG"
    SYSTEMID = "SYSTEMID"
    AUTOROTATE = "AUTOROTATE"
    AUTO_RTL = "AUTO_RTL"
    TURTLE = "TURTLE"

    @property
    def number(self) -> int:
        return _MODE_NUMBER[self]

    @classmethod
    def of_number(cls, number: int) -> CopterMode | None:
        return _NUMBER_MODE.get(number)


_MODE_NUMBER = {m: n for n, m in enumerate(CopterMode) if n <= 9}
_MODE_NUMBER.update({CopterMode.LAND: 9, CopterMode.DRIFT: 11, CopterMode.SPORT: 13, CopterMode.FLIP: 14,
                     CopterMode.AUTOTUNE: 15, CopterMode.POSHOLD: 16, CopterMode.BRAKE: 17, CopterMode.THROW: 18,
                     CopterMode.AVOID_ADSB: 19, CopterMode.GUIDED_NOGPS: 20, CopterMode.SMART_RTL: 21,
                     CopterMode.FLOWHOLD: 22, CopterMode.FOLLOW: 23, CopterMode.ZIGZAG: 24, CopterMode.SYSTEMID: 25,
                     CopterMode.AUTOROTATE: 26, CopterMode.AUTO_RTL: 27, CopterMode.TURTLE: 28})
_NUMBER_MODE = {n: m for m, n in _MODE_NUMBER.items()}

# Modes in which the pilot's sticks (RC input or RC override) fly the copter, and those that hold position.
PILOT_MODES = frozenset({CopterMode.STABILIZE, CopterMode.ALT_HOLD, CopterMode.LOITER, CopterMode.POSHOLD})
HOLDING_MODES = frozenset({CopterMode.LOITER, CopterMode.POSHOLD})


def mavutil() -> ModuleType:
    """pymavlink's mavutil, speaking MAVLink 2 (it reads MAVLINK20 once, when first imported; unset, it speaks
    MAVLink 1, which has no signing). Every module that uses pymavlink gets it from here."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil as module

    return module


def signing_secret(key: str) -> bytes:
    """The 32-byte MAVLink 2 signing secret: 64 hex digits as they are, else SHA-256 of a passphrase."""
    key = key.strip()
    try:
        raw = bytes.fromhex(key)
        if len(raw) == 32:
            return raw
    except ValueError:
        pass
    return hashlib.sha256(key.encode()).digest()


def signing_timestamp() -> int:
    return int((max(time.time(), SIGNING_EPOCH) - SIGNING_EPOCH) * 100_000)


def parse_endpoint(spec: str) -> tuple[str, str, int]:
    """('tcp'|'udpin'|'udpout', host, port) from tcp:HOST:PORT, udp:/udpin:HOST:PORT or udpout:HOST:PORT."""
    kind, sep, rest = spec.partition(":")
    host, sep2, port = rest.rpartition(":")
    if not sep or not sep2 or not port.isdigit() or not host:
        raise ValueError(f"{spec!r} must look like tcp:HOST:PORT, udpin:HOST:PORT or udpout:HOST:PORT")
    kind = {"udp": "udpin"}.get(kind, kind)
    if kind not in ("tcp", "udpin", "udpout"):
        raise ValueError(f"{spec!r}: unknown transport {kind!r} (tcp, udpin, udpout)")
    if not 0 < int(port) < 65536:
        raise ValueError(f"{spec!r}: port out of range")
    return kind, host, int(port)
