"""`omnirace command`: an operator console on the bus. Sends one Command as a ground station would, waits for
flightlink's Outcome of it in Telemetry, prints it, and exits non-zero on refusal (1) or timeout (3).

Each invocation is an operator's explicit act: it consents to flightlink's current control epoch (read from
its Telemetry), so it works after an interruption that voids the arbiter's consent.

    omnirace command arm
    omnirace command takeoff --height 2
    omnirace command velocity 1 0 0 0 --for 3     # forward right down m/s, yaw rate rad/s, body frame
    omnirace command mode LOITER
    omnirace command land
"""

from __future__ import annotations

import argparse
import random
import sys
import threading
import time
from collections.abc import Callable

import msgspec

from common.bus import Bus, BusConfig, ConnectError, Publisher, tool_session
from common.config import ConfigError, add_arguments, from_namespace
from common.keys import Stream
from common.messages import (
    Action,
    Command,
    CommandSource,
    Outcome,
    Setpoint,
    Telemetry,
    new_header,
    new_session_id,
)

EXIT_OK, EXIT_REFUSED, EXIT_TIMEOUT = 0, 1, 3
RATE_HZ = 20.0  # like the arbiter: silence means the sender is gone
TELEMETRY_WAIT_S = 10.0


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--timeout", type=float, default=20.0,
                        help="seconds to wait for the outcome, the wait for a --connect router included (default 20)")
    add_arguments(common, BusConfig)
    p = argparse.ArgumentParser(prog="omnirace command", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True, metavar="ACTION")

    def action(name: str, help_text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help_text, description=help_text, parents=[common])

    action("arm", "arm (in GUIDED unless a pilot mode is set)")
    action("disarm", "disarm (refused in flight)")
    t = action("takeoff", "take off in GUIDED (arm first)")
    t.add_argument("--height", type=float, default=0.0, help="metres; 0 = flightlink's --takeoff-height")
    action("land", "switch to LAND; disarms after touchdown")
    action("hover", "stop and hold position")
    m = action("mode", "set an ArduCopter flight mode")
    m.add_argument("name", help="e.g. GUIDED, LOITER, LAND, RTL, POSHOLD, ALT_HOLD, STABILIZE")
    v = action("velocity", "fly a body-frame velocity for a while, then hover")
    for name, unit in (("forward", "m/s"), ("right", "m/s"), ("down", "m/s, + = descend"), ("yaw_rate", "rad/s")):
        v.add_argument(name, type=float, help=unit)
    v.add_argument("--for", dest="duration", type=float, default=1.0, help="seconds (default 1)")
    return p


