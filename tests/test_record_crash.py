"""A recorder killed outright (kill -9) leaves a file that reads, and replays, up to its last second; a recording
cut at any byte reads every message of its complete chunks, and nothing else."""

from __future__ import annotations

import random
import signal
import struct
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zenoh

from common.keys import Stream
from common.messages import (
    Array,
    ColorFormat,
    Command,
    CommandSource,
    Frame,
    Hand,
    Message,
    Setpoint,
    decode,
    encode,
    new_header,
)
from common.record import (
    Recorded,
    Recorder,
    Recording,
    RecordingError,
    TruncatedRecording,
    read,
    read_messages,
)
from tests.support import REPO, Mesh

PUBLISH_S = 3.0
RATE_HZ = 30
FRESH_S = 1.2  # the newest message a killed recorder's file gives back is at most this much older than the last sent

# the MCAP framing (mcap.dev/spec), read here on its own so that the reader under test is not its own judge
MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_MESSAGE, OP_CHUNK = 0x02, 0x05, 0x06
MESSAGE_FIXED = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time


def _records(data: bytes, pos: int) -> Iterator[tuple[int, bytes, int]]:
    """(opcode, body, end offset) of each complete record from `pos`."""
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if end > len(data):
            return
        yield opcode, data[pos + 9:end], end
        pos = end


def chunk_layout(data: bytes) -> list[tuple[int, list[bytes]]]:
    """For each complete top-level chunk (or lone message) of an MCAP file, where it ends and its messages' payloads."""
    assert data[:8] == MAGIC
    out: list[tuple[int, list[bytes]]] = []
    for opcode, body, end in _records(data, 8):
        if opcode == OP_FOOTER:
            break
        if opcode == OP_MESSAGE:
            out.append((end, [body[MESSAGE_FIXED:]]))
        elif opcode == OP_CHUNK:
            (name_len,) = struct.unpack_from("<I", body, 28)  # after start, end, uncompressed size, crc
            compression = body[32:32 + name_len].decode()
            (size,) = struct.unpack_from("<Q", body, 32 + name_len)
            inner = body[40 + name_len:40 + name_len + size]
            if compression == "lz4":
                inner = lz4.frame.decompress(inner)
            else:
                assert compression == "", compression
            out.append((end, [b[MESSAGE_FIXED:] for op, b, _ in _records(inner, 0) if op == OP_MESSAGE]))
    return out


