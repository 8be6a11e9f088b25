"""`omnirace status`: the live services (from liveliness) and their counters."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from typing import Any

from common.bus import TOOL_CONNECT_TIMEOUT_S, BusConfig, ConnectError, tool_session
from common.config import ConfigError, option
from common.keys import Keys
from common.messages import MessageError, ServiceStatus, decode, to_builtins
from tools.options import parse

TOOL = "status"


@dataclass(frozen=True)
class StatusConfig:
    bus: BusConfig
    json: bool = option(False, "one JSON object per service instead of a table")
    timeout: float = option(TOOL_CONNECT_TIMEOUT_S, "seconds to wait for a --connect router before giving up")

    def validate(self) -> None:
        if not self.timeout > 0:
            raise ConfigError(f"--timeout {self.timeout} must be positive")


def live_services(session: Any, keys: Keys, timeout: float = 1.0) -> list[str]:
    names = set()
    for reply in session.liveliness().get(keys.all_alive, timeout=timeout):
        if reply.ok is not None:
            kind, name = keys.parse(str(reply.ok.key_expr))
            if kind == "alive" and name:
                names.add(name)
    return sorted(names)


def query_status(session: Any, keys: Keys, name: str, timeout: float = 1.0) -> ServiceStatus | str:
    """The service's ServiceStatus, or a string saying why there is none."""
    for reply in session.get(keys.status(name), timeout=timeout):
        if reply.ok is None:
            continue
        try:
            return decode(reply.ok.payload.to_bytes(), ServiceStatus)
        except MessageError as e:
            return f"bad status: {e}"
    return "no answer"


def main(argv: list[str] | None = None) -> int:
    _p, cfg = parse(StatusConfig, TOOL, argv, "List the live services (from liveliness) with their status.")
    try:
        with tool_session(cfg.bus, connect_timeout=cfg.timeout) as session:
            names = live_services(session, cfg.bus.keys)
            rows = [(n, query_status(session, cfg.bus.keys, n)) for n in names]
    except ConnectError as e:
        sys.stderr.write(f"omnirace status: {e}\n")
        return 1
    except KeyboardInterrupt:
        return 130
    if cfg.json:
        for name, st in rows:
            out = to_builtins(st) if isinstance(st, ServiceStatus) else {"service": name, "error": st}
            print(json.dumps(out))
        return 0
    if not rows:
        print(f"no live services on {cfg.bus.keys.prefix}")
        return 0
    print(f"{'service':<11} {'state':<9} {'pid':>7} {'uptime':>8} {'recv':>8} {'pub':>8} {'rej':>6} {'err':>5}  details")
    for name, st in rows:
        if isinstance(st, str):
            print(f"{name:<11} {st}")
            continue
        details = " ".join(f"{k}={v}" for k, v in st.details.items())
        if st.last_error:
            details += f" last_error={st.last_error!r}"
        print(f"{name:<11} {st.state.value:<9} {st.pid:>7} {st.uptime:>7.1f}s {st.received:>8} {st.published:>8} "
              f"{st.rejected:>6} {st.errors:>5}  {details}")
    return 0
