"""The contract layer between real processes: real Zenoh sessions, real service processes, the CLI tools."""

from __future__ import annotations

import json
import os
import random
import signal
import stat
import subprocess
import sys
import threading
import time

import msgspec
import pytest
import zenoh

from common.bus import BusConfig, encoding_for, schema_of, zenoh_config
from common.keys import STREAMS, Stream
from common.messages import Gesture, Hand, ServiceState, ServiceStatus, decode, encode, new_header
from tests.samples import samples
from tests.support import REPO, Mesh
from tools.status import query_status

ECHO = "tests.echo_service"


def omnirace(mesh: Mesh, *args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], env=mesh.env(), cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def test_every_stream_message_crosses_two_processes_intact(mesh):
    expected = [m for m in samples() if type(m) in {s.payload for s in STREAMS.values()}]
    got: list[tuple[str, bytes, str | None]] = []
    all_in = threading.Event()
    with mesh.session() as s:
        def on(sample: zenoh.Sample) -> None:
            got.append((str(sample.key_expr), sample.payload.to_bytes(), schema_of(sample.encoding)))
            if len({(k, p) for k, p, _ in got}) >= len(expected):
                all_in.set()

        s.declare_subscriber(mesh.cfg.keys.everything, on)
        child = subprocess.Popen([sys.executable, "-m", "tests.publish_samples", mesh.vehicle, str(mesh.port_base)],
                                 cwd=REPO, stdin=subprocess.PIPE, text=True)
        try:
            assert all_in.wait(30), f"received {len(got)} of {len(expected)}: {[(k, len(p)) for k, p, _ in got]}"
        finally:
            child.communicate("", timeout=10)
    assert child.returncode == 0
    for msg in expected:
        spec = next(sp for sp in STREAMS.values() if sp.payload is type(msg))
        matches = [(k, p, sch) for k, p, sch in got if k == mesh.cfg.keys.key_for(msg)
                   and decode(p, spec.payload) == msg]
        assert matches, f"{type(msg).__name__} did not arrive intact"
        assert matches[0][2] == type(msg).SCHEMA  # encoding application/msgpack;<Schema>


def _status(mesh: Mesh, name: str) -> ServiceStatus:
    with mesh.session() as s:
        deadline = time.monotonic() + 10
        while True:
            st = query_status(s, mesh.cfg.keys, name)
            if isinstance(st, ServiceStatus) or time.monotonic() > deadline:
                break
    assert isinstance(st, ServiceStatus), st
    return st


