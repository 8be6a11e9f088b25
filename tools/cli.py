"""`omnirace`: one command for the services, the launcher and the inspection tools.

`omnirace <service> ...` runs one service (the same as `python -m services.<service>`); `omnirace run` starts
them all as separate processes on the embedded default; `spy`, `status`, `schemas` and `bench` inspect. Each word
names a module's function taking argv and returning the exit code; the module is imported only when its word is
used, so that a small installation (no OpenCV, no torch) runs every tool it has.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys

from tools.options import EXTRAS, needs
from tools.run import START_ORDER

# `omnirace WORD ...` -> module:function(argv) -> exit code. Services first, then tools that live with them.
COMMANDS: dict[str, tuple[str, str]] = {
    "capture": ("services.capture.main:main", "run the capture service (camera, video, images -> frame)"),
    "handpose": ("services.handpose.main:main", "run the handpose service (frame -> hand landmarks and palm pose)"),
    "gesture": ("services.gesture.main:main", "run the gesture service, or its tools: synth, train, eval, record, classify"),
    "arbiter": ("services.arbiter.main:main", "run the arbiter (gestures + hand pose -> commands, safety rules)"),
    "flightlink": ("services.flightlink.main:main", "run the MAVLink bridge to ArduPilot (command -> MAVLink -> telemetry)"),
    "sim": ("services.sim.main:main", "run the simulated ArduCopter (MAVLink on tcp:127.0.0.1:5760)"),
    "dashboard": ("services.dashboard.main:main", "run the operator's live web page (http://127.0.0.1:8090)"),
    "foxglove": ("services.foxglove.main:main", "relay the live bus to the Foxglove app (ws://127.0.0.1:8765); foxglove layout"),
    "export": ("tools.export:main", "a recording in Foxglove's message types (export RUN.mcap --foxglove OUT.mcap)"),
    "command": ("services.flightlink.console:main", "send an operator command (arm, takeoff, land, ...) and wait for its outcome"),
    "autopilot": ("services.flightlink.autopilot:main", "the autopilot's own failsafe, fence and signing key: show, setup, signing"),
    "models": ("services.handpose.models:main", "fetch or locate the MediaPipe hand model (models fetch)"),
    "hand": ("services.handpose.tools:main", "detect hands in photos (hand detect IMAGE...)"),
    "pilot": ("services.pilot.main:main", "run the virtual pilot: a simulated operator's hand flying the race"),
    "demo": ("services.pilot.demo:main", "fly the demo race on the embedded pipeline and write report/"),
    "race": ("services.pilot.race:main", "race metrics and trajectory plots from a trajectory (race eval)"),
    "router": ("tools.router:main", "a Zenoh router for machines without zenohd (tests, small set-ups)"),
    "record": ("tools.record:cmd_record", "record every message of a key expression into an MCAP file"),
    "replay": ("tools.record:cmd_replay", "publish a recording again at the recorded rate"),
    "rc": ("services.rc.main:main", "run the remote-controller baseline: a gamepad or RC transmitter -> commands (LOITER)"),
    "study": ("tools.study.cli:main", "the user study: new, fly, import, form, report, simulate"),
}
# `omnirace SERVICE TOOL ...`: a service's word followed by a word (not a flag) runs one of its tools instead
SERVICE_TOOLS: dict[str, str] = {"gesture": "tools.gesture:main", "foxglove": "tools.export:layout_main"}
# the launcher and the inspection tools, with their line in the usage
OWN: dict[str, tuple[str, str]] = {
    "run": ("tools.run:main", "start all services as separate processes (embedded default, no router needed)"),
    "spy": ("tools.spy:main", "print live messages as JSON lines (omnirace spy hand --count 5)"),
    "status": ("tools.status:main", "live services and their counters"),
    "schemas": ("tools.schemas:main", "generate schemas/ from the message structs (--write, --check)"),
    "zenoh-config": ("tools.zenoh_config:main", "write a config with the mesh's credentials for the zenoh CLI; prints its path"),
}
BENCHES: dict[str, tuple[str, str]] = {
    "bus": ("tools.bench.bus:main", "one-way latency and rate between two processes, with a plain socket baseline"),
    "flightlink": ("tools.bench.flightlink:main", "command published -> MAVLink written; setpoint rate and jitter"),
    "handpose": ("tools.bench.handpose:main", "per-frame latency on the real videos, and our own overhead"),
    "arbiter": ("tools.bench.arbiter:main", "gesture/hand in -> command out through the bus"),
    "pilot": ("tools.bench.pilot:main", "the virtual pilot's cost per frame"),
    "gesture": ("tools.bench.gesture:main", "numpy classifier inference per hand"),
    "e2e": ("tools.bench.e2e:main", "video frames -> all five services -> MAVLink: per stage and glass-to-MAVLink"),
    "foxglove": ("tools.bench.foxglove:main", "the e2e pipeline without, then with the Foxglove relay and a client"),
    "soak": ("tools.bench.soak:main", "the pipeline at 30 fps for minutes: memory growth and queues per service"),
}
# the usage's second section, after the own words: tools and rigs that live with a service
LISTED_AFTER_OWN = ("demo", "pilot", "race", "command", "autopilot", "record", "replay", "export", "foxglove",
                    "router", "models", "hand", "rc", "study")


def _call(target: str, argv: list[str], word: str = "") -> int:
    module, func = target.split(":")
    if importlib.util.find_spec(module) is None:
        sys.stderr.write(f"omnirace: {module} is not part of this installation\n")
        return 2
    try:
        return int(getattr(importlib.import_module(module), func)(argv) or 0)
    except ModuleNotFoundError as e:
        # a command of an extra this installation lacks (OpenCV, matplotlib, ...): say which, not a traceback
        if not e.name or e.name.split(".")[0] not in EXTRAS:
            raise
        sys.stderr.write(f"omnirace {word or module}: {needs(e.name)}\n")
        return 2


def version() -> str:
    try:
        return importlib.metadata.version("omnirace")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed: pip install -e . in the repository)"


def _usage() -> str:
    lines = ["usage: omnirace COMMAND [ARGS...]   (omnirace COMMAND --help for each; omnirace --version)", "",
             "services:"]
    for word in START_ORDER:
        lines.append(f"  {word:<11} {COMMANDS[word][1]}")
    lines += ["", "pipeline and inspection:"]
    for word, (_target, text) in OWN.items():
        lines.append(f"  {word:<11} {text}")
    lines.append(f"  {'bench':<11} benchmarks that print figures: " + ", ".join(BENCHES))
    for word in LISTED_AFTER_OWN:
        lines.append(f"  {word:<11} {COMMANDS[word][1]}")
    return "\n".join(lines) + "\n"


def cmd_bench(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES:
        sys.stdout.write("usage: omnirace bench NAME [ARGS...]\n\n" + "".join(f"  {n:<11} {d}\n" for n, (_, d) in BENCHES.items()))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return _call(BENCHES[argv[0]][0], argv[1:], f"bench {argv[0]}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        sys.stdout.write(_usage())
        return 0 if argv else 2
    word, rest = argv[0], argv[1:]
    if word in ("-V", "--version"):
        sys.stdout.write(f"omnirace {version()}\n")
        return 0
    if word == "bench":
        return cmd_bench(rest)
    if word in OWN:
        return _call(OWN[word][0], rest, word)
    if word in SERVICE_TOOLS and rest and not rest[0].startswith("-"):
        return _call(SERVICE_TOOLS[word], rest, f"{word} {rest[0]}")
    if word in COMMANDS:
        return _call(COMMANDS[word][0], rest, word)
    sys.stderr.write(f"omnirace: unknown command {word!r}\n\n" + _usage())
    return 2


if __name__ == "__main__":
    sys.exit(main())