def _read_all(path: Path) -> tuple[list[Recorded], list[warnings.WarningMessage]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = list(read(path))
    return got, [w for w in caught if issubclass(w.category, TruncatedRecording)]


def _utc(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclass
class Killed:
    keyexpr: str
    mesh: Mesh
    path: Path
    sent: dict[str, list[bytes]]  # key -> payloads in the order published
    types: dict[str, type[Message]]
    last_sent: float  # capture time of the last message published before the kill


def _frame(i: int, rng: np.random.Generator) -> bytes:
    """A 640x640 BGR frame (1.2 MB) with a band of noise: incompressible enough to be a real chunk of its own."""
    color = np.zeros((640, 640, 3), np.uint8)
    color[:48] = rng.integers(0, 255, (48, 640, 3), dtype=np.uint8)
    return encode(Frame(header=new_header("camera", i), source="test", width=640, height=640,
                        color_format=ColorFormat.BGR8, color=Array.of(color)))


@pytest.fixture(scope="module", params=["command", "**"])
def killed(request, tmp_path_factory) -> Iterator[Killed]:
    """`omnirace record KEYEXPR` on a private mesh, fed for a few seconds at 30 Hz, then killed with SIGKILL."""
    keyexpr = request.param
    mesh = Mesh()
    out = tmp_path_factory.mktemp("killed") / "killed.mcap"
    rng = np.random.default_rng(7)
    try:
        rec = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", keyexpr, "--out", str(out)],
                               env=mesh.env(), cwd=REPO, stderr=subprocess.PIPE, text=True)
        try:
            with mesh.session() as s:
                def command(i: int) -> Command:
                    return Command(header=new_header("arbiter", i + 1), source=CommandSource.ARBITER, session=4242,
                                   setpoint=Setpoint(), state="IDLE", note=f"tick {i}")

                makers = {mesh.cfg.keys.key_for(command(0)): command}
                if keyexpr == "**":
                    makers[mesh.cfg.keys.key_for(Hand(header=new_header("t", 1), detected=False))] = (
                        lambda i: Hand(header=new_header("handpose", i + 1), detected=False))
                    makers[mesh.cfg.keys.stream(Stream.FRAME)] = lambda i: _frame(i, rng)
                pubs = {}
                for key in makers:
                    pubs[key] = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                    ready = threading.Event()
                    listener = pubs[key].declare_matching_listener(
                        lambda st, ev=ready: ev.set() if st.matching else None)
                    assert pubs[key].matching_status.matching or ready.wait(30), "the recorder never subscribed"
                    listener.undeclare()
                sent: dict[str, list[bytes]] = {k: [] for k in makers}
                types: dict[str, type[Message]] = {}
                t0 = time.monotonic()
                i = 0
                last_sent = 0.0
                while time.monotonic() - t0 < PUBLISH_S:
                    for key, make in makers.items():
                        msg = make(i)
                        payload = msg if isinstance(msg, bytes) else encode(msg)
                        types[key] = Frame if isinstance(msg, bytes) else type(msg)
                        pubs[key].put(payload)
                        sent[key].append(payload)
                    last_sent = time.time()
                    i += 1
                    time.sleep(max(0.0, t0 + i / RATE_HZ - time.monotonic()))  # the publisher's own pace
                rec.send_signal(signal.SIGKILL)
                rec.wait(10)
        finally:
            if rec.poll() is None:
                rec.kill()
            rec.communicate(timeout=10)
        assert rec.returncode == -signal.SIGKILL
        yield Killed(keyexpr, mesh, out, sent, types, last_sent)
    finally:
        mesh.close()


def test_a_killed_recorder_leaves_a_file_that_reads_up_to_its_last_second(killed: Killed):
    got, truncated = _read_all(killed.path)
    assert len(truncated) == 1, "a file its recorder never closed must be reported as cut short"
    assert _utc(max(r.log_time_ns for r in got)) in str(truncated[0].message)
    logged = [r.log_time_ns for r in got]
    assert logged == sorted(logged)
    for key, sent in killed.sent.items():
        payloads = [r.payload for r in got if r.key == key]
        assert payloads and payloads == sent[: len(payloads)], f"{key}: {len(payloads)} of {len(sent)}, not in order"
        newest = decode(payloads[-1], killed.types[key]).header.capture_time
        assert newest >= killed.last_sent - FRESH_S, f"{key}: {killed.last_sent - newest:.2f} s lost before the kill"
    assert {r.key for r in got} == set(killed.sent)
    with pytest.warns(TruncatedRecording):
        seqs = [m.header.seq for _, _, m in read_messages(killed.path, Stream.COMMAND)]
    assert seqs and seqs == list(range(1, len(seqs) + 1))


def test_replay_publishes_what_a_killed_recorder_kept_and_says_up_to_when(killed: Killed):
    got, _ = _read_all(killed.path)
    recorded = [decode(r.payload, Command).note for r in got if killed.types[r.key] is Command]
    notes: list[str] = []
    with killed.mesh.session() as s:
        s.declare_subscriber(killed.mesh.cfg.keys.stream(Stream.COMMAND),
                             lambda sample: notes.append(decode(sample.payload.to_bytes(), Command).note))
        out = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(killed.path), "--speed", "0",
                              "--include-commands"], env=killed.mesh.env(), cwd=REPO, capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        deadline = time.monotonic() + 10
        while len(notes) < len(recorded):
            assert time.monotonic() < deadline, f"{len(notes)} of {len(recorded)} commands replayed: {out.stderr}"
            time.sleep(0.01)
    assert notes == recorded
    assert "Traceback" not in out.stderr
    lines = [line for line in out.stderr.splitlines() if "cut short" in line]
    assert len(lines) == 1 and _utc(max(r.log_time_ns for r in got)) in lines[0], out.stderr


