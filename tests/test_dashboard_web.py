"""The dashboard's web server in this process (real aiohttp, real sockets, no bus), its camera images, and the
service's start-up failures as a real process."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp", reason="the dashboard's web server needs aiohttp (omnirace[dashboard])")

from common.bus import Counters, find_free_port_base  # noqa: E402
from common.keys import Service  # noqa: E402
from common.messages import (  # noqa: E402
    Action,
    Array,
    ColorFormat,
    Frame,
    Gesture,
    GestureLabel,
    Header,
    MessageError,
    ServiceStatus,
    decode,
)
from common.service import StartupError  # noqa: E402
from common.track import Gate, Track  # noqa: E402
from services.dashboard.core import DashboardState  # noqa: E402
from services.dashboard.main import STATIC, ImageMaker, WebServer  # noqa: E402
from tests.support import REPO  # noqa: E402

log = logging.getLogger("test.dashboard")
WAIT_S = 5.0


class Served:
    def __init__(self, state: DashboardState, server: WebServer, requested: threading.Event):
        self.state, self.server, self.requested = state, server, requested
        self.url = server.url
        self.lock = server.lock

    def change(self, fn) -> None:
        """Change the state as a bus handler does: under the lock, then wake the pages."""
        with self.lock:
            fn(self.state)
        self.server.notify()


@pytest.fixture
def served() -> Iterator[Served]:
    state = DashboardState("v1")
    requested = threading.Event()
    server = WebServer("127.0.0.1", 0, state, threading.Lock(), update_hz=20.0, image_hz=50.0,
                       on_request=requested.set, counters=Counters(), log=log)
    server.start()
    try:
        yield Served(state, server, requested)
    finally:
        server.stop()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20.0))


async def next_state(ws, pred=lambda s: True) -> dict:
    while True:
        msg = await ws.receive(timeout=WAIT_S)
        if msg.type is aiohttp.WSMsgType.TEXT:
            data = json.loads(msg.data)
            if data["type"] == "state" and pred(data):
                return data


async def next_of(ws, kind: aiohttp.WSMsgType, timeout: float = WAIT_S):
    while True:
        msg = await ws.receive(timeout=timeout)
        if msg.type is kind:
            return msg


def until(pred, timeout: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)  # polling a condition another thread makes true
    return True


def unpack(blob: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack(">I", blob[:4])
    return json.loads(blob[4:4 + n]), blob[4 + n:]


def test_the_page_is_served_from_the_package_and_fetches_nothing_from_elsewhere(served):
    async def go():
        async with aiohttp.ClientSession() as http:
            async with http.get(served.url) as r:
                page = await r.text()
                assert r.status == 200 and 'id="camera"' in page and 'id="hover-btn"' in page
                csp = r.headers["Content-Security-Policy"]
                assert "default-src 'self'" in csp and "connect-src 'self'" in csp
            async with http.get(served.url + "static/app.js") as r:
                assert r.status == 200 and "new WebSocket" in await r.text()
            async with http.get(served.url + "static/%2e%2e/main.py") as r:
                assert r.status in (403, 404)
            async with http.get(served.url + "state.json") as r:
                assert (await r.json())["vehicle_id"] == "v1"

    run(go())
    for path in STATIC.iterdir():
        text = path.read_text()
        assert not re.search(r"https?://|//cdn|@import", text), f"{path.name} refers to another origin"


def test_the_websocket_pushes_the_state_and_an_image_only_after_the_page_acknowledged_the_last(served):
    served.change(lambda s: s.on_gesture(Gesture(header=Header(seq=3, capture_time=1.0), label=GestureLabel.OKAY,
                                                 confidence=0.9)))

    async def go():
        async with aiohttp.ClientSession() as http, http.ws_connect(served.url + "ws") as ws:
            first = await next_state(ws)
            assert first["gesture"]["label"] == "okay" and first["trajectory"] == {"reset": False, "points": []}
            served.change(lambda s: s.on_image(b"\xff\xd8one", 4, 2, 11))
            meta, jpeg = unpack((await next_of(ws, aiohttp.WSMsgType.BINARY)).data)
            assert jpeg == b"\xff\xd8one" and meta["id"] == 1 and meta["frame_seq"] == 11
            served.change(lambda s: s.on_image(b"\xff\xd8two", 4, 2, 12))
            state = await next_state(ws, lambda s: s["image"]["id"] == 2)  # the page is told there is one...
            assert state["image"]["frame_seq"] == 12
            with pytest.raises(asyncio.TimeoutError):  # ...but gets it only once it acknowledged the last
                await next_of(ws, aiohttp.WSMsgType.BINARY, timeout=0.5)
            await ws.send_str(json.dumps({"type": "ack", "id": 1}))
            meta, jpeg = unpack((await next_of(ws, aiohttp.WSMsgType.BINARY)).data)
            assert jpeg == b"\xff\xd8two" and meta["id"] == 2
            with served.lock:
                assert served.state.viewers == 1

    run(go())
    # gone with its page (the server sees the close a moment after the client): no image is made for nobody
    assert until(lambda: served.state.viewers == 0), "the closed page still counts as a viewer"


def test_hover_and_confirmed_land_from_the_page_become_console_requests(served):
    async def go():
        async with aiohttp.ClientSession() as http, http.ws_connect(served.url + "ws") as ws:
            await ws.send_str(json.dumps({"type": "command", "action": "land"}))
            reply = json.loads((await next_of(ws, aiohttp.WSMsgType.TEXT)).data)
            while reply["type"] != "reply":
                reply = json.loads((await next_of(ws, aiohttp.WSMsgType.TEXT)).data)
            assert not reply["ok"] and "confirmation" in reply["message"]
            assert not served.requested.is_set()
            await ws.send_str(json.dumps({"type": "command", "action": "land", "confirmed": True}))
            state = await next_state(ws, lambda s: s["console"]["pending"] is not None)
            assert state["console"]["pending"]["action"] == "land"

    run(go())
    assert served.requested.wait(WAIT_S)  # the shell sends the first Command at once
    with served.lock:
        cmd = served.state.console_due()
    assert cmd is not None and cmd.action is Action.LAND


def test_the_track_goes_to_each_page_with_its_first_state_only():
    track = Track("t", "", (Gate((6.0, 0.0, -2.0), 0.0, 2.0, 2.0),))
    server = WebServer("127.0.0.1", 0, DashboardState(track=track), threading.Lock(), update_hz=20.0, image_hz=10.0,
                       on_request=lambda: None, counters=Counters(), log=log)
    server.start()

    async def go():
        async with aiohttp.ClientSession() as http:
            for _ in range(2):  # a page that reconnects gets it again
                async with http.ws_connect(server.url + "ws") as ws:
                    first = await next_state(ws)
                    assert first["track"]["gates"][0]["ends"] == [[6.0, -1.0], [6.0, 1.0]]
                    with server.lock:
                        server.state.on_gesture(Gesture(header=Header(seq=1, capture_time=1.0),
                                                        label=GestureLabel.OKAY, confidence=0.9))
                    server.notify()
                    later = await next_state(ws, lambda s: s["gesture"] is not None)
                    assert "track" not in later

    try:
        run(go())
    finally:
        server.stop()


def test_a_track_that_cannot_be_loaded_is_one_line_at_start(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[gate]]\nposition_ned = [1.0, 2.0]\n")
    for spec, words in (("nowhere", "no such file and no shipped track of that name (shipped: "),
                        (str(bad), "gate 1: position_ned must be [north, east, down] in metres")):
        proc = subprocess.run([sys.executable, "-m", "services.dashboard", "--track", spec], cwd=REPO,
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "--track: " in lines[0] and words in lines[0], proc.stderr


def test_another_sites_page_and_host_are_refused_and_bad_page_messages_counted(served):
    counters = served.server.counters
    port = served.url.rsplit(":", 1)[1].strip("/")

    async def go():
        async with aiohttp.ClientSession() as http:
            with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                await http.ws_connect(served.url + "ws", headers={"Origin": "http://evil.example"})
            assert refused.value.status == 403
            async with http.get(served.url, headers={"Host": f"evil.example:{port}"}) as r:
                assert r.status == 403  # a name pointed at 127.0.0.1 by another site (DNS rebinding)
            async with http.ws_connect(served.url + "ws", headers={"Origin": served.url.rstrip("/")}) as ws:
                await next_state(ws)
                await ws.send_str("not json")
                await ws.send_str(json.dumps({"type": "command", "action": "takeoff"}))
                reply = json.loads((await next_of(ws, aiohttp.WSMsgType.TEXT)).data)
                while reply["type"] != "reply":
                    reply = json.loads((await next_of(ws, aiohttp.WSMsgType.TEXT)).data)
                assert not reply["ok"] and "only hover, land" in reply["message"]
                served.change(lambda s: s.on_gesture(Gesture(header=Header(seq=9, capture_time=1.0),
                                                             label=GestureLabel.ROCK, confidence=0.9)))
                assert (await next_state(ws, lambda s: s["gesture"] is not None))["gesture"]["seq"] == 9

    run(go())
    assert counters.rejected == 3 and "not an ack or a command" in counters.last_error


def test_a_busy_port_is_one_line():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = WebServer("127.0.0.1", port, DashboardState(), threading.Lock(), update_hz=20.0, image_hz=10.0,
                           on_request=lambda: None, counters=Counters(), log=log)
        with pytest.raises(StartupError, match=rf"^port {port} on 127.0.0.1 is in use .*--port$"):
            server.start()
    assert not server.thread.is_alive()


def test_images_for_the_page_are_downscaled_jpegs_and_narrow_jpegs_pass_as_they_are():
    cv2 = pytest.importorskip("cv2", reason="re-encoding needs OpenCV (omnirace[vision])")
    maker = ImageMaker(max_width=320, quality=70, log=log)
    bgr = np.zeros((720, 1280, 3), dtype=np.uint8)
    bgr[:, 640:] = (0, 0, 255)
    raw = Frame(source="t", width=1280, height=720, color_format=ColorFormat.BGR8, color=Array.of(bgr))
    jpeg, w, h = maker.make(raw)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert (w, h) == (320, 180) and img.shape == (180, 320, 3)
    assert img[90, 300, 2] > 200 and img[90, 20, 2] < 50  # the right half is still red
    ok, big = cv2.imencode(".jpg", bgr)
    wide = Frame(source="t", width=1280, height=720, color_format=ColorFormat.JPEG, jpeg=big.tobytes())
    jpeg, w, h = maker.make(wide)
    assert (w, h) == (320, 180)
    ok, small = cv2.imencode(".jpg", bgr[:120, :200])
    narrow = Frame(source="t", width=200, height=120, color_format=ColorFormat.JPEG, jpeg=small.tobytes())
    assert maker.make(narrow) == (small.tobytes(), 200, 120)
    broken = Frame(source="t", width=1280, height=720, color_format=ColorFormat.JPEG, jpeg=b"\xff\xd8 not a jpeg")
    with pytest.raises(MessageError):
        maker.make(broken)


def test_the_service_stops_with_one_line_and_exit_1_when_its_port_is_taken(mesh):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", find_free_port_base(1)))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "services.dashboard", "--port", str(port)], cwd=REPO,
                              env=mesh.env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stderr
    why = f"port {port} on 127.0.0.1 is in use (another dashboard?): choose another with --port"
    lines = [ln for ln in proc.stderr.splitlines() if "is in use" in ln]
    assert len(lines) == 1 and lines[0].endswith(why), proc.stderr  # said once
    assert "Traceback" not in proc.stderr
    bad = subprocess.run([sys.executable, "-m", "services.dashboard", "--port", "70000"], cwd=REPO, env=mesh.env(),
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--port 70000 must be between 0 and 65535" in bad.stderr


def test_camera_frames_are_subscribed_to_only_while_a_page_is_open(mesh):
    cap = mesh.start(Service.CAPTURE, "--source", "synthetic", "--fps", "10", "--jpeg", "--width", "320",
                     "--height", "180", wait_alive=False)
    dash = mesh.start(Service.DASHBOARD, "--port", "0")
    mesh.wait_alive(Service.CAPTURE, 30, cap)
    url = re.search(r"dashboard at (\S+)", dash.output).group(1)

    with mesh.session() as session:
        def details() -> dict:
            replies = session.get(mesh.cfg.keys.status(Service.DASHBOARD), timeout=2.0)
            return [decode(r.ok.payload.to_bytes(), ServiceStatus) for r in replies if r.ok is not None][0].details

        assert until(lambda: details()["pages"] == 0) and not details()["frames_subscribed"]

        async def go():
            async with aiohttp.ClientSession() as http, http.ws_connect(url + "ws") as ws:
                meta, jpeg = unpack((await next_of(ws, aiohttp.WSMsgType.BINARY, timeout=10)).data)
                assert jpeg[:2] == b"\xff\xd8" and (meta["width"], meta["height"]) == (320, 180)
                d = await asyncio.get_running_loop().run_in_executor(None, details)
                assert d["pages"] == 1 and d["frames_subscribed"]

        run(go())
        assert until(lambda: not details()["frames_subscribed"]), "frames still subscribed with no page open"

    # an observer yields the CPU to the flight's services: every thread of it (Zenoh's, the web server's) is niced
    tasks = list(Path(f"/proc/{dash.proc.pid}/task").iterdir())
    nices = {int((t / "stat").read_text().rsplit(")", 1)[1].split()[16]) for t in tasks}
    assert len(tasks) > 5 and nices == {10}, nices


BOMB = """
import logging, struct, sys, time
import numpy as np
from common.messages import ColorFormat, Frame, MessageError
from services.dashboard.main import ImageMaker
maker = ImageMaker(480, 70, logging.getLogger("bomb"))
cv2 = maker._opencv()  # the first import of OpenCV in this process, as in the service
data = bytearray(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
struct.pack_into(">HH", data, data.find(b"\\xff\\xc0") + 5, 16000, 16000)
t = time.perf_counter()
try:
    maker.make(Frame(source="t", width=1280, height=720, color_format=ColorFormat.JPEG, jpeg=bytes(data)))
except MessageError as e:
    print(f"refused in {time.perf_counter() - t:.4f} s: {e}")
"""


def test_a_jpeg_claiming_16000x16000_is_refused_before_it_is_decoded():
    pytest.importorskip("cv2", reason="re-encoding needs OpenCV (omnirace[vision])")
    proc = subprocess.run([sys.executable, "-c", BOMB], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    seconds = float(re.search(r"refused in ([\d.]+) s", proc.stdout).group(1))
    assert seconds < 0.05, proc.stdout  # decoding 16000x16000 (even at 1/4 scale) takes far longer


def test_a_jpeg_of_another_size_than_its_frame_states_is_refused():
    cv2 = pytest.importorskip("cv2", reason="re-encoding needs OpenCV (omnirace[vision])")
    ok, small = cv2.imencode(".jpg", np.zeros((120, 200, 3), np.uint8))
    lying = Frame(source="t", width=1280, height=720, color_format=ColorFormat.JPEG, jpeg=small.tobytes())
    with pytest.raises(MessageError, match="200x120 in a frame stating 1280x720"):
        ImageMaker(max_width=320, quality=70, log=log).make(lying)
