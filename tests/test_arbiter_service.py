"""The arbiter's shell: its steady Command stream, status and liveliness watch, on the in-memory mesh; once as a
real process on a real Zenoh mesh (the transport's contract); its configuration and a bad grammar at start."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import zenoh

from common.bus import Bus
from common.config import ConfigError, from_namespace, parser_for
from common.keys import Service, Stream
from common.memory import MemoryMesh
from common.messages import (
    Array,
    Command,
    Gesture,
    GestureLabel,
    Hand,
    LinkState,
    PalmPose,
    ServiceState,
    ServiceStatus,
    Telemetry,
    decode,
    new_header,
)
from services.arbiter.main import ArbiterConfig, main, setup

G = GestureLabel
PIXELS = Array.of(np.zeros((21, 2), np.float32))


def _status(session: zenoh.Session, key: str) -> ServiceStatus:
    replies = list(session.get(key, timeout=5.0))
    assert replies and replies[0].ok is not None, f"no status reply on {key}"
    return decode(replies[0].ok.payload.to_bytes(), ServiceStatus)


def _steady_stream(cmds: list[tuple[float, Command]]) -> None:
    times = [t for t, _ in cmds[1:41]]
    gaps = np.diff(times)
    rate = (len(times) - 1) / (times[-1] - times[0])
    print(f"command rate {rate:.1f} Hz, largest gap {gaps.max() * 1000:.1f} ms")
    # flightlink hovers after 300 ms without a Command: a gap that long would be a failure
    assert rate >= 18.0 and gaps.max() < 0.3, "silence on the command key means failure"
    assert all(c.state == "DISARMED" and c.setpoint.is_zero() for _, c in cmds)


def test_commands_at_a_steady_rate_status_and_liveliness_loss():
    with MemoryMesh() as mesh:
        bus = mesh.bus
        cmds: list[tuple[float, Command]] = []
        enough = threading.Event()
        hovered = threading.Event()
        flew = threading.Event()
        lock = threading.Lock()
        state = {"flying": False}

        def on_cmd(c: Command) -> None:
            with lock:
                cmds.append((time.monotonic(), c))
                if len(cmds) >= 41:
                    enough.set()
                if state["flying"] and c.setpoint.forward > 0.1:
                    flew.set()
                if flew.is_set() and c.setpoint.is_zero() and "handpose gone" in c.note:
                    hovered.set()

        bus.subscribe(Stream.COMMAND, on_cmd)
        mesh.start(Service.ARBITER, ArbiterConfig(), setup)
        assert enough.wait(10), "no steady command stream"
        with lock:
            _steady_stream(cmds)

        # status queryable carries the state
        st = mesh.status(Service.ARBITER)
        assert st.details["mode"] == "DISARMED" and st.details["speed"] == 1
        assert st.details["summary"] == "DISARMED, speed 1"

        # Fly in CONTROL with a flightlink token, handpose token and airborne telemetry from this test,
        # then drop the handpose token: the arbiter must hover at once.
        fl = mesh.alive(Service.FLIGHTLINK)
        hp = mesh.alive(Service.HANDPOSE)
        pubs = {s: bus.publisher(s) for s in (Stream.HAND, Stream.GESTURE, Stream.TELEMETRY)}
        stop = threading.Event()
        script = {"label": G.NONE, "pitch": 0.0, "wobble": False}

        def perception() -> None:
            seq = 0
            while not stop.wait(1 / 30):
                seq += 1
                # a wobbling hand changes the demand every frame
                pitch = script["pitch"] + (2.0 * (-1) ** seq if script["wobble"] else 0.0)
                pose = PalmPose(valid=True, pitch=math.radians(pitch), position=[0, 0, 0.5])
                pubs[Stream.HAND].put(Hand(header=new_header("t", seq), detected=True, score=0.9,
                                           landmarks_px=PIXELS, pose=pose))
                pubs[Stream.GESTURE].put(Gesture(header=new_header("t", seq), label=script["label"],
                                                 confidence=0.95))
                if seq % 3 == 0:
                    pubs[Stream.TELEMETRY].put(Telemetry(header=new_header("t", seq), link=LinkState.CONNECTED,
                                                         armed=True, airborne=True))

        th = threading.Thread(target=perception, daemon=True)
        th.start()
        try:
            time.sleep(0.5)  # scripted input: the hand rests
            for label in (G.ROCK, G.THUMBS_UP):
                script["label"] = label
                time.sleep(0.8)
                script["label"] = G.NONE
                time.sleep(0.2)
            time.sleep(1.0)
            script["label"] = G.FIVE
            time.sleep(0.3)
            with lock:
                state["flying"] = True
            script["pitch"] = 25.0
            assert flew.wait(3), f"never flew forward; last {cmds[-1][1]}"
            st = mesh.status(Service.ARBITER)
            assert st.details["mode"] == "CONTROL" and st.details["last_action"] == "control"

            # hands that change the demand at 30 Hz carry the stream: the steady tick adds no repeats of them,
            # and the stream still never pauses longer than its period
            script["wobble"] = True
            time.sleep(0.3)
            w0 = time.monotonic()
            time.sleep(1.5)
            with lock:
                window = [(t, c) for t, c in cmds if w0 <= t <= w0 + 1.5]
            repeats = sum(a.setpoint == b.setpoint for (_, a), (_, b) in zip(window[:-1], window[1:], strict=True))
            gaps = np.diff([t for t, _ in window])
            print(f"wobbling hand: {len(window) / 1.5:.1f} commands/s, {repeats} repeats, largest gap "
                  f"{gaps.max() * 1000:.0f} ms")
            assert len(window) >= 30, "the hands' commands did not come through"
            assert repeats <= 3, f"{repeats} repeated set-points in 1.5 s: the tick repeats what hands just sent"
            assert gaps.max() < 0.1
            script["wobble"] = False
            t0 = time.monotonic()
            hp.undeclare()
            assert hovered.wait(2), "no hover after the handpose liveliness went"
            print(f"liveliness loss -> hover command: {(time.monotonic() - t0) * 1000:.0f} ms")
        finally:
            stop.set()
            th.join(1)
            fl.undeclare()


def test_the_arbiter_process_streams_commands_answers_status_and_hears_liveliness_on_zenoh(mesh):
    """The transport's contract: the same shell on a real session (its queryable, its liveliness subscriber)."""
    mesh.start("arbiter")
    with mesh.session() as session:
        bus = Bus(session, mesh.cfg)
        cmds: list[tuple[float, Command]] = []
        enough = threading.Event()
        lock = threading.Lock()

        def on_cmd(c: Command) -> None:
            with lock:
                cmds.append((time.monotonic(), c))
                if len(cmds) >= 41:
                    enough.set()

        bus.subscribe(Stream.COMMAND, on_cmd)
        assert enough.wait(10), "no steady command stream"
        with lock:
            _steady_stream(cmds)
        key = mesh.cfg.keys.status("arbiter")
        st = _status(session, key)
        assert st.state is ServiceState.RUNNING and st.details["summary"] == "DISARMED, speed 1"

        def services_seen(want: str) -> dict:
            deadline = time.monotonic() + 5
            while (seen := _status(session, key).details["services"]).get("handpose") != want:
                assert time.monotonic() < deadline, seen
                time.sleep(0.05)
            return seen

        hp = session.liveliness().declare_token(mesh.cfg.keys.alive("handpose"))
        services_seen("alive")
        hp.undeclare()
        services_seen("gone")


