"""The MAVLink vocabulary flightlink and the simulated copter both speak, without pymavlink: endpoint strings,
MAVLink 2 signing keys and timestamps, ArduPilot's magic numbers."""

from __future__ import annotations

import hashlib
import time

# ArduPilot's "force" value in param2 of MAV_CMD_COMPONENT_ARM_DISARM (skips checks / disarms in flight)
ARM_DISARM_FORCE = 21196
SIGNING_EPOCH = 1420070400  # MAVLink 2 signing timestamps count 10 us units from 2015-01-01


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
