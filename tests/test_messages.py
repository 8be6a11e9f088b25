"""Message structs: round trips, validation, versioning, schemas."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.keys import STREAMS, Keys, Stream, payload_for_key, stream_of, wrong_sender
from common.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Action,
    Array,
    Command,
    CommandSource,
    Frame,
    Gesture,
    Hand,
    MessageError,
    SchemaVersionError,
    Setpoint,
    Telemetry,
    decode,
    encode,
    new_header,
    to_builtins,
)
from tests.samples import samples
from tools.schemas import render_schemas

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg):
    data = encode(msg)
    back = decode(data, type(msg))
    assert back == msg
    assert encode(back) == data


def test_every_type_has_a_sample():
    assert {type(m) for m in samples()} == set(MESSAGE_TYPES)


def test_payload_is_a_plain_msgpack_map_readable_without_our_structs():
    hand = next(m for m in samples() if isinstance(m, Hand) and m.detected)
    plain = msgspec.msgpack.decode(encode(hand))
    assert plain["header"]["version"] == SCHEMA_VERSION
    assert plain["handedness"] == "right"
    px = np.frombuffer(plain["landmarks_px"]["data"], dtype=plain["landmarks_px"]["dtype"]).reshape(plain["landmarks_px"]["shape"])
    assert np.array_equal(px, hand.landmarks_px.numpy())


def test_arrays_are_raw_little_endian_bytes():
    a = Array.of(np.array([[1.5, -2.0]], dtype=">f4"))  # big-endian input is converted
    assert a.dtype == "<f4" and a.shape == [1, 2]
    assert a.data == np.array([[1.5, -2.0]], dtype="<f4").tobytes()
    assert Array.of(np.zeros((2, 2), np.uint16)).dtype == "<u2"


def _mutate(msg, **fields):
    plain = msgspec.msgpack.decode(encode(msg))
    for k, v in fields.items():
        cur = plain
        *path, last = k.split("__")
        for p in path:
            cur = cur[int(p)] if isinstance(cur, list) else cur[p]
        cur[last] = v
    return msgspec.msgpack.encode(plain)


def test_unknown_schema_version_is_a_typed_error():
    g = next(m for m in samples() if isinstance(m, Gesture))
    with pytest.raises(SchemaVersionError, match="schema version 99"):
        decode(_mutate(g, header__version=99), Gesture)
    with pytest.raises(SchemaVersionError):
        decode(msgspec.msgpack.encode({"label": "five", "confidence": 1.0}), Gesture)


@pytest.mark.parametrize(
    "cls, fields, match",
    [
        (Gesture, {"label": "six"}, "label"),
        (Gesture, {"confidence": "high"}, "confidence"),
        (Gesture, {"confidence": 1.5}, "confidence"),
        (Hand, {"landmarks_px__shape": [20, 2]}, "bytes"),
        (Hand, {"landmarks_px__dtype": "<i8"}, "dtype"),
        (Hand, {"score": math.nan}, "score"),
        (Command, {"setpoint__forward": math.inf}, "setpoint.forward"),
        (Command, {"source": "somebody"}, "source"),
        (Frame, {"width": 65}, "color"),
        (Frame, {"depth_scale": math.nan}, "depth_scale"),
        (Gesture, {"header__capture_time": math.inf}, "capture_time"),
        (Gesture, {"header__stamps": {"capture": -1.0}}, "stamps"),
        (Hand, {"landmarks_px__data": np.full((21, 2), np.nan, np.float32).tobytes()}, "finite"),
    ],
)
def test_invalid_payloads_are_rejected_with_a_reason(cls, fields, match):
    msg = next(m for m in samples() if isinstance(m, cls))
    with pytest.raises(MessageError, match=match):
        decode(_mutate(msg, **fields), cls)


@pytest.mark.parametrize("junk", [b"", b"\xc1", b"\x93\x01\x02\x03", b"hello", bytes(range(256))])
def test_garbage_is_a_message_error(junk):
    for cls in MESSAGE_TYPES:
        with pytest.raises(MessageError):
            decode(junk, cls)


def test_a_payload_of_another_type_is_rejected():
    hand = next(m for m in samples() if isinstance(m, Hand) and m.detected)
    with pytest.raises(MessageError):
        decode(encode(hand), Command)


def test_derived_header_keeps_capture_time_and_adds_the_stage():
    h = samples()[0].header
    d = h.stamped("gesture", seq=42, now=h.capture_time + 0.5)
    assert d.capture_time == h.capture_time and d.seq == 42
    assert d.stamps == {**h.stamps, "gesture": h.capture_time + 0.5}
    assert "gesture" not in h.stamps  # the original is untouched


def test_setpoint_rejects_nan_at_construction():
    with pytest.raises(ValueError):
        Setpoint(forward=math.nan)
    cmd = Command(source=CommandSource.CONSOLE)
    assert cmd.setpoint.is_zero()


def test_json_view_summarises_big_arrays():
    frame = samples()[0]
    view = to_builtins(frame)
    assert view["header"]["capture_time"] == frame.header.capture_time
    assert view["color"] == {"shape": [48, 64, 3], "dtype": "|u1", "bytes": 48 * 64 * 3}
    hand = to_builtins(samples()[2])
    assert len(hand["landmarks_px"]) == 21 and len(hand["landmarks_px"][0]) == 2


def test_keys_and_qos_follow_the_architecture():
    keys = Keys("drone7")
    assert keys.stream(Stream.HAND) == "omnirace/drone7/hand"
    assert keys.alive("arbiter") == "omnirace/drone7/alive/arbiter"
    assert keys.status("flightlink") == "omnirace/drone7/status/flightlink"
    for s in (Stream.FRAME, Stream.HAND, Stream.GESTURE, Stream.TELEMETRY):
        assert STREAMS[s].qos.latest_only and STREAMS[s].qos.congestion == "drop"
    cmd = STREAMS[Stream.COMMAND].qos
    assert cmd.reliable and cmd.congestion == "block" and not cmd.latest_only
    assert keys.stream(Stream.COMMAND) == "omnirace/drone7/command/*"  # every source's key
    assert keys.publication(Stream.COMMAND, "console") == "omnirace/drone7/command/console"
    assert payload_for_key("omnirace/x/command/arbiter") is Command
    assert payload_for_key("omnirace/x/command") is None  # not a key any Command is published on
    assert payload_for_key("omnirace/x/nothing") is None
    with pytest.raises(ValueError):
        Keys("bad/vehicle")
    with pytest.raises(ValueError):
        Keys("*")


def test_schemas_directory_is_up_to_date():
    files = render_schemas()
    on_disk = {p.name: p.read_text() for p in (REPO / "schemas").iterdir()}
    stale = [n for n in files if on_disk.get(n) != files[n]]
    assert not stale, f"schemas/ is out of date for {stale}: run `omnirace schemas --write`"
    assert set(on_disk) == set(files), f"files in schemas/ not generated from the structs: {set(on_disk) - set(files)}"


def test_a_command_is_believed_only_on_the_key_of_the_source_it_claims():
    keys = Keys("d3")
    console = Command(header=new_header("console", 1), source=CommandSource.CONSOLE, action=Action.LAND)
    assert keys.key_for(console) == "omnirace/d3/command/console"
    assert wrong_sender("omnirace/d3/command/console", console) == ""
    assert "'console'" in wrong_sender("omnirace/d3/command/arbiter", console)  # the arbiter posing as the console
    assert wrong_sender("omnirace/d3/hand", Hand(header=new_header("t", 1), detected=False)) == ""  # one key for every sender
    assert stream_of("omnirace/d3/command/arbiter") is Stream.COMMAND
    assert stream_of("omnirace/d3/command") is None and stream_of("omnirace/d3/command/*") is None
    with pytest.raises(ValueError):
        keys.publication(Stream.COMMAND)  # a per-source stream has no key without its source


def test_user_key_expressions_resolve_relative_to_the_vehicle():
    keys = Keys("d2")
    assert keys.resolve("hand") == "omnirace/d2/hand"
    assert keys.resolve("**") == "omnirace/d2/**"
    assert keys.resolve("omnirace/*/command") == "omnirace/*/command"
    assert keys.resolve("command") == "omnirace/d2/command/*"  # `spy command`, `record command`: every source
    assert keys.retarget("omnirace/d1/status/arbiter") == "omnirace/d2/status/arbiter"
    assert keys.retarget("other/d1/x") == "other/d1/x"


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.SCHEMA)
@pytest.mark.parametrize("depth", [1000, 100_000])
def test_deeply_nested_payloads_are_a_message_error(cls, depth):
    # a 1 kB map whose unknown field holds nested one-element arrays: msgspec recurses to skip it
    deep = b"\x81\xa3zzz" + b"\x91" * depth + b"\xc0"
    with pytest.raises(MessageError):
        decode(deep, cls)
    inside_header = b"\x81\xa6header\x81\xa3zzz" + b"\x91" * depth + b"\xc0"
    with pytest.raises(MessageError):
        decode(inside_header, cls)


def test_a_payload_longer_than_its_type_allows_is_refused_before_parsing():
    with pytest.raises(MessageError, match="exceeds"):
        decode(b"\x00" * (2 * 1024 * 1024), Command)


@pytest.mark.parametrize(
    "cls, fields, match",
    [
        (Telemetry, dict(position_ned=[math.nan, 0.0, 0.0]), "position_ned"),
        (Telemetry, dict(position_ned=[0.0, 0.0, math.inf]), "position_ned"),
        (Telemetry, dict(position_ned=[0.0, 0.0]), "position_ned"),
        (Telemetry, dict(velocity_ned=[0.0, -math.inf, 0.0]), "velocity_ned"),
        (Telemetry, dict(attitude=[math.nan, 0.0, 0.0]), "attitude"),
        (Telemetry, dict(battery_voltage=math.nan), "battery_voltage"),
        (Telemetry, dict(heartbeat_age=math.inf), "heartbeat_age"),
        (Telemetry, dict(status_text="x" * 5_000_000), "exceeds|status_text"),
        (Telemetry, dict(mode="x" * 10_000), "mode"),
        (Telemetry, dict(control_epoch=-1), "control_epoch"),
        (Telemetry, dict(outcomes__0__command_id=-5), "command_id"),
        (Command, dict(command_id=-1), "command_id"),
        (Command, dict(session=-1), "session"),
        (Command, dict(control_epoch=-3), "control_epoch"),
        (Command, dict(speed=-1_000_000), "speed"),
        (Command, dict(speed=1_000_000), "speed"),
        (Command, dict(setpoint__yaw_rate=math.nan), "yaw_rate"),
        (Command, dict(setpoint__down=1e300), "down"),
        (Command, dict(note="n" * 100_000), "note"),
    ],
)
def test_commands_and_telemetry_are_bounded(cls, fields, match):
    msg = next(m for m in samples() if isinstance(m, cls))
    data = _mutate(msg, **fields)
    with pytest.raises(MessageError, match=match):
        decode(data, cls)


def test_frames_bigger_than_any_camera_are_refused():
    frame = next(m for m in samples() if isinstance(m, Frame) and m.jpeg is not None)
    with pytest.raises(MessageError, match="width"):
        decode(_mutate(frame, width=16000, height=16000), Frame)


def test_the_generated_schema_states_the_bounds():
    command = msgspec.json.schema(Command)["$defs"]
    assert command["Command"]["properties"]["speed"]["minimum"] >= 1
    assert command["Command"]["properties"]["speed"]["maximum"] <= 10
    assert command["Command"]["properties"]["command_id"]["minimum"] == 0
    assert command["Command"]["properties"]["note"]["maxLength"] <= 4096
    assert "maximum" in command["Setpoint"]["properties"]["forward"]
    header = command["Header"]["properties"]
    assert header["capture_time"]["minimum"] == 0 and "exclusiveMaximum" in header["capture_time"]
    telemetry = msgspec.json.schema(Telemetry)["$defs"]["Telemetry"]["properties"]
    assert telemetry["position_ned"]["minItems"] == telemetry["position_ned"]["maxItems"] == 3
    assert "maximum" in telemetry["position_ned"]["items"]