def test_a_malformed_grammar_stops_the_service_with_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "grammar.toml"
    bad.write_text('[[rule]]\nstate = "disarmed"\nsequence = ["okay", "thumbs_upp"]\naction = "arm"\n')
    with pytest.raises(SystemExit) as exit_:
        main(["--grammar", str(bad)])  # the config is loaded before any session opens
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert str(bad) in err and "rule #1" in err and "thumbs_upp" in err


def test_config_flags_and_environment_are_checked(tmp_path):
    def cfg(argv, env=None):
        ns = parser_for(ArbiterConfig, "t", "").parse_args(argv)
        return from_namespace(ArbiterConfig, ns, env or {})

    c = cfg(["--speed", "3", "--invert", "pitch,yaw", "--stale-s", "0.2"])
    assert c.speed == 3 and c.control.invert == ("pitch", "yaw") and c.safety.stale_s == 0.2
    for argv, flag in ([["--rate-hz", "10"], "--rate-hz"], [["--speed", "6"], "--speed"],
                       [["--invert", "throttle"], "--invert"], [["--dead-zone-deg", "40"], "--dead-zone-deg"],
                       [["--lost-land-s", "0"], "--lost-land-s"], [["--expo", "2"], "--expo"]):
        with pytest.raises(ConfigError, match=flag):
            cfg(argv)
    bad = tmp_path / "g.toml"
    bad.write_text("[timing]\nhold_s = 'long'\n")
    with pytest.raises(ConfigError, match=r"g\.toml.*hold_s"):
        cfg([], {"OMNIRACE_GRAMMAR": str(bad)})