def _cuts(data: bytes, ends: list[int], rng: random.Random) -> list[int]:
    near = [e + d for e in rng.sample(ends, min(12, len(ends))) for d in (-1, 0, 1)]
    return sorted({*range(0, 12), *near, *(rng.randrange(len(data)) for _ in range(40)), len(data)})


def test_a_killed_recorder_s_file_cut_at_any_byte_reads_every_complete_chunk(killed: Killed, tmp_path):
    data = killed.path.read_bytes()
    layout = chunk_layout(data)
    key_of = {p: k for k, sent in killed.sent.items() for p in sent}
    in_file = [p for _, payloads in layout for p in payloads]
    for key, sent in killed.sent.items():  # the spec's reading of the file agrees with what was published
        assert [p for p in in_file if key_of[p] == key] == sent[: sum(key_of[p] == key for p in in_file)]
    assert len(layout) >= 3, "the recorder wrote everything in one chunk"
    part = tmp_path / "cut.mcap"
    for cut in _cuts(data, [e for e, _ in layout], random.Random(3)):
        part.write_bytes(data[:cut])
        got, truncated = _read_all(part)
        expected = [p for end, payloads in layout if end <= cut for p in payloads]
        assert sorted(r.payload for r in got) == sorted(expected), f"cut at {cut} of {len(data)}"
        assert all(r.key == key_of[r.payload] for r in got), f"cut at {cut}"
        assert [r.log_time_ns for r in got] == sorted(r.log_time_ns for r in got), f"cut at {cut}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", TruncatedRecording)
            decoded = list(read_messages(part))
        assert len(decoded) == len(expected), f"cut at {cut}: a recovered message does not decode"
        assert len(truncated) == 1, f"cut at {cut}: not reported as cut short"


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _hand(i: int) -> bytes:
    return encode(Hand(header=new_header("handpose", i), detected=False))


def test_the_recorder_hands_what_it_has_to_the_os_within_its_flush_interval(tmp_path):
    clock = FakeClock()
    path = tmp_path / "live.mcap"
    key = "omnirace/rec/hand"
    r = Recorder(path, clock=clock, flush_interval_s=0.5, chunk_bytes=64 * 1024)
    written = []
    for i in range(20):  # 10 Hz for 2 s: a message at 0.5 s, 1.0 s... finds the interval over
        clock.t = i / 10
        written.append(_hand(i))
        r.write(Recorded(key, None, written[-1], time.time_ns()))
        r.flush_if_due()
        on_disk = [p for _, payloads in chunk_layout(path.read_bytes()) for p in payloads]
        assert written[: len(on_disk)] == on_disk
        assert len(on_disk) >= i + 1 - 5, f"at {clock.t:.1f} s: {len(written) - len(on_disk)} messages not on disk"
    clock.t += 0.5  # quiet: the idle recorder's own call puts the last ones down
    r.flush_if_due()
    assert [p for _, payloads in chunk_layout(path.read_bytes()) for p in payloads] == written
    big = b"\x00" * (64 * 1024)  # a chunk's worth goes down at once, whatever the time
    r.write(Recorded(key, None, big, time.time_ns()))
    assert [p for _, payloads in chunk_layout(path.read_bytes()) for p in payloads][-1] == big
    r.close()


