"""`omnirace export RUN.mcap --foxglove OUT.mcap`, run as a user runs it, on a recording written by the recorder's
own writer: every Foxglove channel of the output decoded with the `mcap` library and checked against the schema
the Foxglove SDK ships (JSON channels against their JSON Schema); the images decode to the frames' size and
picture, the annotations land on the landmarks, the transforms are the telemetry's; the recorded channels are
still there for `omnirace replay`, byte for byte."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="needs the Foxglove SDK: omnirace[foxglove]")
cv2 = pytest.importorskip("cv2", reason="the test's frames are raw images, re-encoded with OpenCV (omnirace[vision])")

from common.keys import Keys, Stream  # noqa: E402
from common.messages import (  # noqa: E402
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
    encode,
)
from common.record import Recorded, Recorder, read  # noqa: E402
from common.track import load_track  # noqa: E402
from services.foxglove.core import Topic, command_topic  # noqa: E402
from tests.foxglove_support import read_foxglove, seconds  # noqa: E402
from tests.support import REPO  # noqa: E402

KEYS = Keys("fx")
T0 = 1_760_000_000.0
W, H = 160, 120
FPS = 30


def picture(i: int) -> np.ndarray:
    """A frame with something to recognise: a gradient and a white square that moves."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, W, dtype=np.uint8)[None, :]
    img[..., 2] = np.linspace(255, 0, H, dtype=np.uint8)[:, None]
    x = 10 + 3 * i
    img[40:80, x:x + 40] = 255
    return img


def landmarks(i: int) -> np.ndarray:
    return np.stack([np.linspace(20, 140, 21) + i, np.linspace(10, 110, 21)], axis=1).astype(np.float32)


def flight(path, seconds_: float = 2.0) -> dict:
    """A short flight, recorded: frames, hands and gestures at 30 Hz, commands at 20 Hz, telemetry at 10 Hz."""
    rec = Recorder(path)
    sent: dict = {"frames": [], "hands": [], "tele": []}
    events = []
    n = int(seconds_ * FPS)
    for i in range(n):
        t = T0 + i / FPS
        h = Header(seq=i + 1, capture_time=t, stamps={"capture": t})
        frame = Frame(header=h, source="test", width=W, height=H, color_format=ColorFormat.BGR8,
                      color=Array.of(picture(i)),
                      intrinsics=Intrinsics(width=W, height=H, fx=150.0, fy=150.0, cx=80.0, cy=60.0))
        pose = PalmPose(valid=True, quaternion=[1.0, 0.0, 0.0, 0.0], position=[0.0, 0.01 * i, 0.4])
        hand = Hand(header=h, detected=True, handedness=Handedness.RIGHT, score=0.9, image_width=W, image_height=H,
                    landmarks_px=Array.of(landmarks(i)), pose=pose)
        gesture = Gesture(header=h, label=GestureLabel.FIVE, confidence=0.95, handedness=Handedness.RIGHT)
        events += [(t + 0.002, Stream.FRAME, frame), (t + 0.010, Stream.HAND, hand),
                   (t + 0.011, Stream.GESTURE, gesture)]
        sent["frames"].append(frame)
        sent["hands"].append(hand)
    for i in range(int(seconds_ * 20)):
        t = T0 + i / 20
        cmd = Command(header=Header(seq=i + 1, capture_time=t, stamps={"arbiter": t}), source=CommandSource.ARBITER,
                      session=7, action=Action.NONE, setpoint=Setpoint(forward=0.5 + 0.01 * i), speed=2,
                      state="control" if i >= 10 else "flying", note="fly")
        events.append((t + 0.003, Stream.COMMAND, cmd))
    for i in range(int(seconds_ * 10)):
        t = T0 + i / 10
        tele = Telemetry(header=Header(seq=i + 1, capture_time=t, stamps={"flightlink": t}), link=LinkState.CONNECTED,
                         armed=True, mode="GUIDED", airborne=True, has_position=True,
                         position_ned=[0.2 * i, 0.05 * i, -2.0 - 0.01 * i], velocity_ned=[2.0, 0.5, -0.1],
                         attitude=[0.0, -0.1, 0.2])
        events.append((t + 0.004, Stream.TELEMETRY, tele))
        sent["tele"].append(tele)
    events.sort(key=lambda e: e[0])
    for t, stream, msg in events:
        sender = CommandSource.ARBITER if stream is Stream.COMMAND else ""
        rec.write(Recorded(KEYS.publication(stream, sender), msg.SCHEMA, encode(msg), int(t * 1e9)))
    # a payload that is no valid message: a recording keeps it, and so does the export's copy
    rec.write(Recorded(KEYS.publication(Stream.HAND), "Hand", b"\x81\xa3bad\xc0", int((T0 + seconds_) * 1e9)))
    rec.close()
    return sent


