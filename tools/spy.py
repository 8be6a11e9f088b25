"""`omnirace spy`: the live messages of a key expression, one JSON object per sample."""

from __future__ import annotations

import json
import queue
import sys
import time
from dataclasses import dataclass
from typing import Any

from common.bus import TOOL_CONNECT_TIMEOUT_S, BusConfig, ConnectError, schema_of, tool_session
from common.config import ConfigError, option
from common.keys import payload_for_key
from common.messages import BY_SCHEMA, MessageError, decode, to_builtins
from tools.options import parse

TOOL = "spy"
QUEUE_SIZE = 1000  # a slow terminal must not grow memory; spy is for looking, not recording
# `omnirace record` names its time limit --duration: either word works for both
ALIASES = {"timeout": ("--duration",)}


@dataclass(frozen=True)
class SpyConfig:
    bus: BusConfig
    keyexpr: str = option("**", "key expression, relative to the vehicle unless it starts with omnirace/ "
                                "(** = everything of the vehicle)")
    count: int = option(0, "stop after N samples (exit 1 if the timeout comes first); 0 = no limit")
    timeout: float = option(0.0, "stop after S seconds, the wait for a --connect router included; 0 = run until "
                                 "Ctrl-C")

    def validate(self) -> None:
        if self.count < 0:
            raise ConfigError(f"--count {self.count} must not be negative")
        if self.timeout < 0:
            raise ConfigError(f"--timeout {self.timeout} must not be negative")


def describe_sample(key: str, payload: bytes, schema: str | None) -> dict[str, Any]:
    """One JSON-ready record of a sample: decoded when possible, a marker with its size when not."""
    msg_type = BY_SCHEMA.get(schema or "") or payload_for_key(key)
    if msg_type is None:
        return {"key": key, "type": None, "undecodable": True, "size": len(payload), "error": "unknown payload type"}
    try:
        msg = decode(payload, msg_type)
    except MessageError as e:
        return {"key": key, "type": msg_type.SCHEMA, "undecodable": True, "size": len(payload), "error": str(e)}
    return {"key": key, "type": msg_type.SCHEMA, "payload": to_builtins(msg)}


def main(argv: list[str] | None = None) -> int:
    _p, cfg = parse(SpyConfig, TOOL, argv, "Subscribe to KEYEXPR and print one JSON object per sample (key, type, "
                    "payload).", positional=("keyexpr",), aliases=ALIASES)
    key = cfg.bus.keys.resolve(cfg.keyexpr)
    samples: queue.Queue = queue.Queue(maxsize=QUEUE_SIZE)

    def on_sample(sample: Any) -> None:
        try:
            samples.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), schema_of(sample.encoding)))
        except queue.Full:
            pass

    n = 0
    deadline = time.monotonic() + cfg.timeout if cfg.timeout > 0 else None
    try:
        with tool_session(cfg.bus, wait=0.5, connect_timeout=cfg.timeout or TOOL_CONNECT_TIMEOUT_S) as session:
            session.declare_subscriber(key, on_sample)
            while not cfg.count or n < cfg.count:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    break
                try:
                    k, payload, schema = samples.get(timeout=remaining if remaining is not None else 0.5)
                except queue.Empty:
                    continue
                sys.stdout.write(json.dumps(describe_sample(k, payload, schema)) + "\n")
                sys.stdout.flush()
                n += 1
    except ConnectError as e:
        sys.stderr.write(f"omnirace spy: {e}\n")
        return 1
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:
        return 0
    return 1 if cfg.count and n < cfg.count else 0
