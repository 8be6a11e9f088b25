"""`omnirace bench arbiter`: Hand / Gesture in -> Command out latency through the bus.

The arbiter runs as its own process on a private loopback mesh. This process plays flightlink (a liveliness
token and airborne telemetry at 10 Hz) and the perception (Hand and Gesture at 30 fps), takes the arbiter into
CONTROL with the grammar, then:
- hand phase: `five` held, the hand pose changes every frame; each Hand changes the demand;
- gesture phase: the hand tilted and still, the gesture alternates `five` / `four` (fly / hover).
The latency of one input is from its capture time (set just before it is published) to the first Command that
carries that capture time in its header, as received here; both ends use this process's clock.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.bus import Bus, BusConfig, find_free_port_base, open_session
from common.config import ConfigError, option
from common.keys import Service, Stream
from common.messages import (
    Array,
    Command,
    Gesture,
    GestureLabel,
    Hand,
    LinkState,
    PalmPose,
    Telemetry,
    new_header,
)
from common.process import ServiceProcess, service_env
from common.stats import summary
from tools.options import parse

G = GestureLabel
PIXELS = Array.of(np.zeros((21, 2), np.float32))


def _hand(seq: int, pitch_deg: float, roll_deg: float = 0.0) -> Hand:
    return Hand(header=new_header("bench", seq), detected=True, score=0.95, landmarks_px=PIXELS,
                pose=PalmPose(valid=True, roll=math.radians(roll_deg), pitch=math.radians(pitch_deg),
                              position=[0.0, 0.0, 0.5]))


def _gesture(seq: int, label: GestureLabel) -> Gesture:
    return Gesture(header=new_header("bench", seq), label=label, confidence=0.97, hand_detected=True)


def _summary(name: str, lat_ms: list[float], sent: int) -> str:
    if not lat_ms:
        return f"{name}: no command received for {sent} inputs"
    s = summary(lat_ms)
    return f"{name}: n={s['n']}/{sent} median {s['median']:.2f} ms  p99 {s['p99']:.2f} ms  max {s['max']:.2f} ms"


def run(frames: int, fps: float, verbose: bool) -> int:
    port_base = find_free_port_base()
    cfg = BusConfig.of_this_user(vehicle="bench", port_base=port_base)
    env = service_env(cfg, "INFO" if verbose else "WARNING", signing=False)
    arbiter = ServiceProcess(Service.ARBITER, [], env, log=sys.stdout if verbose else subprocess.DEVNULL)
    try:
        with open_session(cfg, None) as session:
            return _drive(session, cfg, frames, fps, arbiter.proc)
    finally:
        arbiter.terminate()


def _drive(session, cfg: BusConfig, frames: int, fps: float, proc: subprocess.Popen) -> int:
    keys = cfg.keys
    alive = threading.Event()
    sub_alive = session.liveliness().declare_subscriber(
        keys.alive("arbiter"), lambda s: alive.set(), history=True)
    deadline = time.monotonic() + 30
    while not alive.wait(0.1):
        if proc.poll() is not None or time.monotonic() > deadline:
            print(f"arbiter did not start (exit code {proc.poll()})")
            return 1
    sub_alive.undeclare()
    token = session.liveliness().declare_token(keys.alive("flightlink"))
    bus = Bus(session, cfg)
    hand_pub, gesture_pub, tele_pub = (bus.publisher(s) for s in (Stream.HAND, Stream.GESTURE, Stream.TELEMETRY))

    lock = threading.Lock()
    first_seen: dict[float, float] = {}  # capture time -> first command's arrival
    last: list[Command] = []

    def on_command(cmd: Command) -> None:
        now = time.time()
        with lock:
            first_seen.setdefault(cmd.header.capture_time, now)
            last[:] = [cmd]

    bus.subscribe(Stream.COMMAND, on_command)
    stop = threading.Event()

    def telemetry() -> None:
        seq = 0
        while not stop.wait(0.1):
            seq += 1
            tele_pub.put(Telemetry(header=new_header("bench", seq), link=LinkState.CONNECTED, armed=True,
                                   airborne=True, mode="GUIDED"))

    threading.Thread(target=telemetry, daemon=True).start()
    period = 1.0 / fps
    seq = [0]

    def frame(label: GestureLabel, pitch: float, roll: float = 0.0) -> tuple[float, float]:
        seq[0] += 1
        h = _hand(seq[0], pitch, roll)
        hand_pub.put(h)
        g = _gesture(seq[0], label)
        gesture_pub.put(g)
        time.sleep(period)
        return h.header.capture_time, g.header.capture_time

    def hold(label: GestureLabel, seconds: float) -> None:
        for _ in range(round(seconds * fps)):
            frame(label, 0.0)

    def state() -> str:
        with lock:
            return last[0].state if last else ""

    try:
        hold(G.NONE, 1.5)  # the first telemetry makes the arbiter FLYING
        for label in (G.ROCK, G.THUMBS_UP):
            hold(label, 0.6)
            hold(G.NONE, 0.2)
        hold(G.NONE, 1.0)
        if state() != "CONTROL":
            print(f"could not enter CONTROL (arbiter state {state()!r})")
            return 1
        # hand phase
        hand_times: list[float] = []
        frame(G.FIVE, 0.0)  # the neutral pose; then every pose is outside the dead zones and inside the clip
        for i in range(frames):
            h_t, _ = frame(G.FIVE, 18.0 + 8.0 * math.sin(i / 5.0), 15.0 + 8.0 * math.cos(i / 7.0))
            hand_times.append(h_t)
        # gesture phase
        gesture_times: list[float] = []
        for i in range(frames):
            _, g_t = frame(G.FIVE if i % 2 else G.FOUR, 20.0)
            gesture_times.append(g_t)
        time.sleep(0.2)
    finally:
        stop.set()
        token.undeclare()
    with lock:
        hand_ms = [(first_seen[t] - t) * 1000 for t in hand_times if t in first_seen]
        gesture_ms = [(first_seen[t] - t) * 1000 for t in gesture_times if t in first_seen]
    print(f"arbiter bench: {frames} frames per phase at {fps:g} fps, arbiter and this tool in separate processes")
    print(_summary("Hand -> Command   ", hand_ms, len(hand_times)))
    print(_summary("Gesture -> Command", gesture_ms, len(gesture_times)))
    return 0 if hand_ms and gesture_ms else 1


@dataclass(frozen=True)
class ArbiterBenchConfig:
    frames: int = option(300, "inputs per phase")
    fps: float = option(30.0, "input rate")
    verbose: bool = option(False, "show the arbiter's log")

    def validate(self) -> None:
        if self.frames < 10 or not 1 <= self.fps <= 200:
            raise ConfigError("--frames must be >= 10 and --fps 1..200")


def main(argv: list[str] | None = None) -> int:
    _p, cfg = parse(ArbiterBenchConfig, "bench arbiter", argv, __doc__, raw_description=True)
    return run(cfg.frames, cfg.fps, cfg.verbose)



if __name__ == "__main__":
    sys.exit(main())
