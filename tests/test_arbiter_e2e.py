"""End to end through Zenoh: scripted Hand/Gesture streams fly the simulated ArduCopter via the real flightlink.

services.sim, services.flightlink and services.arbiter run as separate processes on a private mesh; this test
is the perception (a tool session publishing Hand and Gesture at 30 fps) and watches Telemetry and Command.
Gesture holds are the scripted input (a hold is defined by time); every check waits on a received message.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from common.autopilot import sim_args
from common.bus import Bus, find_free_port_base
from common.keys import Stream
from common.messages import (
    Action,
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

G = GestureLabel
PIXELS = Array.of(np.zeros((21, 2), np.float32))


def _require(*modules: str) -> None:
    for m in modules:
        try:
            mod = importlib.import_module(m)
        except ImportError as e:
            pytest.skip(f"{m} is missing ({e}); the end-to-end test needs it")
        if not hasattr(mod, "main"):
            pytest.skip(f"{m} has no main() yet; the end-to-end test needs it")


class Perception:
    """Publishes what the operator's hand does now, at 30 fps, from its own thread."""

    def __init__(self, bus: Bus):
        self.hand_pub = bus.publisher(Stream.HAND)
        self.gesture_pub = bus.publisher(Stream.GESTURE)
        self.label = G.NONE
        self.visible = True
        self.pitch_deg = 0.0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop.wait(1 / 30):
            seq += 1
            pose = PalmPose(valid=True, pitch=math.radians(self.pitch_deg), position=[0.0, 0.0, 0.5])
            v = self.visible
            self.hand_pub.put(Hand(header=new_header("test", seq), detected=v, score=0.95 if v else 0.0,
                                   landmarks_px=PIXELS if v else None, pose=pose if v else None))
            self.gesture_pub.put(Gesture(header=new_header("test", seq), label=self.label if v else G.NONE,
                                         confidence=0.96 if v else 0.0, hand_detected=v))

    def show(self, label: GestureLabel, seconds: float) -> None:
        self.label = label
        time.sleep(seconds)  # the scripted input: a gesture held for this long


class Watch:
    """The latest Telemetry and Command, with waits on a condition signalled by the subscribers."""

    def __init__(self, bus: Bus):
        self.cond = threading.Condition()
        self.tele: Telemetry | None = None
        self.cmd: Command | None = None
        self.cmds: list[Command] = []
        bus.subscribe(Stream.TELEMETRY, self._on_tele)
        bus.subscribe(Stream.COMMAND, self._on_cmd)

    def _on_tele(self, t: Telemetry) -> None:
        with self.cond:
            self.tele = t
            self.cond.notify_all()

    def _on_cmd(self, c: Command) -> None:
        with self.cond:
            self.cmd = c
            self.cmds.append(c)
            self.cond.notify_all()

    def until(self, what: str, pred: Callable[[Telemetry | None, Command | None], bool], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred(self.tele, self.cmd):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for {what}; telemetry {self.tele}; command {self.cmd}")
                self.cond.wait(left)


def forward_speed(t: Telemetry) -> float:
    vn, ve, _ = t.velocity_ned
    yaw = t.attitude[2]
    return vn * math.cos(yaw) + ve * math.sin(yaw)


def horizontal_speed(t: Telemetry) -> float:
    return math.hypot(t.velocity_ned[0], t.velocity_ned[1])


@contextlib.contextmanager
def flight(mesh, *arbiter_args: str) -> Iterator[tuple[Perception, Watch]]:
    """sim + flightlink + arbiter on the mesh, this session as the perception; the logs are shown on failure."""
    _require("services.sim.main", "services.flightlink.main")
    port = find_free_port_base(1)
    procs = [mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", *sim_args()),
             mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}"),
             mesh.start("arbiter", *arbiter_args)]
    try:
        with mesh.session() as session:
            bus = Bus(session, mesh.cfg)
            watch = Watch(bus)
            hand = Perception(bus)
            try:
                watch.until("the autopilot link and a position estimate",
                            lambda t, c: t is not None and t.link is LinkState.CONNECTED and t.has_position, 30)
                watch.until("the arbiter commanding", lambda t, c: c is not None, 10)
                yield hand, watch
            finally:
                hand.stop.set()
                hand.thread.join(1)
    except AssertionError:
        for p in procs:
            print(f"--- {p.name} ---\n{p.output[-4000:]}")
        raise


