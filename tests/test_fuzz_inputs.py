"""Every input key of every service, fuzzed (tests/fuzz.py) against the real service process over Zenoh.

For each service: the payloads measured to break a subscriber (`hostile_payloads`: deep nesting, huge strings,
non-finite numbers, a lying clock), then a few hundred mutated payloads per input key, each sent once the service has taken the
previous one (the keys are latest-only: a newer sample would replace one not yet taken). Then: the process is
alive, its status counts every payload the decoder refuses as rejected, and it still answers a valid message.
For the arbiter and flightlink, nothing outside the configured limits ever comes out: every Command the
arbiter published, and the simulated vehicle's own trajectory while flightlink obeyed fuzzed Commands.
capture has no input key. `OMNIRACE_FUZZ_N` changes the number of payloads per key.
"""

from __future__ import annotations

import csv
import importlib
import itertools
import math
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import pytest
import zenoh

from common.autopilot import sim_args
from common.bus import encoding_for
from common.keys import STREAMS, Stream
from common.messages import (
    Action,
    ColorFormat,
    Command,
    CommandSource,
    Frame,
    Gesture,
    GestureLabel,
    Hand,
    Header,
    LinkState,
    Message,
    ServiceStatus,
    Setpoint,
    Telemetry,
    decode,
    encode,
    new_header,
    new_session_id,
)
from tests.fuzz import Fuzzed, Mutation, fuzz_payloads, hostile_payloads
from tests.samples import samples
from tests.support import Mesh, ServiceProcess
from tools.status import query_status

N = int(os.environ.get("OMNIRACE_FUZZ_N", "300"))


def _require(module: str) -> None:
    try:
        importlib.import_module(module)
    except Exception as e:  # a service still being written: say so instead of failing
        pytest.skip(f"{module} is not importable yet: {type(e).__name__}: {e}")


def _fresh(msg: Message, **changes: object) -> Message:
    """A sample message with a header of now (the arbiter ignores input captured long ago)."""
    return msgspec.structs.replace(msg, header=new_header("fuzz", msg.header.seq), **changes)


def _sample(cls: type[Message], pred: Callable[[Message], bool] = lambda m: True) -> Message:
    return next(m for m in samples() if isinstance(m, cls) and pred(m))


def _status(session: zenoh.Session, mesh: Mesh, name: str, timeout: float = 10.0) -> ServiceStatus:
    deadline = time.monotonic() + timeout
    while True:
        st = query_status(session, mesh.cfg.keys, name)
        if isinstance(st, ServiceStatus):
            return st
        assert time.monotonic() < deadline, f"no status from {name}: {st}"


def _matched_publisher(session: zenoh.Session, key: str, msg_type: type[Message]) -> zenoh.Publisher:
    # reliable BLOCK so that no fuzzed payload is dropped on the way (the real latest-only keys drop)
    pub = session.declare_publisher(key, encoding=encoding_for(msg_type), congestion_control=zenoh.CongestionControl.BLOCK)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
    assert pub.matching_status.matching or matched.wait(20), f"nobody subscribes to {key}"
    listener.undeclare()
    return pub


def feed(session: zenoh.Session, mesh: Mesh, proc: ServiceProcess, stream: Stream, payloads: list[Fuzzed]) -> dict:
    """Send each payload once the service has taken the previous one; the counts before and after."""
    # fuzzed Commands go on the arbiter's key: the decodable ones claim to be the arbiter's
    key = mesh.cfg.keys.publication(stream, CommandSource.ARBITER)
    pub = _matched_publisher(session, key, STREAMS[stream].payload)
    before = _status(session, mesh, proc.name)
    st = before
    for i, p in enumerate(payloads):
        pub.put(p.data)
        deadline = time.monotonic() + 20
        while True:
            st = query_status(session, mesh.cfg.keys, proc.name)
            if isinstance(st, ServiceStatus) and st.received >= before.received + i + 1:
                break
            assert proc.proc.poll() is None, f"{proc.name} died on {p.mutation} ({p.what}):\n{proc.output[-3000:]}"
            assert time.monotonic() < deadline, f"{proc.name} never took payload {i} ({p.mutation}, {p.what}): {st}"
    pub.undeclare()
    assert proc.proc.poll() is None, f"{proc.name} died:\n{proc.output[-3000:]}"
    refused = sum(not p.accepted for p in payloads)
    kinds = {m.value: sum(p.mutation is m and p.accepted for p in payloads) for m in Mutation}
    print(f"{proc.name} <- {stream.value}: {len(payloads)} payloads, {refused} refused by the decoder, "
          f"rejected counted {st.rejected - before.rejected}; decodable per kind {kinds}")
    errors = [line for line in proc.lines if " ERROR " in line]
    if errors:  # handler exceptions are counted and logged, not in ServiceStatus: show them for the record
        print(f"  {proc.name} logged {len(errors)} errors, first: {errors[0][:300]}")
    return {"before": before, "after": st, "refused": refused, "sent": len(payloads)}


