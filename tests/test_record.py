"""omnirace record / replay: every message kept byte for byte with its time, played back in order."""

from __future__ import annotations

import subprocess
import sys
import threading

import zenoh

from common.bus import encoding_for
from common.keys import Keys, Stream
from common.messages import Hand, encode, new_header
from common.record import read, read_messages
from tests.support import REPO, Mesh


def test_record_keeps_every_payload_and_replay_publishes_it_again(mesh: Mesh, tmp_path):
    out = tmp_path / "run.mcap"
    payloads = []
    for i in range(12):
        payloads.append(encode(Hand(header=new_header("test", i), detected=False)))
        if i % 4 == 0:
            payloads.append(b"\x00not msgpack %d" % i)
    rec = subprocess.Popen([sys.executable, "-m", "common.cli", "record", "hand", "--out", str(out),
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
        rp = subprocess.run([sys.executable, "-m", "common.cli", "replay", str(out), "--speed", "4"],
                            env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert rp.returncode == 0, rp.stderr
        assert done.wait(10), f"replayed {len(got)} of {len(payloads)}"
    assert got == payloads


def test_replay_of_a_missing_file_is_one_clear_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "common.cli", "replay", str(tmp_path / "nope.mcap")],
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "no such file" in out.stderr and "Traceback" not in out.stderr
