"""`omnirace autopilot`: check and set the autopilot's own safety net, talking MAVLink to it directly.

    omnirace autopilot show    --link tcp:127.0.0.1:5760
    omnirace autopilot setup   --link tcp:127.0.0.1:5760 [--max-altitude 30] [--max-radius 0]
    omnirace autopilot signing --link /dev/ttyACM0,115200 [--clear]

`setup` writes the GCS failsafe (land when flightlink's heartbeats stop for 3 s, counting heartbeats from our
system id) and, when the autopilot has a fence, a fence just outside flightlink's envelope; each value is read
back from the autopilot's PARAM_VALUE echo. Run it before flightlink: a SITL's TCP port takes one client at a time.

`signing` gives the autopilot a new random MAVLink 2 signing key (SETUP_SIGNING, disarmed only) and stores it where
flightlink finds it (~/.config/omnirace/mavlink-signing.key, readable by you only); from then on the autopilot
ignores unsigned and wrongly signed commands on its radio links. Run it over USB or another trusted link: the key
crosses that link in clear. `--clear` turns signing off again and removes the file.
Exit codes: 0 done, 1 no autopilot, a parameter or the key not confirmed, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import secrets
import sys
import time
from dataclasses import dataclass

from common import credentials
from common.autopilot import DEFAULT_MAX_ALTITUDE, DEFAULT_MAX_RADIUS, signing_key, signing_key_file
from common.config import ConfigError, add_arguments, from_namespace, option
from common.mavlink import signing_secret, signing_timestamp
from common.messages import LinkState
from services.flightlink import safety
from services.flightlink.main import FlightlinkConfig
from services.flightlink.mavlink_io import MavlinkAutopilot, mavlink

EXIT_OK, EXIT_FAILED = 0, 1
SIGNING_KEY_BYTES = 32  # MAVLink 2's secret key length
SIGNING_KEY_PATH = "~/.config/omnirace/mavlink-signing.key"  # for the help; $XDG_CONFIG_HOME moves it
UNSIGNED_WAIT_S = 2.0  # a heartbeat comes at least once a second
CONFIRM_PARAM = "FS_GCS_ENABLE"  # any parameter: a signed PARAM_VALUE answer proves the autopilot holds the key
_FLIGHTLINK = {f.name: f.default for f in dataclasses.fields(FlightlinkConfig)}


@dataclass(frozen=True)
class AutopilotToolConfig:
    link: str = option(_FLIGHTLINK["link"], "the autopilot's MAVLink connection, as flightlink's --link")
    source_system: int = option(_FLIGHTLINK["source_system"], "flightlink's MAVLink system id: setup makes the "
                                                              "autopilot's GCS failsafe count its heartbeats")
    signing_key: str = option(_FLIGHTLINK["signing_key"], "MAVLink 2 signing secret, as flightlink's; empty = the "
                                                          "stored key, unsigned if there is none")
    max_altitude: float = option(DEFAULT_MAX_ALTITUDE, "flightlink's ceiling above home, m: the fence goes one "
                                                       "FENCE_MARGIN above it")
    max_radius: float = option(DEFAULT_MAX_RADIUS, "flightlink's radius from home, m (0 = none): the fence circle "
                                                   "goes one FENCE_MARGIN beyond it")
    heartbeat_timeout: float = option(10.0, "seconds to wait for the autopilot's first heartbeat")

    def validate(self) -> None:
        if not self.link:
            raise ConfigError("--link must name the autopilot's connection, e.g. tcp:127.0.0.1:5760")
        if not 1 <= self.source_system <= 255:
            raise ConfigError(f"--source-system {self.source_system} must be between 1 and 255")
        if not (math.isfinite(self.max_altitude) and self.max_altitude > 0):
            raise ConfigError(f"--max-altitude {self.max_altitude} must be a positive number of metres")
        if not (math.isfinite(self.max_radius) and self.max_radius >= 0):
            raise ConfigError(f"--max-radius {self.max_radius} must be >= 0 (0 = no radius)")
        if not (math.isfinite(self.heartbeat_timeout) and self.heartbeat_timeout > 0):
            raise ConfigError(f"--heartbeat-timeout {self.heartbeat_timeout} must be positive")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    add_arguments(common, AutopilotToolConfig)
    p = argparse.ArgumentParser(prog="omnirace autopilot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True, metavar="ACTION")
    sub.add_parser("show", parents=[common], help="read and print the failsafe and fence parameters")
    sub.add_parser("setup", parents=[common], help="write the recommended GCS failsafe and fence, each confirmed")
    signing = sub.add_parser("signing", parents=[common],
                             help="give the autopilot a new MAVLink 2 signing key and store it for flightlink; run "
                                  "it over USB or another trusted link (the key crosses it in clear), disarmed",
                             description="Generate a random 32-byte MAVLink 2 signing key, store it (0600) in "
                                         f"{SIGNING_KEY_PATH}, where flightlink finds it, send it to the autopilot "
                                         "with SETUP_SIGNING and confirm it by a signed request that the autopilot "
                                         "answers. Run it over USB or another trusted link, with the vehicle "
                                         "disarmed: the key crosses that link in clear, and on USB (channel 0) "
                                         "ArduPilot keeps accepting unsigned packets, so signing protects the "
                                         "radio links. With --clear: turn signing off and remove the key file.")
    signing.add_argument("--clear", action="store_true",
                         help="turn the autopilot's signing off (a zero key) and remove the stored key")
    return p


def out(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _value(v: float | None) -> str:
    return "?" if v is None else f"{v:g}"


def connect(cfg: AutopilotToolConfig, accept_unsigned: bool = False) -> MavlinkAutopilot | None:
    try:
        key = signing_key(cfg.signing_key)
    except credentials.CredentialsError as e:
        out(f"autopilot: signing key: {e}")
        return None
    ap = MavlinkAutopilot(cfg.link, source_system=cfg.source_system, signing_key=key,
                          accept_unsigned=accept_unsigned)
    ap.start()
    deadline = time.monotonic() + cfg.heartbeat_timeout
    heard = False
    while not heard and time.monotonic() < deadline:
        ap.send_heartbeat()  # over UDP, an autopilot listening answers only whoever it has heard
        heard = ap.wait_until(lambda s: s.link is LinkState.CONNECTED, min(1.0, deadline - time.monotonic()))
    if not heard:
        ap.close()
        out(f"autopilot: no heartbeat from {cfg.link} within {cfg.heartbeat_timeout:g} s")
        return None
    return ap


def show(ap: MavlinkAutopilot, cfg: AutopilotToolConfig) -> int:
    params = ap.read_params(safety.SAFETY_PARAMS)
    out(f"{'parameter':<16} {'value':>10}")
    for name, value in params.items():
        out(f"{name:<16} {_value(value):>10}")
    out(f"GCS failsafe: {safety.describe_failsafe(params, cfg.source_system)}")
    out(f"fence: {safety.describe_fence(params)}")
    return EXIT_OK


def setup(ap: MavlinkAutopilot, cfg: AutopilotToolConfig) -> int:
    before = ap.read_params(safety.SAFETY_PARAMS)
    if before["FS_GCS_ENABLE"] is None:
        out(f"autopilot setup failed: FS_GCS_ENABLE could not be read from {cfg.link} (no PARAM_VALUE answer)")
        return EXIT_FAILED
    plan = safety.setup_plan(before, cfg.max_altitude, cfg.max_radius, cfg.source_system)
    out(f"{'parameter':<16} {'before':>10}    {'after':>10}")
    for name, value in plan.items():
        got = ap.write_param(name, value)
        if not safety.confirmed(value, got):
            heard = "no PARAM_VALUE echo" if got is None else f"the autopilot holds {got:g}"
            out(f"autopilot setup failed: {name}={value:g} not confirmed ({heard})")
            return EXIT_FAILED
        out(f"{name:<16} {_value(before.get(name)):>10} -> {_value(got):>10}  confirmed")
    after = ap.read_params(safety.SAFETY_PARAMS)
    out(f"GCS failsafe: {safety.describe_failsafe(after, cfg.source_system)}")
    out(f"fence: {safety.describe_fence(after)}")
    return EXIT_OK


def _confirmed(ap: MavlinkAutopilot, unsigned: bool) -> bool:
    """The autopilot answered a request sent under the connection's new signing: with a key set only a packet
    signed with it is heard; without, the autopilot must be heard sending unsigned again."""
    sent = time.monotonic()
    if ap.read_param(CONFIRM_PARAM) is None:
        return False
    return not unsigned or ap.heard_unsigned_since(sent, UNSIGNED_WAIT_S)


def signing(ap: MavlinkAutopilot, cfg: AutopilotToolConfig, clear: bool) -> int:
    if ap.snapshot().armed:
        out("autopilot signing failed: the vehicle is armed (ArduPilot won't set up signing when armed): disarm "
            "first")
        return EXIT_FAILED
    path = signing_key_file()
    previous = path.with_name(path.name + ".previous")
    if clear:
        secret, timestamp = bytes(SIGNING_KEY_BYTES), 0  # ArduPilot's "signing off"
    else:
        key_hex = secrets.token_hex(SIGNING_KEY_BYTES)
        secret, timestamp = signing_secret(key_hex), signing_timestamp()
        # stored before it is sent, and the one it replaces kept aside: whichever the autopilot ends up holding
        # (it says nothing either way) stays known
        if path.exists():
            credentials.replace_private(previous, credentials.read_private(path))
        credentials.replace_private(path, key_hex + "\n")
    ap.send_message(lambda mav: mav.setup_signing_send(ap.target(), mavlink.MAV_COMP_ID_AUTOPILOT1, secret,
                                                       timestamp))
    ap.use_signing("" if clear else key_hex)
    if not _confirmed(ap, unsigned=clear):
        s = ap.snapshot()
        why = ("the vehicle armed meanwhile" if s.armed else
               "the link is not trusted (on a radio link, with signing already on under another key, the autopilot "
               "ignores it: use USB)" if s.link is LinkState.CONNECTED else "the link was lost")
        kept = "" if clear else (f"; the new key is kept in {path} in case the autopilot took it"
                                 + (f", the one before in {previous}" if previous.exists() else ""))
        out(f"autopilot signing failed: no {'unsigned' if clear else 'signed'} answer from {cfg.link} after "
            f"SETUP_SIGNING ({why}){kept}")
        return EXIT_FAILED
    previous.unlink(missing_ok=True)  # confirmed: the autopilot holds the new key (or none)
    if clear:
        path.unlink(missing_ok=True)
        out(f"signing cleared on system {ap.target()} (confirmed by an unsigned answer); removed {path}")
    else:
        out(f"signing set up on system {ap.target()} (confirmed by a signed answer); key stored in {path}: "
            f"flightlink signs with it by default")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    ns = p.parse_args(argv)
    try:
        cfg = from_namespace(AutopilotToolConfig, ns)
    except ConfigError as e:
        p.exit(2, f"omnirace autopilot: bad config: {e}\n")
    # the signing tool hears an autopilot that is not (or no longer) signing too
    ap = connect(cfg, accept_unsigned=ns.what == "signing")
    if ap is None:
        return EXIT_FAILED
    try:
        if ns.what == "signing":
            return signing(ap, cfg, ns.clear)
        return setup(ap, cfg) if ns.what == "setup" else show(ap, cfg)
    finally:
        ap.close()
