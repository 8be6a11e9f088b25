"""`omnirace router`: the Zenoh router core in a Python process, for machines where zenohd is not installed.

zenohd (the `eclipse/zenoh` image) is the deployment's router and also serves the REST API; this one runs the
same routing core from the eclipse-zenoh package, with the same json5 configuration (plugins are ignored).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path

import zenoh

from common.bus import BusConfig, mesh_auth
from common.config import ConfigError, from_namespace
from common.service import setup_logging

log = logging.getLogger("omnirace.router")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="omnirace router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, help="a router json5 configuration (e.g. deploy/zenoh/router.json5); "
                   "without one, only holders of this user's mesh secret may connect (OMNIRACE_SECRET_FILE, "
                   "OMNIRACE_USER)")
    p.add_argument("--listen", action="append", help="endpoint(s) to listen on (default tcp/0.0.0.0:7447)")
    ns = p.parse_args(argv)
    setup_logging()
    if ns.config is not None and not ns.config.is_file():
        p.exit(2, f"omnirace router: {ns.config}: no such file\n")
    conf = zenoh.Config.from_file(str(ns.config)) if ns.config else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("plugins", "{}")  # REST and storage plugins live in zenohd only
    if ns.listen or ns.config is None:
        conf.insert_json5("listen/endpoints", json.dumps(ns.listen or ["tcp/0.0.0.0:7447"]))
    if ns.config is None:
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
