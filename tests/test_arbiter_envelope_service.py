"""The arbiter's shell on the in-memory mesh against a scripted flightlink: its Command rate stays bounded whatever
flightlink answers, and an interruption (a new control epoch) takes it out of CONTROL for good.

The test plays flightlink (liveliness token, Telemetry, Outcomes) and the perception (Hand and Gesture at 30 fps)
from the mesh's own bus; it counts the Commands the arbiter publishes.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np

from common.bus import Transport
from common.config import from_namespace, parser_for
from common.keys import Service, Stream
from common.memory import MemoryMesh
from common.messages import (
    Action,
    Array,
    Command,
    CommandSource,
    Gesture,
    GestureLabel,
    Hand,
    LinkState,
    Outcome,
    PalmPose,
    Telemetry,
    new_header,
)
from services.arbiter.main import ArbiterConfig, setup

G = GestureLabel
PIXELS = Array.of(np.zeros((21, 2), np.float32))
EPOCH = 1234


class Stage:
    """Perception and a stand-in flightlink, from one session; every Command received is kept with its time."""

    def __init__(self, bus: Transport, refuse_land: str = ""):
        self.bus = bus  # its subscription lives as long as it does
        self.pubs = {s: bus.publisher(s) for s in (Stream.HAND, Stream.GESTURE, Stream.TELEMETRY)}
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.cmds: list[tuple[float, Command]] = []
        self.outcomes: list[Outcome] = []
        self.answered: set[int] = set()
        self.refuse_land = refuse_land
        self.epoch, self.interruption = EPOCH, "flightlink started"
        self.visible, self.label, self.pitch = False, G.NONE, 0.0
        self.seq = 0
        self.stop = threading.Event()
        bus.subscribe(Stream.COMMAND, self._on_command)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _next(self) -> int:
        self.seq += 1
        return self.seq

    def telemetry(self) -> None:
        with self.lock:
            outcomes = list(self.outcomes[-5:])
            epoch, why = self.epoch, self.interruption
        self.pubs[Stream.TELEMETRY].put(Telemetry(
            header=new_header("test", self._next()), link=LinkState.CONNECTED, armed=True, airborne=True,
            following="console" if self.refuse_land else "arbiter", outcomes=outcomes, control_epoch=epoch,
            interruption=why))

    def _on_command(self, c: Command) -> None:
        answer = False
        with self.changed:
            self.cmds.append((time.monotonic(), c))
            if c.action is Action.LAND and self.refuse_land and c.command_id not in self.answered:
                # like flightlink while the console has priority: refused at once, in the next Telemetry
                self.answered.add(c.command_id)
                self.outcomes.append(Outcome(command_id=c.command_id, source=CommandSource.ARBITER,
                                             action=c.action, ok=False, message=self.refuse_land, time=time.time()))
                answer = True
            self.changed.notify_all()
        if answer:
            self.telemetry()

    def _run(self) -> None:
        n = 0
        while not self.stop.wait(1 / 30):
            n += 1
            v = self.visible
            pose = PalmPose(valid=True, pitch=math.radians(self.pitch), position=[0.0, 0.0, 0.5])
            self.pubs[Stream.HAND].put(Hand(header=new_header("test", self._next()), detected=v,
                                            score=0.9 if v else 0.0, landmarks_px=PIXELS if v else None,
                                            pose=pose if v else None))
            self.pubs[Stream.GESTURE].put(Gesture(header=new_header("test", self._next()),
                                                  label=self.label if v else G.NONE,
                                                  confidence=0.95 if v else 0.0, hand_detected=v))
            if n % 3 == 0:
                self.telemetry()

    def wait_for(self, pred: Callable[[Command], bool], timeout: float, after: float = -math.inf) -> Command | None:
        """The first Command received since `after` (monotonic) for which `pred` holds, or None at the deadline."""
        deadline = time.monotonic() + timeout
        seen = 0
        with self.changed:
            while True:
                for t, c in self.cmds[seen:]:
                    if t >= after and pred(c):
                        return c
                seen = len(self.cmds)
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.changed.wait(left)

    def since(self, t0: float) -> list[Command]:
        with self.lock:
            return [c for t, c in self.cmds if t >= t0]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(1)


def _arbiter(mesh: MemoryMesh, *argv: str) -> None:
    cfg = from_namespace(ArbiterConfig, parser_for(ArbiterConfig, "arbiter", "").parse_args(list(argv)), {})
    mesh.start(Service.ARBITER, cfg, setup)


def test_a_refused_land_is_not_a_command_storm():
    with MemoryMesh() as mesh:
        _arbiter(mesh, "--lost-land-s", "1", "--retry-s", "2")
        token = mesh.alive(Service.FLIGHTLINK)
        stage = Stage(mesh.bus, refuse_land="land ignored: following console")
        try:
            # airborne (the console took off), no hand in view: after 1 s the arbiter wants to land
            first = stage.wait_for(lambda c: c.action is Action.LAND, 15)
            assert first is not None, "the arbiter never tried to land"
            t0 = time.monotonic()
            time.sleep(5.0)  # the measured window: every Command of it is counted
            window = stage.since(t0)
        finally:
            stage.close()
            token.undeclare()
    rate = len(window) / 5.0
    lands = {c.command_id for c in window if c.action is Action.LAND} - {first.command_id}
    print(f"{rate:.0f} commands/s, {len(lands)} new land ids in 5 s")
    assert rate <= 30, f"{rate:.0f} commands/s while flightlink refuses the land"
    assert len(lands) <= 3, f"{len(lands)} new land commands in 5 s with --retry-s 2"
    assert lands, "the refused land is tried again after the cooldown"
    last = window[-1]
    assert "following console" in last.note and last.setpoint.is_zero() and last.session == first.session


def test_a_new_control_epoch_leaves_control_for_good():
    with MemoryMesh() as mesh:
        _arbiter(mesh)
        token = mesh.alive(Service.FLIGHTLINK)
        stage = Stage(mesh.bus)
        try:
            stage.visible = True
            assert stage.wait_for(lambda c: c.state == "FLYING", 10), "the arbiter never followed telemetry"
            for label in (G.ROCK, G.THUMBS_UP):  # the operator enters CONTROL
                stage.label = label
                time.sleep(0.7)  # the scripted input: a gesture held for this long
                stage.label = G.NONE
                time.sleep(0.3)
            time.sleep(0.8)  # past the grammar's cooldown
            stage.label = G.FIVE
            time.sleep(0.3)  # the resting hand becomes the neutral pose
            stage.pitch = 25.0
            flying = stage.wait_for(lambda c: c.setpoint.forward > 0.1, 5)
            assert flying is not None and flying.state == "CONTROL" and flying.control_epoch == EPOCH

            with stage.lock:
                stage.epoch, stage.interruption = EPOCH + 1, "mode LOITER set by another GCS"
                changed = time.monotonic()
            left = stage.wait_for(lambda c: c.state != "CONTROL", 2, after=changed)
            assert left is not None, "still in CONTROL after the new epoch"
            assert left.setpoint.is_zero() and "LOITER" in left.note and left.state == "FLYING"
            t0 = time.monotonic()
            time.sleep(1.5)  # the hand goes on flying forward under the new epoch
            after = stage.since(t0)
        finally:
            stage.close()
            token.undeclare()
    assert after and all(c.setpoint.is_zero() and c.state == "FLYING" for c in after)
    assert all(c.control_epoch == EPOCH for c in after), "a new epoch is adopted only on the operator's act"
    seqs = [c.header.seq for c in after]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False)), "header.seq rises with every Command"


def test_telemetry_that_flaps_cannot_drive_the_command_rate():
    with MemoryMesh() as mesh:
        _arbiter(mesh, "--max-rate-hz", "50")
        token = mesh.alive(Service.FLIGHTLINK)
        bus = mesh.bus
        got: list[tuple[float, Command]] = []
        lock = threading.Lock()

        def on_cmd(c: Command) -> None:
            with lock:
                got.append((time.monotonic(), c))

        bus.subscribe(Stream.COMMAND, on_cmd)
        tele = bus.publisher(Stream.TELEMETRY)
        try:
            t0 = time.monotonic()
            n = 0
            while time.monotonic() - t0 < 3.0:  # a broken flightlink: in the air, on the ground, in the air...
                n += 1
                up = n % 2 == 0
                tele.put(Telemetry(header=new_header("test", n), link=LinkState.CONNECTED, armed=up, airborne=up,
                                   control_epoch=EPOCH))
                time.sleep(0.0005)
            t1 = time.monotonic()
            n += 1
            tele.put(Telemetry(header=new_header("test", n), link=LinkState.CONNECTED, armed=True, airborne=True,
                               control_epoch=EPOCH))
            settled = None
            while settled is None and time.monotonic() - t1 < 2.0:
                with lock:
                    settled = next((t for t, c in got if t > t1 and c.state == "FLYING"), None)
                time.sleep(0.01)
        finally:
            token.undeclare()
    with lock:
        window = [c for t, c in got if t0 + 0.5 <= t <= t1]
        states = {c.state for c in window}
    rate = len(window) / (t1 - t0 - 0.5)
    print(f"{n / (t1 - t0):.0f} telemetry/s flapping -> {rate:.0f} commands/s, states {sorted(states)}")
    assert states == {"FLYING", "DISARMED"}, "the arbiter did follow the flapping telemetry"
    assert rate <= 50 + 20 + 5, f"{rate:.0f} commands/s with --max-rate-hz 50"
    assert settled is not None and settled - t1 < 0.3, "a change held back by the bound still goes out"