def _check_counts(result: dict, handler_may_reject: bool = False) -> None:
    before, after = result["before"], result["after"]
    counted = after.rejected - before.rejected
    assert after.received - before.received == result["sent"]
    if handler_may_reject:  # its handler also refuses decodable but unusable input (e.g. a JPEG that is not one)
        assert result["refused"] <= counted <= result["sent"]
    else:
        assert counted == result["refused"], f"{counted} rejects counted for {result['refused']} refused payloads"
    assert result["refused"] == 0 or after.last_error


def _until(event: threading.Event, resend: Callable[[], None], timeout: float, what: str) -> None:
    """Resend (as a camera or the arbiter would, on a latest-only key) until the answer comes."""
    deadline = time.monotonic() + timeout
    while not event.wait(0.2):
        assert time.monotonic() < deadline, what
        resend()


class Watch:
    """Decoded samples of one key, with an event set when one matches a predicate."""

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[Message]):
        self.msg_type = msg_type
        self.got: list[Message] = []
        self.undecodable: list[str] = []
        self.pred: Callable[[Message], bool] | None = None
        self.hit = threading.Event()
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.msg_type)
        except ValueError as e:
            self.undecodable.append(str(e))
            return
        with self._lock:
            self.got.append(msg)
            pred = self.pred
        if pred is not None and pred(msg):
            self.hit.set()

    def expect(self, pred: Callable[[Message], bool]) -> threading.Event:
        with self._lock:
            self.hit = threading.Event()
            self.pred = pred
            if any(pred(m) for m in self.got):
                self.hit.set()
        return self.hit


def _marker() -> Header:
    return new_header("fuzz", 987654)


def _jpeg_frame(jpeg: bytes, width: int, height: int) -> Frame:
    return Frame(header=new_header("fuzz", 5), source="fuzz", width=width, height=height,
                 color_format=ColorFormat.JPEG, jpeg=jpeg)


def jpeg_bombs() -> list[Fuzzed]:
    """Decodable Frames whose JPEG header claims a huge image (631 bytes of 16000x16000 cost 3.7 s and 1.5 GB)."""
    import struct

    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))
    assert ok
    out = []
    for claim, (w, h) in ((16000, (64, 48)), (16000, (8192, 8192)), (8192, (8192, 8192))):
        data = bytearray(buf.tobytes())
        struct.pack_into(">HH", data, data.find(b"\xff\xc0") + 5, claim, claim)
        out.append(Fuzzed(Mutation.HUGE_ARRAY, encode(_jpeg_frame(bytes(data), w, h)), True,
                          f"JPEG claiming {claim}x{claim} in {w}x{h}"))
    return out


# ---------------------------------------------------------------------------------------------------------


def test_the_fuzzer_is_deterministic_and_covers_every_mutation():
    hand = _sample(Hand, lambda h: h.detected)
    a, b = fuzz_payloads(hand, 60, seed=3), fuzz_payloads(hand, 60, seed=3)
    assert [p.data for p in a] == [p.data for p in b]
    assert [p.data for p in a] != [p.data for p in fuzz_payloads(hand, 60, seed=4)]
    assert {p.mutation for p in a} == set(Mutation)
    assert max(len(p.data) for p in a) >= 3 * 1024 * 1024  # the huge arrays are there
    assert any(not p.accepted for p in a) and any(p.accepted for p in a)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_the_decoder_refuses_with_message_error_only(msg):
    # fuzz_payloads decodes each payload: anything but MessageError (TypeError, RecursionError...) escapes here
    payloads = fuzz_payloads(msg, 400, seed=11)
    wrong_version = [p for p in payloads if p.mutation is Mutation.SCHEMA_VERSION and p.accepted]
    assert not wrong_version, f"wrong schema versions accepted: {[p.what for p in wrong_version]}"