def out(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


class Console:
    """Publishes Command as one source (the operator console by default) and follows Telemetry.

    One session per Console; every publication has a fresh header with a rising seq (flightlink drops a
    repeated or stale one). Its Commands carry the control epoch last consented to with `consent`.
    """

    def __init__(self, bus: Bus, source: CommandSource = CommandSource.CONSOLE):
        self.bus = bus
        self.source = source
        self._pubs = {source: bus.publisher(Stream.COMMAND, source)}
        self.telemetry: Telemetry | None = None
        self.got_telemetry = threading.Event()
        self.changed = threading.Condition()
        self.seq = 0
        self.session = new_session_id()
        self.epoch = 0  # none consented to yet: only hover, land, disarm and zero set-points work
        bus.subscribe(Stream.TELEMETRY, self._on_telemetry)

    @property
    def pub(self) -> Publisher:
        """The publisher of the current `source`: each source has its own command key, which its Commands must use."""
        if self.source not in self._pubs:
            self._pubs[self.source] = self.bus.publisher(Stream.COMMAND, self.source)
        return self._pubs[self.source]

    def _on_telemetry(self, t: Telemetry) -> None:
        with self.changed:
            self.telemetry = t
            self.changed.notify_all()
        self.got_telemetry.set()

    def command(self, action: Action, command_id: int, **fields: object) -> Command:
        self.seq += 1
        return Command(header=new_header(self.source.value, self.seq), source=self.source, session=self.session,
                       control_epoch=self.epoch, action=action, command_id=command_id, **fields)

    def fresh(self, cmd: Command) -> Command:
        """The same Command published again: a new header (seq, stamps), the same command_id."""
        self.seq += 1
        return msgspec.structs.replace(cmd, header=new_header(self.source.value, self.seq))

    def consent(self) -> int:
        """The operator's explicit act: adopt flightlink's current control epoch (from the latest Telemetry)."""
        with self.changed:
            if self.telemetry is not None:
                self.epoch = self.telemetry.control_epoch
            return self.epoch

    def until(self, what: str, pred: Callable[[Telemetry], bool], timeout: float) -> Telemetry:
        """Wait until the latest Telemetry satisfies `pred`; TimeoutError saying what did not happen."""
        deadline = time.monotonic() + timeout
        with self.changed:
            while self.telemetry is None or not pred(self.telemetry):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out waiting for {what} (last telemetry: {self.telemetry})")
                self.changed.wait(left)
            return self.telemetry

    def outcome_of(self, command_id: int) -> Outcome | None:
        t = self.telemetry
        if t is None:
            return None
        for o in reversed(t.outcomes):
            if o.command_id == command_id and o.source is self.source:
                return o
        return None

    def run_discrete(self, cmd: Command, deadline: float) -> Outcome | None:
        """Repeat the command at RATE_HZ (it runs once: same command_id) until its outcome is published."""
        next_t = time.monotonic()
        while time.monotonic() < deadline:
            self.pub.put(self.fresh(cmd))
            next_t += 1.0 / RATE_HZ
            with self.changed:
                while time.monotonic() < next_t:
                    o = self.outcome_of(cmd.command_id)
                    if o is not None:
                        return o
                    self.changed.wait(max(0.0, next_t - time.monotonic()))
        return None

    def stream_setpoint(self, sp: Setpoint, duration: float) -> None:
        end = time.monotonic() + duration
        next_t = time.monotonic()
        while time.monotonic() < end:
            self.pub.put(self.command(Action.NONE, 0, setpoint=sp, note="console velocity"))
            next_t += 1.0 / RATE_HZ
            time.sleep(max(0.0, next_t - time.monotonic()))  # a send rate, not a synchronisation


def new_command_id() -> int:
    # unique enough across console invocations: flightlink runs each (source, command_id) once
    return random.SystemRandom().randrange(1, 2**31)


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    ns = p.parse_args(argv)
    try:
        bus_cfg = from_namespace(BusConfig, ns)
    except ConfigError as e:
        p.exit(2, f"omnirace command: bad config: {e}\n")
    if not ns.timeout > 0:
        p.exit(2, "omnirace command: --timeout must be > 0\n")
    if ns.what == "takeoff" and ns.height < 0:
        p.exit(2, "omnirace command: --height must be >= 0\n")
    if ns.what == "velocity" and not ns.duration > 0:
        p.exit(2, "omnirace command: --for must be > 0\n")
    deadline = time.monotonic() + ns.timeout
    try:
        return _send(ns, bus_cfg, deadline)
    except ConnectError as e:
        out(f"timeout: {e}")
        return EXIT_TIMEOUT
    except KeyboardInterrupt:
        out("interrupted")
        return 130


def _send(ns: argparse.Namespace, bus_cfg: BusConfig, deadline: float) -> int:
    with tool_session(bus_cfg, connect_timeout=ns.timeout) as session:
        console = Console(Bus(session, bus_cfg))
        wait = max(0.0, min(deadline - time.monotonic(), TELEMETRY_WAIT_S))
        if not console.got_telemetry.wait(wait):
            out(f"timeout: no telemetry from flightlink within {wait:g} s on "
                f"{bus_cfg.keys.stream(Stream.TELEMETRY)} (is flightlink running on this vehicle id and mesh?)")
            return EXIT_TIMEOUT
        console.consent()
        if ns.what == "velocity":
            sp = Setpoint(forward=ns.forward, right=ns.right, down=ns.down, yaw_rate=ns.yaw_rate)
            console.stream_setpoint(sp, ns.duration)
            cmd = console.command(Action.HOVER, new_command_id(), note="after console velocity")
            deadline = max(deadline, time.monotonic() + 5.0)
        else:
            action = {"arm": Action.ARM, "disarm": Action.DISARM, "takeoff": Action.TAKEOFF, "land": Action.LAND,
                      "hover": Action.HOVER, "mode": Action.SET_MODE}[ns.what]
            cmd = console.command(action, new_command_id(), height=getattr(ns, "height", 0.0),
                                  mode=getattr(ns, "name", "").upper())
        outcome = console.run_discrete(cmd, deadline)
        t = console.telemetry
        state = ""
        if t is not None:
            n, e, d = t.position_ned
            state = (f" [link {t.link.value}, {t.mode or '?'}, {'armed' if t.armed else 'disarmed'}, "
                     f"{'flying' if t.airborne else 'on the ground'}, NED {n:.2f} {e:.2f} {d:.2f} m]")
        if outcome is None:
            out(f"timeout: no outcome for {cmd.action.value} within {ns.timeout:.0f} s{state}")
            return EXIT_TIMEOUT
        label = ns.what if ns.what != "velocity" else "velocity, then hover"
        out(f"{label}: {'ok' if outcome.ok else 'REFUSED'}: {outcome.message}{state}")
        return EXIT_OK if outcome.ok else EXIT_REFUSED
