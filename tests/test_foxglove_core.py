"""The Foxglove relay's core: each of our messages as Foxglove's message types, decoded with the schemas the SDK
ships, and checked against what the message says (frames of reference, scaling, the track, the JSON channels)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="needs the Foxglove SDK: omnirace[foxglove]")

from common.geometry import quaternion_to_matrix
from common.messages import (
    Action,
    Array,
    ColorFormat,
    Command,
    CommandSource,
    Frame,
    Gesture,
    GestureLabel,
    Hand,
    Handedness,
    Header,
    Intrinsics,
    LinkState,
    PalmPose,
    Setpoint,
    Telemetry,
)
from common.track import Gate
from services.foxglove.core import (
    ARBITER_SCHEMA,
    DEMAND_SCHEMA,
    HEALTH_SCHEMA,
    JSON_SCHEMAS,
    VEHICLE_SCHEMA,
    Origin,
    Relay,
    Topic,
    command_topic,
)
from tests.foxglove_support import fastjsonschema, parse, seconds, validate_json

T0 = 1_700_000_000.25
# MediaPipe's hand connections, written out here on their own (not taken from the code under test)
MEDIAPIPE_BONES = {(0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11),
                   (11, 12), (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20)}


def head(t: float = T0, seq: int = 1) -> Header:
    return Header(seq=seq, capture_time=t, stamps={"capture": t})


def hand(t: float = T0, w: int = 640, h: int = 480, pose: PalmPose | None = None) -> Hand:
    px = np.stack([np.linspace(100, 500, 21), np.linspace(50, 400, 21)], axis=1).astype(np.float32)
    return Hand(header=head(t), detected=True, handedness=Handedness.RIGHT, score=0.9, image_width=w, image_height=h,
                landmarks_px=Array.of(px), pose=pose)


def tele(t: float, ned=(1.0, 2.0, -2.0), att=(0.0, 0.0, 0.0), has_position: bool = True) -> Telemetry:
    return Telemetry(header=head(t), link=LinkState.CONNECTED, armed=True, mode="GUIDED", airborne=True,
                     has_position=has_position, position_ned=list(ned), velocity_ned=[0.5, -0.25, -0.1],
                     attitude=list(att), battery_voltage=12.4, battery_remaining=80, heartbeat_age=0.1,
                     control_epoch=2**61 + 12345, following="arbiter")


def by_topic(outputs):
    return {topic: msg for topic, msg in outputs}


def rotation(q) -> np.ndarray:
    return quaternion_to_matrix(np.array([q.w, q.x, q.y, q.z]))


def test_an_image_is_the_frames_jpeg_at_its_capture_time_with_scaled_calibration():
    relay = Relay(image_width=320)
    frame = Frame(header=head(), source="test", width=640, height=480, color_format=ColorFormat.JPEG,
                  jpeg=b"\xff\xd8 not decoded here",
                  intrinsics=Intrinsics(width=640, height=480, fx=600.0, fy=610.0, cx=320.0, cy=240.0))
    out = by_topic(relay.image(frame, b"\xff\xd8 small", 320, 240))
    img = parse(out[Topic.IMAGE])
    assert img.format == "jpeg" and img.frame_id == "camera" and img.data == b"\xff\xd8 small"
    assert seconds(img.timestamp) == pytest.approx(T0, abs=1e-6)
    cal = parse(out[Topic.CALIBRATION])
    assert (cal.width, cal.height) == (320, 240)
    assert list(cal.K) == pytest.approx([300.0, 0, 160.0, 0, 305.0, 120.0, 0, 0, 1])


def test_hand_annotations_land_on_the_landmarks_of_the_downscaled_image():
    relay = Relay(image_width=320)  # a 640x480 frame becomes 320x240: every pixel coordinate halves
    h = hand()
    ann = parse(by_topic(relay.hand(h, 0.0))[Topic.HAND])
    assert seconds(ann.timestamp) == pytest.approx(T0, abs=1e-6)
    kinds = {p.type: p for p in ann.points}
    points = kinds[1]  # POINTS
    got = np.array([[p.x, p.y] for p in points.points])
    np.testing.assert_allclose(got, h.landmarks_px.numpy() / 2, atol=1e-4)
    bones = kinds[4]  # LINE_LIST: pairs of points
    ends = np.array([[p.x, p.y] for p in bones.points]).reshape(-1, 2, 2)
    index = {tuple(np.round(v, 3)): i for i, v in enumerate(got)}
    pairs = {tuple(sorted((index[tuple(np.round(a, 3))], index[tuple(np.round(b, 3))]))) for a, b in ends}
    assert pairs == MEDIAPIPE_BONES


def test_no_hand_clears_the_annotations_and_gives_no_palm():
    relay = Relay()
    out = by_topic(relay.hand(Hand(header=head(), detected=False), 0.0))
    assert set(out) == {Topic.HAND}
    ann = parse(out[Topic.HAND])
    assert len(ann.points) == 0 and len(ann.texts) == 0


def test_the_palm_transform_is_the_palm_pose_in_the_camera_frame():
    pose = PalmPose(valid=True, quaternion=[0.5, 0.5, 0.5, 0.5], roll=0.1, pitch=0.2, yaw=0.3,
                    position=[0.01, -0.02, 0.45])
    tf = parse(by_topic(Relay().hand(hand(pose=pose), 0.0))[Topic.PALM]).transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("camera", "palm")
    assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx([0.01, -0.02, 0.45])
    assert [tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z] == pytest.approx([0.5, 0.5, 0.5, 0.5])
    invalid = PalmPose(valid=False, reason="no depth at wrist")
    assert Topic.PALM not in by_topic(Relay().hand(hand(pose=invalid), 0.0))


def test_the_gesture_is_text_over_the_image():
    g = Gesture(header=head(), label=GestureLabel.THUMBS_UP, confidence=0.875, handedness=Handedness.LEFT)
    text = parse(by_topic(Relay().gesture(g, 0.0))[Topic.GESTURE]).texts[0]
    assert text.text == "thumbs_up 0.88 (left)"
    gone = Gesture(header=head(), label=GestureLabel.NONE, confidence=1.0, hand_detected=False)
    assert parse(by_topic(Relay().gesture(gone, 0.0))[Topic.GESTURE]).texts[0].text == "no hand"


def test_the_vehicle_transform_is_telemetry_in_east_north_up():
    relay = Relay()
    tf = parse(by_topic(relay.telemetry(tele(T0, ned=(1.0, 2.0, -3.0)), 0.0))[Topic.VEHICLE_TF]).transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
    assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx([2.0, 1.0, 3.0])  # E, N, up
    assert seconds(tf.timestamp) == pytest.approx(T0, abs=1e-6)
    r = rotation(tf.rotation)
    # heading north, level: forward is north, left is west, up is up
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(r @ [0, 1, 0], [-1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, 1], atol=1e-9)
    # heading east: forward is east
    r = rotation(parse(by_topic(relay.telemetry(tele(T0, att=(0, 0, math.pi / 2)), 0.0))[Topic.VEHICLE_TF])
                 .transforms[0].rotation)
    np.testing.assert_allclose(r @ [1, 0, 0], [1, 0, 0], atol=1e-9)
    # nose up 20 degrees heading north: forward climbs; rolled right 30 degrees: the left wing rises
    r = rotation(parse(by_topic(relay.telemetry(tele(T0, att=(0, math.radians(20), 0)), 0.0))[Topic.VEHICLE_TF])
                 .transforms[0].rotation)
    assert (r @ [1, 0, 0])[2] == pytest.approx(math.sin(math.radians(20)))
    r = rotation(parse(by_topic(relay.telemetry(tele(T0, att=(math.radians(30), 0, 0)), 0.0))[Topic.VEHICLE_TF])
                 .transforms[0].rotation)
    assert (r @ [0, 1, 0])[2] == pytest.approx(math.sin(math.radians(30)))


def test_without_a_position_only_the_state_goes_out():
    out = by_topic(Relay(origin=Origin(47.0, 8.0, 400.0)).telemetry(tele(T0, has_position=False), 0.0))
    assert set(out) == {Topic.VEHICLE}


def test_the_path_grows_by_step_and_goes_out_when_due():
    relay = Relay(path_step_m=0.5, path_period_s=1.0)
    for i, north in enumerate([0.0, 0.1, 0.2, 0.6, 1.2, 1.3]):
        relay.telemetry(tele(T0 + i, ned=(north, 0.0, -2.0)), i * 0.1)
    first = by_topic(relay.tick(0.6))
    path = parse(first[Topic.PATH])
    assert path.frame_id == "world"
    # a pose at 0, at 0.6 (0.6 m on) and at 1.2 (0.6 m on); 0.1, 0.2 and 1.3 are closer than the step
    assert [p.position.y for p in path.poses] == pytest.approx([0.0, 0.6, 1.2])
    assert all(p.position.z == pytest.approx(2.0) for p in path.poses)
    relay.telemetry(tele(T0 + 9, ned=(3.0, 0.0, -2.0)), 0.9)
    assert Topic.PATH not in by_topic(relay.tick(1.0))  # changed, but 0.4 s after the last one
    assert len(parse(by_topic(relay.tick(1.6))[Topic.PATH]).poses) == 4
    relay.telemetry(tele(T0 + 10, ned=(4.0, 0.0, -2.0)), 1.7)
    assert Topic.PATH not in by_topic(relay.tick(1.8))
    last = by_topic(relay.finish(1.8))  # the end of an export: nothing is held back
    assert len(parse(last[Topic.PATH]).poses) == 5 and Topic.HEALTH in last
    assert Topic.PATH not in by_topic(relay.tick(5.0))  # due, but nothing new


def test_a_location_fix_is_the_local_position_from_the_home():
    relay = Relay(origin=Origin(47.0, 8.0, 400.0))
    fix = parse(by_topic(relay.telemetry(tele(T0, ned=(1000.0, 0.0, -5.0)), 0.0))[Topic.FIX])
    # 1 km north on the WGS-84 equatorial radius: 0.0089832 degrees of latitude
    assert fix.latitude == pytest.approx(47.0089832, abs=1e-6)
    assert fix.longitude == pytest.approx(8.0, abs=1e-9)
    assert fix.altitude == pytest.approx(405.0)
    east = parse(by_topic(relay.telemetry(tele(T0, ned=(0.0, 1000.0, 0.0)), 0.0))[Topic.FIX])
    assert east.longitude == pytest.approx(8.0 + 0.0089832 / math.cos(math.radians(47.0)), abs=1e-6)
    with pytest.raises(ValueError):
        Origin.parse("91,0,0")
    with pytest.raises(ValueError):
        Origin.parse("47,8")


def test_the_track_is_each_gate_outlined_and_numbered_in_world():
    gates = [Gate((10.0, 0.0, -2.0), 0.0, 2.0, 1.0), Gate((20.0, 5.0, -3.0), 90.0, 3.0, 2.0)]
    scene = parse(by_topic(Relay(gates=gates).tick(0.0))[Topic.TRACK])
    assert [e.id for e in scene.entities] == ["gate-1", "gate-2"]
    assert [e.texts[0].text for e in scene.entities] == ["1", "2"]
    first = scene.entities[0]
    assert first.frame_id == "world"
    corners = {(round(p.x, 6), round(p.y, 6), round(p.z, 6)) for p in first.lines[0].points}
    # flown through northwards, 2 m wide across (east-west) and 1 m high, its centre 2 m up
    assert corners == {(-1.0, 10.0, 1.5), (1.0, 10.0, 1.5), (1.0, 10.0, 2.5), (-1.0, 10.0, 2.5)}
    second = {(round(p.x, 6), round(p.y, 6), round(p.z, 6)) for p in scene.entities[1].lines[0].points}
    # flown through eastwards: 3 m wide north-south
    assert second == {(5.0, 18.5, 2.0), (5.0, 21.5, 2.0), (5.0, 21.5, 4.0), (5.0, 18.5, 4.0)}
    assert first.texts[0].pose.position.z > 2.5  # the number above the opening


def test_json_channels_hold_to_their_schemas():
    for schema in JSON_SCHEMAS.values():
        fastjsonschema.compile(schema)  # each is a JSON Schema in its own right
    relay = Relay(services=["capture", "arbiter"])
    cmd = Command(header=head(), source=CommandSource.ARBITER, action=Action.TAKEOFF, command_id=3,
                  setpoint=Setpoint(forward=1.5, right=-0.5, down=0.25, yaw_rate=0.125), speed=3, state="control",
                  note="fly", control_epoch=2**62 - 1)
    out = by_topic(relay.command(cmd, 10.0))
    d = out[command_topic(CommandSource.ARBITER)]
    validate_json(DEMAND_SCHEMA, d)
    assert d["setpoint"] == {"forward": 1.5, "right": -0.5, "down": 0.25, "yaw_rate": 0.125}
    assert d["control_epoch"] == str(2**62 - 1)  # a JavaScript number would round it
    validate_json(ARBITER_SCHEMA, out[Topic.ARBITER])
    relay.command(Command(header=head(), source=CommandSource.ARBITER, state="control"), 11.5)
    later = by_topic(relay.command(Command(header=head(), source=CommandSource.ARBITER, state="flying"), 12.0))
    assert later[Topic.ARBITER]["changes"] == 1 and later[Topic.ARBITER]["since_s"] == 0.0
    console = by_topic(relay.command(Command(header=head(), source=CommandSource.CONSOLE, action=Action.LAND), 12.0))
    assert Topic.ARBITER not in console and command_topic(CommandSource.CONSOLE) in console
    state = by_topic(relay.telemetry(tele(T0, ned=(1.0, 2.0, -3.0)), 12.0))[Topic.VEHICLE]
    validate_json(VEHICLE_SCHEMA, state)
    assert state["altitude_m"] == 3.0 and state["velocity"] == {"north": 0.5, "east": -0.25, "down": -0.1}
    with pytest.raises(Exception):  # noqa: B017 - the schema refuses what it does not describe
        validate_json(VEHICLE_SCHEMA, {**state, "extra": 1})


def test_health_is_each_streams_rate_and_age_and_each_services_liveliness():
    relay = Relay(services=["capture", "arbiter"])
    for i in range(10):
        relay.hand(Hand(header=head(T0 + i * 0.1), detected=False), i * 0.1)
    relay.alive("capture", True)
    relay.alive("arbiter", True)
    relay.alive("arbiter", False)
    health = by_topic(relay.tick(1.0))[Topic.HEALTH]
    validate_json(HEALTH_SCHEMA, health)
    assert health["streams"]["hand"] == {"hz": 5.0, "age_s": pytest.approx(0.1)}  # 10 in the 2 s window
    assert health["streams"]["frame"] == {"hz": 0.0, "age_s": -1.0}
    assert health["services"] == {"capture": "alive", "arbiter": "gone"}
    assert Topic.HEALTH not in by_topic(relay.tick(1.5))  # once a second
    assert by_topic(relay.tick(4.0))[Topic.HEALTH]["streams"]["hand"]["hz"] == 0.0  # the window moved on


def test_images_keep_their_aspect_when_downscaled():
    from common.imaging import fit_width

    assert fit_width(640, 480, 320) == (320, 240)
    assert fit_width(333, 100, 100) == (100, 30)
    assert fit_width(200, 120, 320) == (200, 120)  # narrower than asked: as it is
    assert fit_width(1280, 720, 0) == (1280, 720)  # 0: as captured


def test_images_are_paced_to_their_rate_despite_the_frames_jitter():
    from services.foxglove.core import ImagePacer

    pacer = ImagePacer(15.0)
    jitter = [0.004, -0.005, 0.003, -0.002, 0.005, 0.0]
    frames = [i / 30 + jitter[i % len(jitter)] for i in range(300)]  # 10 s at 30 fps
    taken = [t for t in frames if pacer.take(t)]
    assert len(taken) == 150  # every other frame, though some come a little early
    assert all(b - a > 1 / 30 for a, b in zip(taken, taken[1:], strict=False))
    assert pacer.take(100.0) and not pacer.take(100.01)  # after an idle spell: one, not a burst
    assert all(ImagePacer(0.0).take(t) for t in frames)  # 0: every frame