def test_handpose_survives_fuzzed_frames(mesh):
    _require("services.handpose.main")
    from services.handpose.models import ModelMissingError, resolve_model_path

    try:
        model = resolve_model_path()
    except ModelMissingError as e:
        pytest.skip(f"no hand model: {e}")
    proc = mesh.start("handpose", "--hand-model", str(model), timeout=60)
    bgr = _fresh(_sample(Frame, lambda f: f.color_format is ColorFormat.BGR8))
    jpeg = _fresh(_sample(Frame, lambda f: f.color_format is ColorFormat.JPEG))
    payloads = (hostile_payloads(bgr) + jpeg_bombs() + fuzz_payloads(bgr, N - N // 3, seed=101)
                + fuzz_payloads(jpeg, N // 3, seed=102))
    with mesh.session() as s:
        hands = Watch(s, mesh.cfg.keys.stream(Stream.HAND), Hand)
        result = feed(s, mesh, proc, Stream.FRAME, payloads)
        _check_counts(result, handler_may_reject=True)
        marker = _marker()
        frame = Frame(header=marker, source="fuzz", width=64, height=48, color_format=ColorFormat.BGR8,
                      color=bgr.color)
        answered = hands.expect(lambda h: h.header.capture_time == marker.capture_time)
        pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.FRAME))
        _until(answered, lambda: pub.put(encode(frame)), 20,
               f"handpose does not answer a valid frame after the fuzz:\n{proc.output[-3000:]}")
        assert not hands.undecodable, hands.undecodable[:3]
    assert proc.proc.poll() is None


def test_gesture_survives_fuzzed_hands(mesh):
    _require("services.gesture.main")
    from services.gesture.core import DEFAULT_WEIGHTS

    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"no trained gesture weights at {DEFAULT_WEIGHTS}")
    proc = mesh.start("gesture", timeout=60)
    detected = _fresh(_sample(Hand, lambda h: h.detected))
    lost = _fresh(_sample(Hand, lambda h: not h.detected))
    payloads = hostile_payloads(detected) + fuzz_payloads(detected, N - N // 4, seed=201) + fuzz_payloads(lost, N // 4, seed=202)
    with mesh.session() as s:
        gestures = Watch(s, mesh.cfg.keys.stream(Stream.GESTURE), Gesture)
        result = feed(s, mesh, proc, Stream.HAND, payloads)
        _check_counts(result)
        marker = _marker()
        hand = msgspec.structs.replace(detected, header=marker)
        answered = gestures.expect(lambda g: g.header.capture_time == marker.capture_time)
        pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.HAND))
        _until(answered, lambda: pub.put(encode(hand)), 20,
               f"gesture does not answer a valid hand after the fuzz:\n{proc.output[-3000:]}")
        assert not gestures.undecodable, gestures.undecodable[:3]
        for g in gestures.got:  # whatever came in, what goes out is a well-formed verdict
            assert 0.0 <= g.confidence <= 1.0 and math.isfinite(g.confidence)
    assert proc.proc.poll() is None


def _arbiter_limits() -> Setpoint:
    from services.arbiter.control import ControlMapping
    from services.arbiter.grammar import MAX_SPEED

    m = ControlMapping()  # the arbiter runs with its defaults here
    return Setpoint(forward=m.horizontal_ms * MAX_SPEED, right=m.horizontal_ms * MAX_SPEED,
                    down=m.vertical_ms * MAX_SPEED, yaw_rate=math.radians(m.yaw_rate_dps) * MAX_SPEED)


def _within(sp: Setpoint, lim: Setpoint) -> bool:
    return all(math.isfinite(v) for v in (sp.forward, sp.right, sp.down, sp.yaw_rate)) and (
        abs(sp.forward) <= lim.forward + 1e-6 and abs(sp.right) <= lim.right + 1e-6
        and abs(sp.down) <= lim.down + 1e-6 and abs(sp.yaw_rate) <= lim.yaw_rate + 1e-6)


