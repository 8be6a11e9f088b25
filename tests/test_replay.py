"""A recorded flight replayed into a fresh pipeline gives the same gestures and the same commands."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading

import pytest

from common.keys import Stream
from common.messages import Action, Command, Gesture, MessageError, Telemetry, decode
from common.process import LocalMesh
from common.record import read_messages
from services.pilot.core import REST
from tests.support import REPO
from tools.bench.flying import arm_and_take_off, enter_control, link_ready, missing_models
from tools.bench.rig import Rig

pytestmark = pytest.mark.slow


def record(mesh: LocalMesh, out, keyexpr: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools.cli", "record", keyexpr, "--out", str(out)],
                            env=mesh.env(), cwd=REPO, stderr=subprocess.PIPE, text=True)


def stop(rec: subprocess.Popen) -> None:
    rec.send_signal(signal.SIGINT)  # the recorder closes its file
    rec.wait(20)


def recorder_ready(mesh: LocalMesh) -> None:
    """The recorder subscribes to everything of the vehicle: a key only it matches tells when it listens."""
    with mesh.session() as s:
        pub = s.declare_publisher(mesh.cfg.keys.alive("recorder-probe"))
        ready = threading.Event()
        pub.declare_matching_listener(lambda st: ready.set() if st.matching else None)
        assert pub.matching_status.matching or ready.wait(20), "the recorder never subscribed"


def held(labels: list[str], frames: int = 3) -> list[str]:
    """The gestures held for at least `frames` classified hands in a row (a one-frame flicker between two
    gestures may fall on a hand the latest-only stream skipped in one run and not in the other)."""
    out: list[str] = []
    run = 0
    for i, label in enumerate(labels):
        run = run + 1 if i and labels[i - 1] == label else 1
        if run == frames and (not out or out[-1] != label):
            out.append(label)
    return out


def outputs(path) -> tuple[list[str], list[str], list[str]]:
    """The gestures held, in order; the discrete actions in order; the arbiter's states in order."""
    gestures = [m for _, _, m in read_messages(path, Stream.GESTURE) if isinstance(m, Gesture)]
    labels = held([g.label.value for g in sorted(gestures, key=lambda g: g.header.capture_time)])
    actions: list[str] = []
    states: list[str] = []
    last_id = None
    for _, _, c in read_messages(path, Stream.COMMAND):
        assert isinstance(c, Command)
        if c.action is not Action.NONE and c.command_id != last_id:
            actions.append(c.action.value)
            last_id = c.command_id
        if not states or states[-1] != c.state:
            states.append(c.state)
    return labels, actions, states


def wait_vehicle_ready(mesh: LocalMesh, timeout: float = 30.0) -> None:
    """The first flight began once flightlink had the link and a position estimate: so does the replay."""
    ready = threading.Event()

    def on_telemetry(sample) -> None:
        with contextlib.suppress(MessageError):
            if link_ready(decode(sample.payload.to_bytes(), Telemetry), None):
                ready.set()

    with mesh.session() as s:
        s.declare_subscriber(mesh.cfg.keys.stream(Stream.TELEMETRY), on_telemetry)
        assert ready.wait(timeout), "the fresh vehicle never had a link and a position estimate"


def notes(path) -> list[str]:
    """The arbiter's distinct notes, in order (what it said when it refused something)."""
    out: list[str] = []
    for _, _, c in read_messages(path, Stream.COMMAND):
        if isinstance(c, Command) and (not out or out[-1] != f"{c.state}: {c.note}"):
            out.append(f"{c.state}: {c.note}")
    return out


def test_replaying_the_operator_gives_the_same_gesture_and_command_sequence(mesh, tmp_path):
    if missing := missing_models():
        pytest.skip(missing)
    first = tmp_path / "flight.mcap"
    rig = Rig(mesh, arbiter_args=("--takeoff-height", "1.0"))
    rig.start_core()
    rec = record(mesh, first, "**")
    recorder_ready(mesh)
    with rig.flying() as (op, watch):
        # each sequence's last gesture held 0.5 s past the response: the replay is open loop, and a gesture held
        # just long enough here falls short there when the machine is busier (seen: take-off never sent)
        arm_and_take_off(op, watch, height=1.0, margin_s=0.5)
        enter_control(op, watch, margin_s=0.5)
        op.show(REST, 1.0)
    stop(rec)
    mesh.close()

    # a fresh pipeline (new sim, flightlink, gesture, arbiter) fed only the recorded hands
    again = LocalMesh("test", cwd=str(REPO))
    second = tmp_path / "replayed.mcap"
    try:
        rig2 = Rig(again, arbiter_args=("--takeoff-height", "1.0"))
        rig2.start_core()
        wait_vehicle_ready(again)
        rec2 = record(again, second, "**")
        recorder_ready(again)
        out = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(first), "--only", "hand", "--retime"],
                             env=again.env(), cwd=REPO, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        stop(rec2)
    finally:
        again.close()

    labels1, actions1, states1 = outputs(first)
    labels2, actions2, states2 = outputs(second)
    assert {"okay", "thumbs_up", "one", "rock"} <= set(labels1), labels1
    assert labels2 == labels1
    assert actions1 == actions2 and {"arm", "takeoff"} <= set(actions1), (actions1, actions2, notes(second))
    # the replayed operator is open loop: the same gestures at the same times, but a fresh simulator may take
    # off a little later, so a CONTROL request that came early is refused this time; up to that point the
    # arbiter must go through exactly the same states
    assert "CONTROL" in states1 and states1[: len(states2)] == states2 and "FLYING" in states2, (states1, states2)
