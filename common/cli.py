"""`omnirace`: one command for the services, the launcher and the inspection tools.

`omnirace <service> ...` runs one service (the same as `python -m services.<service>`); `omnirace run` starts
them all as separate processes on the embedded default; `spy`, `status`, `schemas` and `bench` inspect.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from common import credentials
from common.autopilot import sim_args, stored_signing_env
from common.bus import BusConfig, external_tool_config, schema_of, tool_session
from common.config import ConfigError, add_arguments, from_namespace
from common.keys import Keys, key_table, payload_for_key
from common.messages import (
    BY_SCHEMA,
    MESSAGE_TYPES,
    MessageError,
    ServiceStatus,
    decode,
    json_schema,
    to_builtins,
)

# `omnirace WORD ...` -> module:function(argv) -> exit code. Services first, then tools that live with them.
SERVICES = ("sim", "flightlink", "arbiter", "gesture", "handpose", "capture")  # start order of `run`
COMMANDS: dict[str, tuple[str, str]] = {
    "capture": ("services.capture.main:main", "run the capture service (camera, video, images -> frame)"),
    "handpose": ("services.handpose.main:main", "run the handpose service (frame -> hand landmarks and palm pose)"),
    "gesture": ("services.gesture.main:main", "run the gesture service, or its tools: synth, train, eval, record, classify"),
    "arbiter": ("services.arbiter.main:main", "run the arbiter (gestures + hand pose -> commands, safety rules)"),
    "flightlink": ("services.flightlink.main:main", "run the MAVLink bridge to ArduPilot (command -> MAVLink -> telemetry)"),
    "sim": ("services.sim.main:main", "run the simulated ArduCopter (MAVLink on tcp:127.0.0.1:5760)"),
    "command": ("services.flightlink.console:main", "send an operator command (arm, takeoff, land, ...) and wait for its outcome"),
    "autopilot": ("services.flightlink.autopilot:main", "the autopilot's own failsafe, fence and signing key: show, setup, signing"),
    "models": ("services.handpose.models:main", "fetch or locate the MediaPipe hand model (models fetch)"),
    "hand": ("services.handpose.tools:main", "detect hands in photos (hand detect IMAGE...)"),
    "pilot": ("services.pilot.main:main", "run the virtual pilot: a simulated operator's hand flying the race"),
    "demo": ("services.pilot.demo:main", "fly the demo race on the embedded pipeline and write report/"),
    "race": ("services.pilot.race:main", "race metrics and trajectory plots from a trajectory (race eval)"),
    "router": ("common.router:main", "a Zenoh router for machines without zenohd (tests, small set-ups)"),
    "record": ("common.record:cmd_record", "record every message of a key expression into an MCAP file"),
    "replay": ("common.record:cmd_replay", "publish a recording again at the recorded rate"),
}
BENCHES: dict[str, tuple[str, str]] = {
    "bus": ("common.bench:main", "one-way latency and rate between two processes, with a plain socket baseline"),
    "flightlink": ("services.flightlink.bench:main", "command published -> MAVLink written; setpoint rate and jitter"),
    "handpose": ("services.handpose.bench:main", "per-frame latency on the real videos, and our own overhead"),
    "arbiter": ("services.arbiter.bench:main", "gesture/hand in -> command out through the bus"),
    "pilot": ("services.pilot.bench:main", "the virtual pilot's cost per frame"),
    "gesture": ("services.gesture.bench:main", "numpy classifier inference per hand"),
    "e2e": ("services.bench.e2e:main", "video frames -> all five services -> MAVLink: per stage and glass-to-MAVLink"),
    "soak": ("services.bench.soak:main", "the pipeline at 30 fps for minutes: memory growth and queues per service"),
}


def _call(target: str, argv: list[str]) -> int:
    module, func = target.split(":")
    if importlib.util.find_spec(module) is None:
        sys.stderr.write(f"omnirace: {module} is not part of this installation\n")
        return 2
    return int(getattr(importlib.import_module(module), func)(argv) or 0)


def _bus_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(p, BusConfig)
    return p


def _bus_config(p: argparse.ArgumentParser, ns: argparse.Namespace) -> BusConfig:
    try:
        return from_namespace(BusConfig, ns)
    except ConfigError as e:
        p.exit(2, f"{p.prog}: bad config: {e}\n")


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


# ---------------------------------------------------------------------------------------------------------
# spy / status / schemas


def cmd_spy(argv: list[str]) -> int:
    p = _bus_parser("omnirace spy", "Subscribe to KEYEXPR and print one JSON object per sample (key, type, payload).")
    p.add_argument("keyexpr", nargs="?", default="**", help="key expression, relative to the vehicle unless it "
                   "starts with omnirace/ (default: ** = everything of the vehicle)")
    p.add_argument("--count", type=int, default=0, help="stop after N samples (exit 1 if the timeout comes first)")
    p.add_argument("--timeout", type=float, default=0.0, help="stop after S seconds (default: run until Ctrl-C)")
    ns = p.parse_args(argv)
    cfg = _bus_config(p, ns)
    key = cfg.keys.resolve(ns.keyexpr)
    samples: queue.Queue = queue.Queue(maxsize=1000)

    def on_sample(sample: Any) -> None:
        try:
            samples.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), schema_of(sample.encoding)))
        except queue.Full:
            pass  # a slow terminal must not grow memory; spy is for looking, not recording

    n = 0
    deadline = time.monotonic() + ns.timeout if ns.timeout > 0 else None
    try:
        with tool_session(cfg, wait=0.5) as session:
            session.declare_subscriber(key, on_sample)
            while not ns.count or n < ns.count:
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
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:
        return 0
    return 1 if ns.count and n < ns.count else 0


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


def cmd_status(argv: list[str]) -> int:
    p = _bus_parser("omnirace status", "List the live services (from liveliness) with their status.")
    p.add_argument("--json", action="store_true", help="one JSON object per service instead of a table")
    ns = p.parse_args(argv)
    cfg = _bus_config(p, ns)
    with tool_session(cfg) as session:
        names = live_services(session, cfg.keys)
        rows = [(n, query_status(session, cfg.keys, n)) for n in names]
    if ns.json:
        for name, st in rows:
            out = to_builtins(st) if isinstance(st, ServiceStatus) else {"service": name, "error": st}
            print(json.dumps(out))
        return 0
    if not rows:
        print(f"no live services on {cfg.keys.prefix}")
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


def render_schemas() -> dict[str, str]:
    """File name -> content of everything in schemas/, generated from the structs."""
    files = {f"{t.SCHEMA}.schema.json": json.dumps(json_schema(t), indent=2, sort_keys=True) + "\n" for t in MESSAGE_TYPES}
    lines = [
        "# Message schemas",
        "",
        "Generated by `omnirace schemas --write` from `common/messages.py`; do not edit by hand.",
        "Payloads are msgpack maps; every publication carries the Zenoh encoding `application/msgpack;<Schema>`.",
        "",
        "| key | payload | behaviour |",
        "|---|---|---|",
    ]
    for key, payload, behaviour in key_table():
        schema = payload.split(" ")[-1]
        link = f"[{payload}]({schema}.schema.json)" if schema in BY_SCHEMA else payload
        lines.append(f"| `{key}` | {link} | {behaviour} |")
    files["README.md"] = "\n".join(lines) + "\n"
    return files


def cmd_schemas(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="omnirace schemas", description="Generate the JSON Schemas of the messages.")
    p.add_argument("--write", action="store_true", help="write the files (default: list what would be written)")
    p.add_argument("--check", action="store_true", help="exit 1 if the files in --out differ from the structs")
    p.add_argument("--out", type=Path, default=Path("schemas"), help="directory (default: ./schemas)")
    ns = p.parse_args(argv)
    files = render_schemas()
    if ns.check:
        stale = [n for n, c in files.items() if not (ns.out / n).is_file() or (ns.out / n).read_text() != c]
        extra = sorted({f.name for f in ns.out.glob("*")} - set(files)) if ns.out.is_dir() else []
        for n in stale:
            print(f"out of date: {ns.out / n}")
        for n in extra:
            print(f"not generated by the structs: {ns.out / n}")
        return 1 if stale or extra else 0
    if ns.write:
        ns.out.mkdir(parents=True, exist_ok=True)
        for name, content in files.items():
            (ns.out / name).write_text(content)
        print(f"wrote {len(files)} files to {ns.out}")
    else:
        for name in files:
            print(name)
    return 0


def cmd_zenoh_config(argv: list[str]) -> int:
    p = _bus_parser("omnirace zenoh-config", "Write a Zenoh configuration with this user's mesh credentials, for "
                    "the `zenoh` CLI or another Zenoh tool, and print its path: "
                    "zenoh --config \"$(omnirace zenoh-config)\" subscribe -k 'omnirace/**' --decoder msgpack")
    p.add_argument("--out", type=Path, default=None, help="where to write it, readable by this user only (default: "
                   "zenoh-<vehicle>.json5 in the omnirace config directory); - prints it instead (it holds the secret)")
    ns = p.parse_args(argv)
    cfg = _bus_config(p, ns)
    try:
        text = json.dumps(external_tool_config(cfg), indent=2) + "\n"
    except ConfigError as e:
        p.exit(2, f"{p.prog}: {e}\n")
    if ns.out is not None and str(ns.out) == "-":
        sys.stdout.write(text)
        return 0
    out = ns.out if ns.out is not None else credentials.config_dir() / f"zenoh-{cfg.vehicle}.json5"
    if out.suffix not in (".json5", ".json"):
        p.exit(2, f"{p.prog}: --out {out}: Zenoh reads only files named .json5 or .json\n")
    try:
        credentials.replace_private(out, text)
    except OSError as e:
        p.exit(1, f"{p.prog}: cannot write {out}: {e.strerror}\n")
    print(out)
    return 0


# ---------------------------------------------------------------------------------------------------------
# run: the launcher


class Launcher:
    """Children as separate processes, their output prefixed by service; stops them all cleanly."""

    def __init__(self, width: int):
        self.width = width
        self.procs: dict[str, subprocess.Popen] = {}
        self._out_lock = threading.Lock()
        self._readers: list[threading.Thread] = []
        self.exited = threading.Event()

    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            sys.stdout.write(f"{name:<{self.width}} | {line}\n")
            sys.stdout.flush()

    def start(self, name: str, args: list[str], env: dict[str, str]) -> None:
        proc = subprocess.Popen([sys.executable, "-m", f"services.{name}", *args], env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
        self.procs[name] = proc

        def pump() -> None:
            assert proc.stdout is not None
            for line in proc.stdout:
                self.say(name, line.rstrip("\n"))
            code = proc.wait()
            self.say("run", f"{name} exited with code {code}")
            self.exited.set()

        t = threading.Thread(target=pump, daemon=True)
        t.start()
        self._readers.append(t)

    def alive(self) -> list[str]:
        return [n for n, p in self.procs.items() if p.poll() is None]

    def stop(self, timeout: float = 3.0) -> None:
        # reverse start order: perception first, the link to the autopilot last
        for name in reversed(list(self.procs)):
            if self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for name, proc in self.procs.items():
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say("run", f"{name} did not stop in {timeout:.0f}s: killed")
                proc.kill()
                proc.wait()
        for t in self._readers:
            t.join(1.0)


def cmd_run(argv: list[str]) -> int:
    p = _bus_parser("omnirace run", "Start the services as separate processes on the embedded default (peer mode on "
                    "loopback, no router), or as clients of a router with --connect. Ctrl-C stops them all.")
    p.add_argument("--only", nargs="+", metavar="NAME", choices=SERVICES, help=f"start only these of {', '.join(SERVICES)}")
    p.add_argument("--link", metavar="CONNECTION", help="fly a real autopilot (e.g. tcp:127.0.0.1:5760 for a SITL, "
                   "/dev/ttyACM0,921600): flightlink connects there and the simulated ArduCopter is not started")
    p.add_argument("--source", metavar="SOURCE", help="capture source (realsense, webcam:N, video:FILE, images:DIR, synthetic)")
    ns = p.parse_args(argv)
    cfg = _bus_config(p, ns)
    wanted = list(ns.only or SERVICES)
    if ns.link and "sim" in wanted and not ns.only:
        wanted.remove("sim")
    env = dict(os.environ)
    env.update({"OMNIRACE_VEHICLE": cfg.vehicle, "OMNIRACE_PORT_BASE": str(cfg.port_base), "PYTHONUNBUFFERED": "1"})
    if cfg.connect:
        env["OMNIRACE_CONNECT"] = ",".join(cfg.connect)
    if cfg.zenoh_config:
        env["OMNIRACE_ZENOH_CONFIG"] = str(cfg.zenoh_config)
    env["OMNIRACE_USER"] = cfg.user
    if cfg.secret_file is not None:
        env["OMNIRACE_SECRET_FILE"] = str(cfg.secret_file)
    extra: dict[str, list[str]] = {name: [] for name in SERVICES}
    if ns.link:
        extra["flightlink"] += ["--link", ns.link]
    extra["sim"] += sim_args()  # the simulated copter as `omnirace autopilot setup` leaves a real one
    if "sim" in wanted and not ns.link:
        try:
            env.update(stored_signing_env())  # ... holding the key `omnirace autopilot signing` stored
        except credentials.CredentialsError as e:
            p.exit(1, f"omnirace run: signing key: {e}\n")
    if ns.source:
        extra["capture"] += ["--source", ns.source]
    launcher = Launcher(width=max(map(len, SERVICES)))
    stop = threading.Event()

    def on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    where = f"router {', '.join(cfg.connect)}" if cfg.connect else f"embedded peer mesh on 127.0.0.1:{cfg.port_base}+"
    launcher.say("run", f"vehicle {cfg.vehicle}, {where}; Ctrl-C stops everything")
    for name in wanted:
        if importlib.util.find_spec(f"services.{name}") is None:
            launcher.say("run", f"{name}: not part of this installation, skipped")
            continue
        launcher.start(name, extra[name], env)
    if not launcher.procs:
        launcher.say("run", "nothing to start")
        return 1
    while not stop.is_set():
        launcher.exited.wait(0.5)
        launcher.exited.clear()
        if not launcher.alive():
            launcher.say("run", "every service has exited")
            break
    launcher.say("run", "stopping")
    launcher.stop()
    return 0


# ---------------------------------------------------------------------------------------------------------


def _usage() -> str:
    lines = ["usage: omnirace COMMAND [ARGS...]   (omnirace COMMAND --help for each)", "", "services:"]
    for word in SERVICES:
        lines.append(f"  {word:<11} {COMMANDS[word][1]}")
    lines += ["", "pipeline and inspection:"]
    own = {"run": "start all services as separate processes (embedded default, no router needed)",
           "spy": "print live messages as JSON lines (omnirace spy hand --count 5)",
           "status": "live services and their counters",
           "schemas": "generate schemas/ from the message structs (--write, --check)",
           "zenoh-config": "write a config with the mesh's credentials for the zenoh CLI; prints its path",
           "bench": "benchmarks that print figures: " + ", ".join(BENCHES)}
    for word, text in own.items():
        lines.append(f"  {word:<11} {text}")
    for word in ("demo", "pilot", "race", "command", "autopilot", "record", "replay", "router", "models", "hand"):
        lines.append(f"  {word:<11} {COMMANDS[word][1]}")
    return "\n".join(lines) + "\n"


def cmd_bench(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES:
        sys.stdout.write("usage: omnirace bench NAME [ARGS...]\n\n" + "".join(f"  {n:<11} {d}\n" for n, (_, d) in BENCHES.items()))
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    return _call(BENCHES[argv[0]][0], argv[1:])


OWN = {"run": cmd_run, "spy": cmd_spy, "status": cmd_status, "schemas": cmd_schemas, "bench": cmd_bench,
       "zenoh-config": cmd_zenoh_config}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        sys.stdout.write(_usage())
        return 0 if argv else 2
    word, rest = argv[0], argv[1:]
    if word in OWN:
        return OWN[word](rest)
    if word in COMMANDS:
        return _call(COMMANDS[word][0], rest)
    sys.stderr.write(f"omnirace: unknown command {word!r}\n\n" + _usage())
    return 2


if __name__ == "__main__":
    sys.exit(main())