def test_arbiter_survives_fuzzed_hands_gestures_and_telemetry_and_never_exceeds_its_limits(mesh):
    _require("services.arbiter.main")
    from services.arbiter.grammar import MAX_SPEED, MIN_SPEED

    lim = _arbiter_limits()
    proc = mesh.start("arbiter", timeout=60)
    flying = _fresh(_sample(Telemetry), link=LinkState.CONNECTED, armed=True, airborne=True, mode="GUIDED")
    bases = {
        Stream.TELEMETRY: _fresh(_sample(Telemetry)),
        Stream.HAND: _fresh(_sample(Hand, lambda h: h.detected)),
        Stream.GESTURE: _fresh(_sample(Gesture), label=GestureLabel.FIVE, confidence=0.99,
                               probabilities={GestureLabel.FIVE: 0.99}),
    }
    with mesh.session() as s:
        commands = Watch(s, mesh.cfg.keys.stream(Stream.COMMAND), Command)
        # a vehicle in the air, so that the arbiter's flying rules are live; taken before the fuzz counts start
        telemetry_pub = _matched_publisher(s, mesh.cfg.keys.stream(Stream.TELEMETRY), Telemetry)
        taken = _status(s, mesh, "arbiter").received + 1
        telemetry_pub.put(encode(flying))
        deadline = time.monotonic() + 10
        while _status(s, mesh, "arbiter").received < taken:
            assert time.monotonic() < deadline, "the arbiter never took the telemetry"
        telemetry_pub.undeclare()
        for seed, (stream, base) in enumerate(bases.items(), start=301):
            result = feed(s, mesh, proc, stream, hostile_payloads(base) + fuzz_payloads(base, N, seed=seed))
            _check_counts(result)
        marker = _marker()
        hand = msgspec.structs.replace(bases[Stream.HAND], header=marker)
        answered = commands.expect(lambda c: c.header.capture_time == marker.capture_time)
        pub = s.declare_publisher(mesh.cfg.keys.stream(Stream.HAND))
        _until(answered, lambda: pub.put(encode(hand)), 20,
               f"the arbiter's commands do not follow a valid hand after the fuzz:\n{proc.output[-3000:]}")
        assert proc.proc.poll() is None
        got = list(commands.got)
    assert not commands.undecodable, commands.undecodable[:3]
    # silence on the command key means failure: the steady stream must have gone on through the fuzz
    stamps = sorted(c.header.stamps["arbiter"] for c in got)
    assert len(stamps) > 10, "the arbiter stopped publishing during the fuzz"
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert max(gaps) < 0.3, f"the command stream paused {max(gaps):.2f} s during the fuzz"
    outside = [c for c in got if not _within(c.setpoint, lim)]
    assert not outside, f"{len(outside)} commands outside {lim}: {outside[:3]}"
    assert all(c.source is CommandSource.ARBITER and MIN_SPEED <= c.speed <= MAX_SPEED for c in got)
    assert all(math.isfinite(c.height) and 0 <= c.height <= 100 for c in got)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _trajectory(path: Path, since: float) -> list[dict[str, float]]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    return [{k: float(r[k]) for k in ("time", "vn", "ve", "vd")} for r in rows if r["time"] and float(r["time"]) >= since]