def test_a_closed_recording_cut_at_any_byte_reads_every_complete_chunk(tmp_path):
    clock = FakeClock()
    path = tmp_path / "closed.mcap"
    keys = ["omnirace/rec/hand", "omnirace/rec/command/arbiter", "omnirace/rec/odd"]
    r = Recorder(path, clock=clock, flush_interval_s=0.5)
    key_of: dict[bytes, str] = {}
    t = time.time_ns()
    for i in range(60):
        clock.t = i / 20
        payload = _hand(i) if i % 3 == 0 else b"\xc1 not msgpack %d" % i if i % 3 == 2 else encode(
            Command(header=new_header("arbiter", i), source=CommandSource.ARBITER, note=f"{i}"))
        key_of[payload] = keys[i % 3]
        r.write(Recorded(keys[i % 3], None, payload, t + i * 1_000_000))
    r.close()
    data = path.read_bytes()
    layout = chunk_layout(data)
    assert [p for _, payloads in layout for p in payloads] == list(key_of)
    part = tmp_path / "cut.mcap"
    for cut in list(range(0, len(data), 7)) + [e + d for e, _ in layout for d in (-1, 0, 1)] + [len(data)]:
        part.write_bytes(data[:cut])
        got, truncated = _read_all(part)
        expected = [p for end, payloads in layout if end <= cut for p in payloads]
        assert [rec.payload for rec in got] == expected, f"cut at {cut} of {len(data)}"
        assert all(rec.key == key_of[rec.payload] for rec in got)
        assert len(truncated) == (cut < len(data)), f"cut at {cut} of {len(data)}"


def test_a_damaged_chunk_is_counted_and_skipped_and_the_rest_read(tmp_path):
    clock = FakeClock()
    path = tmp_path / "damaged.mcap"
    r = Recorder(path, clock=clock, flush_interval_s=0.5)
    sent = []
    for i in range(30):
        clock.t = i / 10
        sent.append(_hand(i))
        r.write(Recorded("omnirace/rec/hand", None, sent[-1], time.time_ns() + i))
    r.close()
    data = bytearray(path.read_bytes())
    layout = chunk_layout(bytes(data))
    assert len(layout) >= 3
    data[layout[1][0] - 10] ^= 0xFF  # inside the second chunk's compressed messages
    path.write_bytes(bytes(data))
    recording = Recording(path)
    got = [rec.payload for rec in recording]
    assert got == [p for i, (_, payloads) in enumerate(layout) if i != 1 for p in payloads]
    assert recording.damaged == 1 and not recording.truncated


def test_a_file_that_is_not_mcap_is_one_clear_line(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_bytes(b"timestamp,key,payload\n1,hand,00\n")
    with pytest.raises(RecordingError, match="not an MCAP recording"):
        list(read(path))
    out = subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(path)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    assert out.stderr.strip().splitlines() == [f"omnirace replay: {path}: not an MCAP recording"]


def test_a_recorder_stopped_with_sigterm_closes_its_file(mesh: Mesh, tmp_path):
    out = tmp_path / "stopped.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "command", "--out", str(out)],
                           env=mesh.env(), cwd=REPO, stderr=subprocess.PIPE, text=True)
    sent = []
    try:
        with mesh.session() as s:
            first = Command(header=new_header("arbiter", 1), source=CommandSource.ARBITER)
            pub = s.declare_publisher(mesh.cfg.keys.key_for(first), congestion_control=zenoh.CongestionControl.BLOCK)
            ready = threading.Event()
            pub.declare_matching_listener(lambda st: ready.set() if st.matching else None)
            assert pub.matching_status.matching or ready.wait(30), "the recorder never subscribed"
            for i in range(10):
                sent.append(encode(Command(header=new_header("arbiter", i + 1), source=CommandSource.ARBITER)))
                pub.put(sent[-1])
            deadline = time.monotonic() + 10  # on disk within the flush interval: then they are the recorder's
            while sum(len(p) for _, p in chunk_layout(out.read_bytes())) < len(sent):
                assert time.monotonic() < deadline, "the recorder never put the commands on disk"
                time.sleep(0.05)
        rec.send_signal(signal.SIGTERM)
        _, err = rec.communicate(timeout=20)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, err
    data = out.read_bytes()
    assert data.endswith(MAGIC) and len(data) > 2 * len(MAGIC), "no footer: the file was left cut short"
    got, truncated = _read_all(out)
    assert [r.payload for r in got] == sent and truncated == []