def arm_and_take_off(hand: Perception, watch: Watch) -> None:
    hand.show(G.NONE, 0.5)
    # arm: okay -> thumbs_up
    hand.show(G.OKAY, 0.9)
    hand.label = G.THUMBS_UP
    watch.until("armed", lambda t, c: t is not None and t.armed, 10)
    hand.show(G.NONE, 1.2)  # past the cooldown
    # take off: okay -> one
    hand.show(G.OKAY, 0.9)
    hand.label = G.ONE
    watch.until("take-off sent", lambda t, c: c is not None and c.action is Action.TAKEOFF, 5)
    hand.label = G.NONE
    watch.until("airborne at the take-off height",
                lambda t, c: t is not None and t.airborne and -t.position_ned[2] > 1.7, 30)
    hand.show(G.NONE, 1.2)


@pytest.mark.slow
def test_gestures_arm_take_off_fly_forward_hover_and_land(mesh):
    with flight(mesh) as (hand, watch):
        arm_and_take_off(hand, watch)

        # enter CONTROL: rock -> thumbs_up, then five with the hand level is the neutral pose
        hand.show(G.ROCK, 0.9)
        hand.label = G.THUMBS_UP
        watch.until("CONTROL", lambda t, c: c is not None and c.state == "CONTROL", 5)
        hand.show(G.NONE, 1.2)
        hand.show(G.FIVE, 0.3)
        assert watch.cmd is not None and watch.cmd.setpoint.is_zero(), "no jump when control starts"

        # tilt the hand forward: the drone flies forward
        hand.pitch_deg = 25.0
        watch.until("a forward setpoint", lambda t, c: c is not None and c.setpoint.forward > 0.3, 2)
        watch.until("flying forward", lambda t, c: t is not None and forward_speed(t) > 0.4, 10)
        assert watch.tele is not None
        start = list(watch.tele.position_ned)

        # the hand disappears: hover at once, the vehicle stops
        hand.visible = False
        watch.until("a hover command", lambda t, c: c is not None and c.setpoint.is_zero(), 1)
        assert "hand lost" in (watch.cmd.note if watch.cmd else "")
        watch.until("stopped", lambda t, c: t is not None and horizontal_speed(t) < 0.15, 10)
        assert watch.tele is not None
        moved = math.dist(start[:2], watch.tele.position_ned[:2])
        assert moved > 0.1, "it did fly forward"
        assert watch.tele.airborne, "hovering, not landed"

        # the hand is back: land with okay -> two
        hand.visible = True
        hand.pitch_deg = 0.0
        hand.show(G.NONE, 0.3)
        hand.show(G.OKAY, 0.9)
        hand.label = G.TWO
        watch.until("land sent", lambda t, c: c is not None and c.action is Action.LAND, 5)
        hand.label = G.NONE
        watch.until("landed and disarmed", lambda t, c: t is not None and not t.armed and not t.airborne, 40)


@pytest.mark.slow
def test_a_hand_lost_while_flying_lands_after_the_timeout(mesh):
    with flight(mesh, "--lost-land-s", "3") as (hand, watch):
        arm_and_take_off(hand, watch)
        hand.visible = False
        lost_at = time.monotonic()
        watch.until("the arbiter's landing", lambda t, c: c is not None and c.action is Action.LAND, 6)
        waited = time.monotonic() - lost_at
        assert waited >= 2.9, f"landed after {waited:.2f} s, before --lost-land-s"
        assert watch.cmd is not None and "hand lost" in watch.cmd.note
        watch.until("landed and disarmed", lambda t, c: t is not None and not t.armed and not t.airborne, 40)
