"""`omnirace router`: the Zenoh router core in a Python process, for machines where zenohd is not installed.

zenohd (the `eclipse/zenoh` image) is the deployment's router and also serves the REST API; this one runs the
same routing core from the eclipse-zenoh package, with the same json5 configuration (plugins are ignored).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.bus import BusConfig, mesh_auth
from common.config import ConfigError, from_namespace, option
from common.service import setup_logging
from tools.options import parse

log = logging.getLogger("omnirace.router")
TOOL = "router"
DEFAULT_LISTEN = ("tcp/0.0.0.0:7447",)


@dataclass(frozen=True)
class RouterConfig:
    config: Path | None = option(None, "a router json5 configuration (e.g. deploy/zenoh/router.json5); without "
                                       "one, only holders of this user's mesh secret may connect "
                                       "(OMNIRACE_SECRET_FILE, OMNIRACE_USER)")
    listen: tuple[str, ...] = option((), "endpoint(s) to listen on (none = " + ",".join(DEFAULT_LISTEN) + ", or "
                                         "the configuration's)")

    def validate(self) -> None:
        if self.config is not None and not self.config.is_file():
            raise ConfigError(f"{self.config}: no such file")


def main(argv: list[str] | None = None) -> int:
    p, cfg = parse(RouterConfig, TOOL, argv, __doc__, raw_description=True)
    setup_logging()
    conf = zenoh.Config.from_file(str(cfg.config)) if cfg.config else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("plugins", "{}")  # REST and storage plugins live in zenohd only
    if cfg.listen or cfg.config is None:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen or DEFAULT_LISTEN)))
    if cfg.config is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
        # Without a configuration of its own the router admits only this user's processes (their mesh secret).
        try:
            bus_cfg = from_namespace(BusConfig)
            conf.insert_json5("transport/auth/usrpwd", json.dumps(mesh_auth(bus_cfg)))
        except ConfigError as e:
            p.exit(2, f"omnirace router: bad config: {e}\n")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        log.info("router %s listening on %s", session.zid(), json.loads(conf.get_json("listen/endpoints")))
        stop.wait()
    log.info("router stopped")
    return 0
