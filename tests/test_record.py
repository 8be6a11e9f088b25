"""omnirace record / replay: every message kept byte for byte with its time, played back in order."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import msgspec
import zenoh

from common.bus import encoding_for
from common.keys import STREAMS, Keys, Stream, stream_of
from common.messages import Action, Command, CommandSource, Hand, Header, Setpoint, decode, encode, new_header
from common.record import Recorded, Recorder, read, read_messages
from tests.fuzz import hostile_payloads
from tests.samples import samples
from tests.support import REPO, Mesh
from tools.record import CommandRewriter


def test_record_keeps_every_payload_and_replay_publishes_it_again(mesh: Mesh, tmp_path):
    out = tmp_path / "run.mcap"
    payloads = []
    for i in range(12):
        payloads.append(encode(Hand(header=new_header("test", i), detected=False)))
        if i % 4 == 0:
            payloads.append(b"\x00not msgpack %d" % i)
    rec = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "hand", "--out", str(out),
                            "--count", str(len(payloads)), "--duration", "60"],
                           env=mesh.env(), cwd=REPO, stderr=subprocess.PIPE, text=True)
    with mesh.session() as s:
        pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.HAND), encoding=encoding_for(Hand),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        ready = threading.Event()
        listener = pub.declare_matching_listener(lambda st: ready.set() if st.matching else None)
        assert pub.matching_status.matching or ready.wait(20), "the recorder never subscribed"
        listener.undeclare()
        for p in payloads:
            pub.put(p)
        _, err = rec.communicate(timeout=30)
    assert rec.returncode == 0, err
    recorded = list(read(out))
    assert [r.payload for r in recorded] == payloads
    assert all(r.key == mesh.cfg.keys.stream(Stream.HAND) for r in recorded)
    assert [r.log_time_ns for r in recorded] == sorted(r.log_time_ns for r in recorded)
    valid = list(read_messages(out, Stream.HAND))
    assert [m.header.seq for _, _, m in valid] == list(range(12))

    # replay onto another vehicle's keys: the same bytes, in the same order
    other = Keys("replayed")
    got: list[bytes] = []
    done = threading.Event()
    with mesh.session() as s:
        def on(sample: zenoh.Sample) -> None:
            got.append(sample.payload.to_bytes())
            if len(got) == len(payloads):
                done.set()

        s.declare_subscriber(other.stream(Stream.HAND), on)
        env = mesh.env(OMNIRACE_VEHICLE="replayed")
        rp = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(out), "--speed", "4"],
                            env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert rp.returncode == 0, rp.stderr
        assert done.wait(10), f"replayed {len(got)} of {len(payloads)}"
    assert got == payloads


def test_replay_of_a_missing_file_is_one_clear_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(tmp_path / "nope.mcap")],
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "no such file" in out.stderr and "Traceback" not in out.stderr


def _recorder_proc(mesh: Mesh, out, count: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "**", "--out", str(out),
                             "--count", str(count), "--duration", "60"],
                            env=mesh.env(), cwd=REPO, stderr=subprocess.PIPE, text=True)


def test_the_recorder_survives_deep_huge_and_lying_payloads_on_every_key_and_keeps_them_all(mesh: Mesh, tmp_path):
    out = tmp_path / "hostile.mcap"
    sent: list[tuple[str, bytes]] = []
    for msg in samples():
        stream = next((spec.stream for spec in STREAMS.values() if spec.payload is type(msg)), None)
        if stream is None or any(k == mesh.cfg.keys.key_for(msg) for k, _ in sent):
            continue
        key = mesh.cfg.keys.key_for(msg)
        fresh = msgspec.structs.replace(msg, header=new_header("test", 1))
        sent += [(key, p.data) for p in hostile_payloads(fresh)]
        sent.append((key, encode(msgspec.structs.replace(msg, header=Header(seq=2, capture_time=9e10)))))  # beyond
        # MCAP's nanoseconds as a publish time
    assert {stream_of(k) for k, _ in sent} == {"frame", "hand", "gesture", "command", "telemetry"}
    valid = [(mesh.cfg.keys.stream(Stream.HAND), encode(Hand(header=new_header("test", 10 + i), detected=False)))
             for i in range(3)]
    payloads = sent + valid
    rec = _recorder_proc(mesh, out, len(payloads))
    with mesh.session() as s:
        pubs = {}
        for key, _ in payloads:
            if key not in pubs:
                pubs[key] = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                ready = threading.Event()
                listener = pubs[key].declare_matching_listener(lambda st, ev=ready: ev.set() if st.matching else None)
                assert pubs[key].matching_status.matching or ready.wait(20), "the recorder never subscribed"
                listener.undeclare()
        for key, data in payloads:
            pubs[key].put(data)
        _, err = rec.communicate(timeout=60)
    assert rec.returncode == 0, err
    assert "Traceback" not in err
    recorded = [(r.key, r.payload) for r in read(out)]
    assert sorted(recorded) == sorted(payloads), err  # every one kept (the keys' order between them is the mesh's)
    assert [m.header.seq for _, _, m in read_messages(out, Stream.HAND)][-3:] == [10, 11, 12]


def _write_recording(path, messages: list[tuple[Stream, bytes]]) -> None:
    keys = Keys("rec")
    r = Recorder(path)
    t = time.time_ns() - 10**9
    for i, (stream, payload) in enumerate(messages):
        # the recorded commands are the arbiter's
        r.write(Recorded(keys.publication(stream, CommandSource.ARBITER), None, payload, t + i * 10**6))
    r.close()


def _recorded_flight() -> tuple[list[Command], list[bytes]]:
    """An operator's session as recorded: hands, and the arbiter's arm and take-off under the epoch of that day."""
    old = time.time() - 3600
    commands = [
        Command(header=Header(seq=100 + i, capture_time=old + i, stamps={"arbiter": old + i}),
                source=CommandSource.ARBITER, session=12345, control_epoch=777, action=action, command_id=cid,
                setpoint=Setpoint(forward=0.5) if action is Action.NONE else Setpoint(), height=2.0)
        for i, (action, cid) in enumerate([(Action.ARM, 4), (Action.ARM, 4), (Action.TAKEOFF, 5), (Action.NONE, 0)])
    ]
    hands = [encode(Hand(header=new_header("test", i), detected=False)) for i in range(5)]
    return commands, hands


class _Listen:
    def __init__(self, s: zenoh.Session, key: str):
        self.got: list[bytes] = []
        self.sub = s.declare_subscriber(key, lambda sample: self.got.append(sample.payload.to_bytes()))


def _replay(mesh: Mesh, path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(path), "--speed", "0", *args],
                          env=mesh.env(), cwd=REPO, capture_output=True, text=True, timeout=60)


def _interleaved(commands: list[Command], hands: list[bytes]) -> list[tuple[Stream, bytes]]:
    out: list[tuple[Stream, bytes]] = []
    for i, h in enumerate(hands):
        out.append((Stream.HAND, h))
        if i < len(commands):
            out.append((Stream.COMMAND, encode(commands[i])))
    return out


def test_replay_never_publishes_the_recorded_commands_by_default(mesh: Mesh, tmp_path):
    commands, hands = _recorded_flight()
    path = tmp_path / "flight.mcap"
    _write_recording(path, _interleaved(commands, hands))
    with mesh.session() as s:
        cmd = _Listen(s, mesh.cfg.keys.stream(Stream.COMMAND))
        hand = _Listen(s, mesh.cfg.keys.stream(Stream.HAND))
        done = _replay(mesh, path)
        assert done.returncode == 0, done.stderr
        deadline = time.monotonic() + 10
        while len(hand.got) < len(hands):  # the hands arrive: so would commands have, on the reliable key
            assert time.monotonic() < deadline, f"{len(hand.got)} of {len(hands)} hands replayed: {done.stderr}"
            time.sleep(0.01)
        only = _replay(mesh, path, "--only", "command")  # asking for the stream is not asking for commands
        assert only.returncode == 0, only.stderr
        hands_seen = len(hand.got)
        _replay(mesh, path, "--only", "hand")
        deadline = time.monotonic() + 10
        while len(hand.got) < hands_seen + len(hands):  # a later replay's hands arrived: earlier commands would have
            assert time.monotonic() < deadline
            time.sleep(0.01)
    assert cmd.got == []
    lines = [line for line in done.stderr.splitlines() if "skipped" in line]
    assert len(lines) == 1 and f"{len(commands)} recorded commands" in lines[0], done.stderr
    assert "--include-commands" in lines[0]


def test_replayed_commands_come_from_a_new_sender_with_fresh_times_and_new_ids(mesh: Mesh, tmp_path):
    commands, hands = _recorded_flight()
    path = tmp_path / "flight.mcap"
    _write_recording(path, _interleaved(commands, hands))
    started = time.time()
    with mesh.session() as s:
        cmd = _Listen(s, mesh.cfg.keys.stream(Stream.COMMAND))
        done = _replay(mesh, path, "--include-commands")
        assert done.returncode == 0, done.stderr
        deadline = time.monotonic() + 10
        while len(cmd.got) < len(commands):
            assert time.monotonic() < deadline, f"{len(cmd.got)} of {len(commands)} commands replayed: {done.stderr}"
            time.sleep(0.01)
    got = [decode(p, Command) for p in cmd.got]
    assert [c.action for c in got] == [c.action for c in commands]
    sessions = {c.session for c in got}
    assert len(sessions) == 1 and sessions.isdisjoint({0, commands[0].session})
    seqs = [c.header.seq for c in got]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
    assert all(started <= c.header.capture_time <= time.time() for c in got)
    assert all(started <= t <= time.time() for c in got for t in c.header.stamps.values())
    ids = [c.command_id for c in got]
    assert ids[0] == ids[1] and ids[0] not in (0, 4, 5) and ids[2] not in (0, 4, 5, ids[0]) and ids[3] == 0
    # the vehicle's consent is not forged: the recorded epoch stays for flightlink to refuse
    assert {c.control_epoch for c in got} == {777}


def test_the_command_rewriter_keeps_one_new_id_per_recorded_action():
    commands, _ = _recorded_flight()
    rw = CommandRewriter(session=99, first_id=500)
    out = [decode(rw.rewrite(encode(c)), Command) for c in commands]
    assert [c.command_id for c in out] == [500, 500, 501, 0]
    assert [c.header.seq for c in out] == [1, 2, 3, 4] and {c.session for c in out} == {99}
    assert rw.rewrite(b"\xc1junk") == b"\xc1junk"