def test_service_appears_in_status_and_disappears_within_1s_of_kill_9(mesh):
    proc = mesh.start("echo", module=ECHO)
    out = omnirace(mesh, "status", "--json")
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    echo = next(r for r in rows if r["service"] == "echo")
    assert echo["state"] == "running" and echo["pid"] == proc.proc.pid and echo["details"] == {"label": "five"}
    table = omnirace(mesh, "status")
    assert "echo" in table.stdout and "running" in table.stdout

    gone = threading.Event()
    with mesh.session() as s:
        def on(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                gone.set()

        s.liveliness().declare_subscriber(mesh.cfg.keys.alive("echo"), on, history=True)
        t0 = time.monotonic()
        proc.kill9()
        assert gone.wait(5), "liveliness token never went away"
        assert time.monotonic() - t0 < 1.0
    assert "no live services" in omnirace(mesh, "status").stdout


def test_sigterm_stops_a_service_within_1s(mesh):
    proc = mesh.start("echo", module=ECHO)
    t0 = time.monotonic()
    proc.proc.send_signal(signal.SIGTERM)
    code = proc.proc.wait(5)
    assert time.monotonic() - t0 < 1.0
    assert code == 0
    proc.terminate()
    assert "stopped" in proc.output


def _garbage(rng: random.Random, valid: bytes) -> bytes:
    kind = rng.randrange(6)
    if kind == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 300)))
    if kind == 1:  # bit flips in a valid payload
        b = bytearray(valid)
        for _ in range(rng.randrange(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == 2:  # truncated
        return valid[: rng.randrange(len(valid))]
    plain = msgspec.msgpack.decode(valid)
    if kind == 3:
        plain["header"]["version"] = rng.choice([0, 2, 99, "1", None])
    elif kind == 4:
        plain["landmarks_px"]["shape"] = [rng.randrange(0, 50), 2]
    else:
        plain[rng.choice(["score", "detected", "handedness"])] = rng.choice([float("nan"), "x", [1], {"a": 1}, -5])
    return msgspec.msgpack.encode(plain)


def test_1000_bad_payloads_are_counted_and_the_next_valid_one_is_processed(mesh):
    proc = mesh.start("echo", module=ECHO)
    hand = next(m for m in samples() if isinstance(m, Hand) and m.detected)
    valid = encode(hand)
    rng = random.Random(1234)
    payloads = [_garbage(rng, valid) for _ in range(1000)]
    # a mutation can by chance leave a valid Hand: those are not expected to be rejected
    bad = []
    for p in payloads:
        try:
            decode(p, Hand)
        except ValueError:
            bad.append(p)
    reply = threading.Event()
    with mesh.session() as s:
        def on(sample: zenoh.Sample) -> None:
            g = decode(sample.payload.to_bytes(), Gesture)
            if g.header.seq == 4242:
                reply.set()

        s.declare_subscriber(mesh.cfg.keys.stream(Stream.GESTURE), on)
        # a reliable BLOCK publisher so that every bad payload reaches the service (the real key drops under load)
        pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.HAND), encoding=encoding_for(Hand),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        # the key is latest-only (RingChannel(1)): a newer sample replaces one not yet taken, so each payload
        # is sent once the service has taken the previous one, as its received counter shows
        base = _status(mesh, "echo").received
        for i, p in enumerate(bad):
            pub.put(p)
            deadline = time.monotonic() + 5
            while (st := query_status(s, mesh.cfg.keys, "echo")) and (
                not isinstance(st, ServiceStatus) or st.received < base + i + 1
            ):
                assert time.monotonic() < deadline, f"payload {i} never taken: {st}"
        assert proc.proc.poll() is None, "the service died"
        assert st.rejected == len(bad) and st.state is ServiceState.RUNNING
        assert st.last_error
        good = Hand(header=new_header("test", 4242), detected=False)
        pub.put(encode(good))
        assert reply.wait(5), "no answer to the valid Hand after the garbage"
    # logged once per burst, not once per payload
    assert sum("rejected payload" in line for line in proc.lines) < 5


def test_spy_prints_json_lines_and_a_marker_for_undecodable_payloads(mesh):
    mesh.start("echo", module=ECHO)
    spy = subprocess.Popen([sys.executable, "-m", "tools.cli", "spy", "gesture", "--count", "2", "--timeout", "20"],
                           env=mesh.env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with mesh.session() as s:
        gesture_key = mesh.cfg.keys.stream(Stream.GESTURE)
        hand_pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.HAND))
        # the spy is ready once its subscriber is known to our gesture publisher
        probe = s.declare_publisher(gesture_key)
        ready = threading.Event()
        probe.declare_matching_listener(lambda st: ready.set() if st.matching else None)
        assert probe.matching_status.matching or ready.wait(20)
        hand_pub.put(encode(Hand(header=new_header("test", 5), detected=False)))  # echo answers on gesture
        probe.put(b"\x00garbage")
        out, err = spy.communicate(timeout=30)
    lines = [json.loads(x) for x in out.splitlines()]
    assert spy.returncode == 0, err
    assert len(lines) == 2
    decoded = next(x for x in lines if "payload" in x)
    assert decoded["type"] == "Gesture" and decoded["key"] == gesture_key and decoded["payload"]["label"] == "five"
    marker = next(x for x in lines if x.get("undecodable"))
    assert marker["size"] == 8 and "Traceback" not in err


def test_spy_times_out_with_nonzero_exit_when_count_not_reached(mesh):
    out = omnirace(mesh, "spy", "hand", "--count", "1", "--timeout", "1")
    assert out.returncode == 1 and out.stdout == ""


def test_zenoh_cli_prints_readable_json_with_our_decoder(mesh, tmp_path):
    """As documented: zenoh --config "$(omnirace zenoh-config)" subscribe -k 'omnirace/**' --decoder msgpack."""
    zenoh_cli = os.path.join(os.path.dirname(sys.executable), "zenoh")
    if not os.path.exists(zenoh_cli):
        pytest.skip("zenoh-cli is not installed (it is a test dependency: pip install -e '.[test]')")
    mesh.start("echo", module=ECHO)
    made = subprocess.run([sys.executable, "-m", "tools.cli", "zenoh-config", "--out", str(tmp_path / "zenoh.json5")],
                          env=mesh.env(), cwd=REPO, capture_output=True, text=True, timeout=30)
    assert made.returncode == 0, made.stderr
    config = made.stdout.strip()
    assert stat.S_IMODE(os.stat(config).st_mode) == 0o600  # it holds the mesh's secret
    sub = subprocess.Popen([zenoh_cli, "--config", config, "subscribe", "-k", "omnirace/**", "--decoder", "msgpack"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with mesh.session() as s:
            pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.HAND))
            hand = next(m for m in samples() if isinstance(m, Hand) and m.detected)
            first = None
            deadline = time.monotonic() + 20
            # the CLI prints nothing until its subscription has propagated: publish until a line arrives
            reader_line: list[str] = []
            got = threading.Event()

            def read() -> None:
                assert sub.stdout is not None
                reader_line.append(sub.stdout.readline())
                got.set()

            threading.Thread(target=read, daemon=True).start()
            while not got.wait(0.2) and time.monotonic() < deadline:
                pub.put(encode(hand))
            first = reader_line[0] if reader_line else ""
    finally:
        sub.terminate()
        sub.wait(5)
    record = json.loads(first)
    assert record["type"] in ("Hand", "Gesture")
    if record["type"] == "Hand":
        assert record["payload"]["handedness"] == "right" and len(record["payload"]["landmarks_px"]) == 21