def export(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", "export", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    sent = flight(d / "run.mcap")
    out = d / "run.foxglove.mcap"
    done = export(str(d / "run.mcap"), "--foxglove", str(out), "--track", "short", "--image-width", "80")
    assert done.returncode == 0, done.stderr
    return d, sent, out, done


def test_every_channel_holds_to_foxglove_schemas(exported):
    _d, sent, out, done = exported
    channels, _raw = read_foxglove(out)  # each message checked against its schema as it is read
    expected = {Topic.IMAGE, Topic.CALIBRATION, Topic.HAND, Topic.GESTURE, Topic.PALM, Topic.VEHICLE_TF, Topic.PATH,
                Topic.VEHICLE, Topic.TRACK, Topic.ARBITER, Topic.HEALTH, command_topic(CommandSource.ARBITER)}
    assert expected <= set(channels), sorted(set(expected) - set(channels))
    assert Topic.FIX not in channels  # no --origin: no map position
    schema_of = {t: v[0].schema_name for t, v in channels.items()}
    assert schema_of[Topic.IMAGE] == "foxglove.CompressedImage"
    assert schema_of[Topic.HAND] == schema_of[Topic.GESTURE] == "foxglove.ImageAnnotations"
    assert schema_of[Topic.PALM] == schema_of[Topic.VEHICLE_TF] == "foxglove.FrameTransforms"
    assert schema_of[Topic.PATH] == "foxglove.PosesInFrame"
    assert schema_of[Topic.TRACK] == "foxglove.SceneUpdate"
    assert f"wrote {out}" in done.stdout and "1 not valid messages" in done.stdout


def test_images_decode_to_the_frames_size_and_picture(exported):
    _d, sent, out, _done = exported
    images = read_foxglove(out)[0][Topic.IMAGE]
    assert len(images) == len(sent["frames"])
    by_time = {round(f.header.capture_time, 6): f for f in sent["frames"]}
    for logged in images:
        img = logged.message
        assert img.format == "jpeg" and img.frame_id == "camera"
        frame = by_time[round(seconds(img.timestamp), 6)]
        got = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        assert got.shape == (H // 2, W // 2, 3)  # --image-width 80: half the frame, aspect kept
        want = cv2.resize(frame.color.numpy(), (W // 2, H // 2), interpolation=cv2.INTER_AREA)
        assert np.abs(got.astype(int) - want.astype(int)).mean() < 4.0  # JPEG's loss, not another picture
        assert logged.log_time_ns == int((frame.header.capture_time + 0.002) * 1e9)  # the recorded receive time


def test_annotations_land_on_the_landmarks_of_their_image(exported):
    _d, sent, out, _done = exported
    channels = read_foxglove(out)[0]
    image_times = {round(seconds(m.message.timestamp), 6) for m in channels[Topic.IMAGE]}
    hands = {round(h.header.capture_time, 6): h for h in sent["hands"]}
    annotations = channels[Topic.HAND]
    assert len(annotations) == len(hands)
    for logged in annotations:
        ann = logged.message
        t = round(seconds(ann.timestamp), 6)
        assert t in image_times  # the Image panel pairs them by time
        points = next(p for p in ann.points if p.type == 1)  # POINTS
        got = np.array([[p.x, p.y] for p in points.points])
        np.testing.assert_allclose(got, hands[t].landmarks_px.numpy() / 2, atol=1e-3)
    texts = [m.message.texts[0].text for m in channels[Topic.GESTURE]]
    assert texts and set(texts) == {"five 0.95 (right)"}


def test_transforms_match_the_telemetry_and_the_palm_pose(exported):
    _d, sent, out, _done = exported
    channels = read_foxglove(out)[0]
    tele = {round(t.header.capture_time, 6): t for t in sent["tele"]}
    tfs = channels[Topic.VEHICLE_TF]
    assert len(tfs) == len(tele)
    for logged in tfs:
        tf = logged.message.transforms[0]
        n, e, d = tele[round(seconds(tf.timestamp), 6)].position_ned
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
        assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx([e, n, -d])
    path = channels[Topic.PATH][-1].message
    assert path.poses[-1].position.y == pytest.approx(sent["tele"][-1].position_ned[0])
    palms = channels[Topic.PALM]
    hands = {round(h.header.capture_time, 6): h for h in sent["hands"]}
    for logged in palms:
        tf = logged.message.transforms[0]
        x, y, z = hands[round(seconds(tf.timestamp), 6)].pose.position
        assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx([x, y, z], abs=1e-6)


def test_the_track_demand_and_states_are_there(exported):
    _d, _sent, out, _done = exported
    channels = read_foxglove(out)[0]
    track = channels[Topic.TRACK][0].message
    assert [e.texts[0].text for e in track.entities] == [str(i + 1) for i in range(len(load_track("short").gates))]
    demand = [m.message for m in channels[command_topic(CommandSource.ARBITER)]]
    assert [d["setpoint"]["forward"] for d in demand] == pytest.approx([0.5 + 0.01 * i for i in range(40)])
    states = [m.message["state"] for m in channels[Topic.ARBITER]]
    assert states[0] == "flying" and states[-1] == "control"
    health = channels[Topic.HEALTH][-1].message
    assert health["streams"]["frame"]["hz"] == pytest.approx(30.0, abs=1.0)


def test_the_recorded_channels_are_kept_byte_for_byte(exported, tmp_path):
    d, _sent, out, _done = exported
    original = [(r.key, r.schema, r.payload, r.log_time_ns) for r in read(d / "run.mcap")]
    copied = [(r.key, r.schema, r.payload, r.log_time_ns) for r in read(out)]  # what omnirace replay reads
    assert copied == original
    only = tmp_path / "only.mcap"
    done = export(str(d / "run.mcap"), "--foxglove", str(only), "--no-raw")
    assert done.returncode == 0, done.stderr
    assert list(read(only)) == []
    channels, raw = read_foxglove(only)
    assert raw == {} and Topic.IMAGE in channels


def test_bad_input_is_one_line_and_nothing_is_overwritten(exported, tmp_path):
    d, _sent, out, _done = exported
    before = out.read_bytes()
    done = export(str(d / "run.mcap"), "--foxglove", str(out))
    assert done.returncode == 2 and "exists" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert out.read_bytes() == before
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    done = export(str(junk), "--foxglove", str(tmp_path / "x.mcap"))
    assert done.returncode == 1 and "not an MCAP" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "x.mcap.partial").exists()
    done = export(str(d / "run.mcap"), "--foxglove", str(tmp_path / "y.mcap"), "--track", "nowhere")
    assert done.returncode == 2 and "--track" in done.stderr
    done = export(str(tmp_path / "missing.mcap"), "--foxglove", str(tmp_path / "z.mcap"))
    assert done.returncode == 2 and "no such file" in done.stderr