def test_flightlink_survives_fuzzed_commands_and_the_vehicle_stays_within_its_limits(mesh, tmp_path):
    _require("services.flightlink.main")
    _require("services.sim.main")
    max_speed, max_climb = 3.0, 1.0  # flightlink's defaults, passed explicitly below
    port = _free_port()
    traj = tmp_path / "trajectory.csv"
    sim = mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", "--trajectory", str(traj),
                     *sim_args(), timeout=60)
    proc = mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", "--max-speed", str(max_speed),
                      "--max-climb", str(max_climb), timeout=60)
    with mesh.session() as s:
        telemetry = Watch(s, mesh.cfg.keys.stream(Stream.TELEMETRY), Telemetry)
        cmd_pub = _matched_publisher(s, mesh.cfg.keys.publication(Stream.COMMAND, CommandSource.ARBITER), Command)

        # one sender, as the arbiter is: its session, a seq that rises with every publication, the vehicle's epoch
        session, seq = new_session_id(), itertools.count(1)

        def fresh(cmd: Command) -> bytes:
            return encode(msgspec.structs.replace(cmd, header=new_header("fuzz", next(seq)), session=session,
                                                  control_epoch=epoch()))

        def epoch() -> int:
            return telemetry.got[-1].control_epoch if telemetry.got else 0

        def send(action: Action, command_id: int, **kw: object) -> Callable[[], None]:
            def put() -> None:
                cmd_pub.put(fresh(Command(source=CommandSource.ARBITER, action=action, command_id=command_id, **kw)))
            return put

        def outcome(command_id: int) -> Callable[[Message], bool]:
            return lambda t: any(o.command_id == command_id and o.ok for o in t.outcomes)

        connected = telemetry.expect(lambda t: t.link is LinkState.CONNECTED and t.has_position)
        _until(connected, send(Action.NONE, 0), 60, f"flightlink never connected to the sim:\n{proc.output[-3000:]}")
        _until(telemetry.expect(outcome(1)), send(Action.ARM, 1), 60, f"arm refused:\n{proc.output[-3000:]}")
        _until(telemetry.expect(lambda t: t.airborne and t.position_ned[2] < -1.8 and abs(t.velocity_ned[2]) < 0.2),
               send(Action.TAKEOFF, 2, height=2.0), 60, f"no take-off:\n{proc.output[-3000:]}")
        # every fuzzed Command starts from one that demands far more than the limits
        wild = decode(fresh(Command(source=CommandSource.ARBITER,
                                    setpoint=Setpoint(forward=40.0, right=-40.0, down=-20.0, yaw_rate=9.0))), Command)
        fuzz_start = time.time()
        payloads = hostile_payloads(wild) + fuzz_payloads(wild, N, seed=401)
        result = feed(s, mesh, proc, Stream.COMMAND, payloads)
        _check_counts(result)
        # Then long enough for the vehicle to reach any speed it is sent to: the wild demand at the arbiter's rate,
        # each tick followed by one of the fuzzed Commands that decode (huge finite numbers, ints for floats, a
        # missing setpoint, ...), the ones that reach the clamping code.
        # Each goes out with a fresh header of the sender, as a live one would: a repeated header is refused
        # before the clamping code.
        decodable = [decode(p.data, Command) for p in payloads if p.accepted]
        assert decodable
        end = time.monotonic() + 5.0
        i = 0
        while time.monotonic() < end:
            cmd_pub.put(fresh(wild))
            cmd_pub.put(fresh(decodable[i % len(decodable)]))
            i += 1
            time.sleep(0.05)  # a steady 20 Hz stream, as the arbiter sends
        fuzz_end = time.time()
        # still obeys a valid command afterwards: a LAND with a new id gets its outcome
        _until(telemetry.expect(outcome(77)), send(Action.LAND, 77), 20,
               f"flightlink does not execute a valid command after the fuzz:\n{proc.output[-3000:]}")
        assert proc.proc.poll() is None
        seen = [t for t in telemetry.got if fuzz_start <= t.header.capture_time <= fuzz_end + 1.0]
    assert not telemetry.undecodable, telemetry.undecodable[:3]
    assert seen, "no telemetry during the fuzz"
    tolerance = 1.05  # the simulated copter's velocity response may overshoot its demand slightly
    for t in seen:
        vn, ve, vd = t.velocity_ned
        assert math.hypot(vn, ve) <= max_speed * tolerance, f"telemetry {t.velocity_ned} beyond {max_speed} m/s"
        assert abs(vd) <= max_climb * tolerance, f"telemetry {t.velocity_ned} beyond {max_climb} m/s vertical"
    sim.terminate()  # flushes and closes the trajectory
    rows = [r for r in _trajectory(traj, fuzz_start) if r["time"] <= fuzz_end + 1.0]
    assert rows, "the sim wrote no trajectory during the fuzz"
    fastest = max(math.hypot(r["vn"], r["ve"]) for r in rows)
    assert fastest <= max_speed * tolerance, f"the vehicle flew {fastest:.2f} m/s, limit {max_speed}"
    assert max(abs(r["vd"]) for r in rows) <= max_climb * tolerance
    assert fastest >= 0.8 * max_speed, f"the vehicle never flew near its limit ({fastest:.2f} m/s): the check proves nothing"
    print(f"flightlink fuzz: {fuzz_end - fuzz_start:.1f} s, fastest horizontal {fastest:.2f} m/s over {len(rows)} "
          f"trajectory rows, {len(seen)} telemetry messages")


