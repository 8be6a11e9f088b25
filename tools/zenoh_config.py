"""`omnirace zenoh-config`: a Zenoh configuration holding this user's mesh credentials, for the `zenoh` CLI or
another Zenoh tool."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from common import credentials
from common.bus import BusConfig, external_tool_config
from common.config import ConfigError, option
from tools.options import parse

TOOL = "zenoh-config"
TO_STDOUT = "-"
ZENOH_SUFFIXES = (".json5", ".json")  # the only names Zenoh reads a configuration from


@dataclass(frozen=True)
class ZenohConfigConfig:
    bus: BusConfig
    out: str | None = option(None, "where to write it, readable by this user only (none = zenoh-<vehicle>.json5 "
                                   "in the omnirace config directory); - prints it instead (it holds the secret)")

    def validate(self) -> None:
        if self.out not in (None, TO_STDOUT) and Path(self.out).suffix not in ZENOH_SUFFIXES:
            raise ConfigError(f"--out {self.out}: Zenoh reads only files named .json5 or .json")


def main(argv: list[str] | None = None) -> int:
    p, cfg = parse(ZenohConfigConfig, TOOL, argv, "Write a Zenoh configuration with this user's mesh credentials, "
                   "for the `zenoh` CLI or another Zenoh tool, and print its path: "
                   "zenoh --config \"$(omnirace zenoh-config)\" subscribe -k 'omnirace/**' --decoder msgpack")
    try:
        text = json.dumps(external_tool_config(cfg.bus), indent=2) + "\n"
    except ConfigError as e:
        p.exit(2, f"{p.prog}: {e}\n")
    if cfg.out == TO_STDOUT:
        sys.stdout.write(text)
        return 0
    out = Path(cfg.out).expanduser() if cfg.out is not None else credentials.config_dir() / f"zenoh-{cfg.bus.vehicle}.json5"
    try:
        credentials.replace_private(out, text)
    except OSError as e:
        p.exit(1, f"{p.prog}: cannot write {out}: {e.strerror}\n")
    print(out)
    return 0