def test_bad_config_stops_with_one_line_naming_the_setting():
    env = dict(os.environ, OMNIRACE_PORT_BASE="seventy")
    out = subprocess.run([sys.executable, "-m", ECHO], env=env, cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1] == "echo: bad config: OMNIRACE_PORT_BASE='seventy': invalid literal for int() with base 10: 'seventy'"
    out = subprocess.run([sys.executable, "-m", ECHO, "--vehicle", "a/b"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--vehicle" in out.stderr and "Traceback" not in out.stderr


def test_flags_win_over_environment_which_wins_over_defaults():
    from common.config import from_namespace, parser_for
    from tests.echo_service import EchoConfig

    p = parser_for(EchoConfig, "echo", "")
    env = {"OMNIRACE_VEHICLE": "envcar", "OMNIRACE_LABEL": "rock", "OMNIRACE_CONNECT": "tcp/10.0.0.1:7447,tcp/10.0.0.2:7447"}
    cfg = from_namespace(EchoConfig, p.parse_args([]), env)
    assert cfg.bus.vehicle == "envcar" and cfg.label == "rock"
    assert cfg.bus.connect == ("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447")
    cfg = from_namespace(EchoConfig, p.parse_args(["--vehicle", "flagcar", "--label", "okay"]), env)
    assert cfg.bus.vehicle == "flagcar" and cfg.label == "okay"
    assert from_namespace(EchoConfig, p.parse_args([]), {}).bus.vehicle == "drone1"


def test_zenoh_configuration_modes():
    cfg = BusConfig(port_base=9100)
    peer = json.loads(zenoh_config(cfg, "arbiter").get_json("connect/endpoints"))
    assert "tcp/127.0.0.1:9103" not in peer and "tcp/127.0.0.1:9100" in peer  # never connects to itself
    assert json.loads(zenoh_config(cfg, "arbiter").get_json("listen/endpoints")) == ["tcp/127.0.0.1:9103"]
    assert json.loads(zenoh_config(cfg, "arbiter").get_json("scouting/multicast/enabled")) is False
    client = zenoh_config(BusConfig(connect=("tcp/10.1.2.3:7447",)), "arbiter")
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/10.1.2.3:7447"]


def test_every_embedded_session_authenticates_and_a_zenoh_config_file_stays_a_pass_through(tmp_path):
    secret_file = tmp_path / "mesh-secret"
    for cfg, node in ((BusConfig(port_base=9100, secret_file=secret_file), "arbiter"),
                      (BusConfig(port_base=9100, secret_file=secret_file), None),
                      (BusConfig(connect=("tcp/10.1.2.3:7447",), secret_file=secret_file), None)):
        auth = json.loads(zenoh_config(cfg, node).get_json("transport/auth/usrpwd"))
        assert auth["user"] == "omnirace" and auth["password"] == secret_file.read_text().strip(), (cfg, node)
    own = tmp_path / "own.json5"
    own.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.9.9.9:7447"] } }')
    passed = zenoh_config(BusConfig(zenoh_config=own, secret_file=tmp_path / "unused"), None)
    assert json.loads(passed.get_json("transport/auth/usrpwd"))["password"] is None
    assert json.loads(passed.get_json("connect/endpoints")) == ["tcp/10.9.9.9:7447"]
    assert not (tmp_path / "unused").exists()


def test_private_mesh_ports_avoid_the_ephemeral_range():
    """A mesh's peers dial each other from ephemeral ports; a listener port inside that range can be taken
    between the check and the service's start (seen as 'Address already in use' in a benchmark)."""
    from common.bus import MESH_SIZE, _ephemeral_ports, find_free_port_base

    lo, hi = _ephemeral_ports()
    for _ in range(20):
        base = find_free_port_base()
        assert base + MESH_SIZE <= lo or base > hi, (base, lo, hi)
        assert base >= 1024 and base + MESH_SIZE <= 65535
