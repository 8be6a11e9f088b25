"""`omnirace foxglove` as its own process on a private mesh, and a WebSocket client speaking Foxglove's protocol
(subprotocol foxglove.sdk.v1, as the app does) to it: what arrives on the image, annotation and transform channels
is what the test published on the bus; frames are subscribed to only while a client shows the image; and a port
in use or a bad setting is one line at start."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import struct
import threading
import time
from typing import Any

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="needs the Foxglove SDK: omnirace[foxglove]")
aiohttp = pytest.importorskip("aiohttp", reason="the test's WebSocket client is aiohttp's (omnirace[dashboard])")
cv2 = pytest.importorskip("cv2", reason="the test's camera frames are JPEGs made with OpenCV (omnirace[vision])")

from common.bus import Bus  # noqa: E402
from common.keys import Stream  # noqa: E402
from common.messages import (  # noqa: E402
    Array,
    ColorFormat,
    Frame,
    Hand,
    Handedness,
    Header,
    LinkState,
    PalmPose,
    Telemetry,
)
from services.foxglove.core import Topic  # noqa: E402
from tests.foxglove_support import decode_protobuf, published_schema, seconds  # noqa: E402
from tests.support import Mesh, ServiceProcess  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"
WANTED = (Topic.IMAGE, Topic.HAND, Topic.PALM, Topic.VEHICLE_TF)
W, H = 320, 240
DEADLINE_S = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def jpeg(i: int) -> bytes:
    img = np.full((H, W, 3), 40, np.uint8)
    img[60:180, (10 * i) % 200:(10 * i) % 200 + 80] = 230
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return buf.tobytes()


class Publisher:
    """Publishes a frame, a hand and a telemetry sample every 50 ms until stopped, each lineage a new capture time;
    remembers what it sent by that time."""

    def __init__(self, bus: Bus):
        self.pubs = {s: bus.publisher(s) for s in (Stream.FRAME, Stream.HAND, Stream.TELEMETRY)}
        self.sent: dict[float, dict[str, Any]] = {}
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        i = 0
        while not self.stop.is_set():
            i += 1
            t = round(time.time(), 3)
            h = Header(seq=i, capture_time=t, stamps={"capture": t})
            data = jpeg(i)
            px = np.stack([np.linspace(30, 290, 21) + i % 7, np.linspace(20, 220, 21)], axis=1).astype(np.float32)
            pose = PalmPose(valid=True, quaternion=[0.5, 0.5, 0.5, 0.5], position=[0.02, -0.01 * (i % 5), 0.4])
            ned = [0.1 * i, -0.05 * i, -2.0]
            msgs = {Stream.FRAME: Frame(header=h, source="test", width=W, height=H, color_format=ColorFormat.JPEG,
                                        jpeg=data),
                    Stream.HAND: Hand(header=h, detected=True, handedness=Handedness.LEFT, score=0.9, image_width=W,
                                      image_height=H, landmarks_px=Array.of(px), pose=pose),
                    Stream.TELEMETRY: Telemetry(header=h, link=LinkState.CONNECTED, armed=True, mode="GUIDED",
                                                airborne=True, has_position=True, position_ned=ned,
                                                attitude=[0.0, 0.0, 0.3])}
            with self.lock:
                self.sent[t] = {"jpeg": data, "px": px, "pose": pose.position, "ned": ned}
            for stream, msg in msgs.items():
                self.pubs[stream].put(msg)
            self.stop.wait(0.05)

    def of(self, t: float) -> dict[str, Any]:
        with self.lock:
            return self.sent[round(t, 3)]


async def watch(port: int, topics: tuple[str, ...], until: Any) -> dict[str, list[Any]]:
    """Connect as the app does, subscribe to `topics`, decode what arrives until `until(received)` is true."""
    got: dict[str, list[Any]] = {t: [] for t in topics}
    async with aiohttp.ClientSession() as http, http.ws_connect(f"ws://127.0.0.1:{port}",
                                                                protocols=[SUBPROTOCOL]) as ws:
        assert ws.protocol == SUBPROTOCOL
        channels: dict[str, dict[str, Any]] = {}
        subs: dict[int, dict[str, Any]] = {}
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline and not until(got):
            msg = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
            if msg.type is aiohttp.WSMsgType.TEXT:
                op = json.loads(msg.data)
                if op.get("op") == "advertise":
                    new = [c for c in op["channels"] if c["topic"] in topics and c["topic"] not in channels]
                    for c in new:
                        channels[c["topic"]] = c
                        subs[len(subs) + 1] = c
                    if new:
                        ids = {c["id"]: i for i, c in subs.items()}
                        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": ids[c["id"]], "channelId": c["id"]} for c in new]}))
            elif msg.type is aiohttp.WSMsgType.BINARY:
                data = msg.data
                assert data[0] == 1  # MessageData
                sub_id, _log_time = struct.unpack_from("<IQ", data, 1)
                c = subs[sub_id]
                assert c["encoding"] == "protobuf" and c["schemaEncoding"] == "protobuf"
                schema = base64.b64decode(c["schema"])
                assert schema == published_schema(c["schemaName"])  # Foxglove's own schema, as the SDK ships it
                got[c["topic"]].append(decode_protobuf(c["schemaName"], bytes(data[13:]), schema))
            else:
                raise AssertionError(f"the relay closed the connection: {msg}")
    return got


def frames_subscribed(bus: Bus) -> bool | None:
    status = bus.query_status("foxglove", 2.0)
    return None if status is None else status.details.get("frames_subscribed")


def wait_for(fn: Any, want: Any, timeout: float = 10.0) -> Any:
    end = time.monotonic() + timeout
    while (value := fn()) != want and time.monotonic() < end:
        time.sleep(0.1)
    return value


def test_a_foxglove_client_gets_what_the_bus_carries():
    port = free_port()
    mesh = Mesh("fxlive")
    try:
        mesh.start("foxglove", "--ws-port", str(port), "--track", "short")
        with mesh.session() as session:
            bus = Bus(session, mesh.cfg)
            publisher = Publisher(bus)
            publisher.thread.start()
            try:
                assert wait_for(lambda: frames_subscribed(bus), False) is False  # nobody shows the image yet
                got = asyncio.run(watch(port, WANTED, lambda g: all(len(g[t]) >= 3 for t in WANTED)))
                assert all(len(got[t]) >= 3 for t in WANTED), {t: len(v) for t, v in got.items()}
                assert wait_for(lambda: frames_subscribed(bus), False) is False  # the client went: so do frames
            finally:
                publisher.stop.set()
                publisher.thread.join(2)
    finally:
        mesh.close()
    for img in got[Topic.IMAGE]:
        sent = publisher.of(seconds(img.timestamp))
        assert img.format == "jpeg" and img.data == sent["jpeg"]  # narrow enough: the frame's JPEG as it was
        assert cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR).shape == (H, W, 3)
    for ann in got[Topic.HAND]:
        points = next(p for p in ann.points if p.type == 1)
        np.testing.assert_allclose([[p.x, p.y] for p in points.points], publisher.of(seconds(ann.timestamp))["px"],
                                   atol=1e-3)
    for msg in got[Topic.PALM]:
        tf = msg.transforms[0]
        assert [tf.translation.x, tf.translation.y, tf.translation.z] == \
            pytest.approx(publisher.of(seconds(tf.timestamp))["pose"])
        assert [tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z] == pytest.approx([0.5] * 4)
    for msg in got[Topic.VEHICLE_TF]:
        tf = msg.transforms[0]
        n, e, d = publisher.of(seconds(tf.timestamp))["ned"]
        assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx([e, n, -d])


def test_a_port_in_use_or_a_bad_setting_is_one_line_at_start():
    mesh = Mesh("fxbad")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = ServiceProcess("foxglove", ["--ws-port", str(port)], mesh.env())
        code = proc.proc.wait(30)
        proc.terminate()  # gone already: this waits for the last of its output
    assert code == 1
    assert f"foxglove: cannot serve Foxglove's WebSocket on 127.0.0.1:{port}" in proc.output
    bad = ServiceProcess("foxglove", ["--image-width", "10"], mesh.env())
    assert bad.proc.wait(30) == 2
    bad.terminate()
    assert "--image-width 10" in bad.output and len(bad.lines) == 1