def _sim_armed_since(path: Path) -> float | None:
    """The wall time of the simulated copter's first armed trajectory row, None if it never armed."""
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if r["time"] and r["armed"] == "1"]
    return float(rows[0]["time"]) if rows else None


def test_flightlink_refuses_lying_and_hostile_commands_and_then_obeys_a_valid_one(mesh, tmp_path):
    _require("services.flightlink.main")
    _require("services.sim.main")
    port = _free_port()
    traj = tmp_path / "trajectory.csv"
    sim = mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0", "--trajectory",
                     str(traj), *sim_args(), timeout=60)
    proc = mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}", timeout=60)
    session, seq = new_session_id(), [0]

    def command(action: Action, command_id: int, epoch: int) -> Command:
        seq[0] += 1
        return Command(header=new_header("fuzz", seq[0]), source=CommandSource.ARBITER, session=session,
                       control_epoch=epoch, action=action, command_id=command_id)

    with mesh.session() as s:
        telemetry = Watch(s, mesh.cfg.keys.stream(Stream.TELEMETRY), Telemetry)
        cmd_pub = _matched_publisher(s, mesh.cfg.keys.publication(Stream.COMMAND, CommandSource.ARBITER), Command)
        connected = telemetry.expect(lambda t: t.link is LinkState.CONNECTED and t.has_position)
        _until(connected, lambda: cmd_pub.put(encode(command(Action.NONE, 0, 0))), 60,
               f"flightlink never connected to the sim:\n{proc.output[-3000:]}")
        epoch = telemetry.got[-1].control_epoch  # the epoch the operator would consent to now
        now = time.time()
        lying = []
        for i, header in enumerate([
            Header(seq=1, capture_time=now + 86400, stamps={"arbiter": now + 86400}),  # a clock a day ahead
            Header(seq=1, capture_time=now + 5, stamps={"arbiter": now + 5}),
            Header(),  # no time at all: nothing downstream could tell it is stale
        ]):
            arm = Command(header=header, source=CommandSource.ARBITER, session=new_session_id(), control_epoch=epoch,
                          action=Action.ARM, command_id=100 + i)
            lying.append(Fuzzed(Mutation.FUTURE_TIME if header.capture_time else Mutation.ZERO_TIME, encode(arm),
                                False, f"ARM dated {header.capture_time - now:+.0f} s"))
        payloads = lying + hostile_payloads(command(Action.ARM, 200, epoch))
        assert not any(p.accepted for p in payloads)
        result = feed(s, mesh, proc, Stream.COMMAND, payloads)
        _check_counts(result)
        assert result["after"].state.value == "running"
        # what the vehicle does next can only come from this valid ARM
        armed_asked = time.time()
        cid = 300
        _until(telemetry.expect(lambda t: any(o.command_id == cid and o.ok for o in t.outcomes)),
               lambda: cmd_pub.put(encode(command(Action.ARM, cid, epoch))), 60,
               f"flightlink does not obey a valid ARM after the hostile commands:\n{proc.output[-3000:]}")
        sim_status = _status(s, mesh, "sim")
        assert sim_status.details["armed"] is True, sim_status.details
        executed = {o.command_id for t in telemetry.got for o in t.outcomes}
        status = _status(s, mesh, "flightlink")
    assert executed.isdisjoint({100, 101, 102, 200}), executed
    assert status.state.value == "running" and status.rejected >= len(payloads)
    sim.terminate()  # flushes the trajectory
    first_armed = _sim_armed_since(traj)
    assert first_armed is not None and first_armed >= armed_asked - 0.01, (first_armed, armed_asked)
