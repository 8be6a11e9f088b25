"""The dashboard service shell: the bus into `DashboardState`, and an aiohttp web server with one page and a
WebSocket that pushes the state (JSON text messages) and camera images (binary messages) to every open page.

The page's messages: `{"type": "ack"}` once it has drawn an image, and `{"type": "command", "action": "hover"}`
or `{"type": "command", "action": "land", "confirmed": true}`, answered by `{"type": "reply", ...}`; flightlink's
answer then shows in the state's `console` part.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import json
import logging
import os
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.bus import BusConfig, Counters, Subscription
from common.config import ConfigError, load, option
from common.imaging import ImageMaker
from common.keys import PIPELINE, Service, Stream
from common.messages import Action, CommandSource, Frame, MessageError
from common.service import ServiceContext, StartupError, run_service
from common.track import Track, TrackError, builtin_tracks, load_track
from services.dashboard.core import (
    COMMAND_RATE_HZ,
    COMMAND_TIMEOUT_S,
    IMAGE_HZ,
    TRAJECTORY_POINTS,
    ClientFeed,
    ConsoleRequests,
    DashboardState,
)

try:
    from aiohttp import WSMsgType, web
except ImportError:  # a core-only install: the service says so in one line at start
    web = None

NAME = Service.DASHBOARD
STATIC = Path(__file__).with_name("static")
LOOPBACK_NAMES = frozenset({"localhost"})
MAX_PAGE_MESSAGE = 4096  # bytes: the page sends acks and button presses, nothing larger
# the widest image made for the page (common.imaging.ImageMaker refuses a JPEG claiming more pixels than twice
# the width asked, squared, before decoding it)
MAX_IMAGE_WIDTH = 1024
SECURITY_HEADERS = {
    # everything the page needs comes from this server: no CDN, no other origin, images from blobs it made
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob:; connect-src 'self'; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


@dataclass(frozen=True)
class DashboardConfig:
    bus: BusConfig = option(factory=BusConfig)
    host: str = option("127.0.0.1", "address the web server listens on; 0.0.0.0 serves other machines too (the "
                                    "page can send HOVER and LAND: expose it only where the operator is)")
    port: int = option(8090, "web server port (0 = any free port; the URL is logged at start)")
    update_hz: float = option(20.0, "most state updates a second to each page (sent only when something changed)")
    camera: bool = option(True, "show the camera image: subscribes to frames, which costs the capture service one "
                                "more copy of every frame (raw frames on loopback: about 35 MB/s at 848x480, 30 Hz)")
    image_hz: float = option(IMAGE_HZ, "most camera images a second to each page; fewer when the page's link is slower "
                                   "(the next image waits for the page to acknowledge the last)")
    image_width: int = option(480, "camera images wider than this are downscaled to it (and re-encoded as JPEG)")
    image_quality: int = option(70, "JPEG quality of the images made for the page, 1-100")
    status_poll_s: float = option(1.0, "how often every service's status is asked for (its state, counters, rates)")
    arbiter_poll_s: float = option(0.2, "how often the arbiter's status is asked for besides: the grammar's "
                                        "progress (a half-done sequence, the cooldown) changes within a gesture's "
                                        "hold, seconds")
    track: str = option("", f"a race track whose gates are drawn on the trajectory: a shipped one "
                            f"({', '.join(builtin_tracks())}) or a track TOML file (none: no gates)")
    trajectory_points: int = option(TRAJECTORY_POINTS, "top-down trajectory points kept (the oldest go first)")
    command_timeout_s: float = option(COMMAND_TIMEOUT_S, "a HOVER or LAND is repeated until flightlink answers, "
                                                         "at most this long, seconds")
    nice: int = option(10, "scheduling niceness the dashboard runs at, 0-19: an observer yields the CPU to the "
                           "flight's services on a busy machine (0: the same share as they)")

    def validate(self) -> None:
        if not self.host or any(c.isspace() for c in self.host):
            raise ConfigError(f"--host {self.host!r} must be an address or a host name")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"--port {self.port} must be between 0 and 65535")
        if not 1.0 <= self.update_hz <= 60.0:
            raise ConfigError(f"--update-hz {self.update_hz} must be between 1 and 60")
        if not 0.5 <= self.image_hz <= 60.0:
            raise ConfigError(f"--image-hz {self.image_hz} must be between 0.5 and 60")
        if not 64 <= self.image_width <= MAX_IMAGE_WIDTH:
            raise ConfigError(f"--image-width {self.image_width} must be between 64 and {MAX_IMAGE_WIDTH} pixels")
        if not 1 <= self.image_quality <= 100:
            raise ConfigError(f"--image-quality {self.image_quality} must be between 1 and 100")
        if not 0.2 <= self.status_poll_s <= 60.0:
            raise ConfigError(f"--status-poll-s {self.status_poll_s} must be between 0.2 and 60 seconds")
        if not 0.05 <= self.arbiter_poll_s <= 60.0:
            raise ConfigError(f"--arbiter-poll-s {self.arbiter_poll_s} must be between 0.05 and 60 seconds")
        self.load_track()
        if not 10 <= self.trajectory_points <= 100_000:
            raise ConfigError(f"--trajectory-points {self.trajectory_points} must be between 10 and 100000")
        if not 0.5 <= self.command_timeout_s <= 60.0:
            raise ConfigError(f"--command-timeout-s {self.command_timeout_s} must be between 0.5 and 60 seconds")
        if not 0 <= self.nice <= 19:
            raise ConfigError(f"--nice {self.nice} must be between 0 and 19")

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    def load_track(self) -> Track | None:
        if not self.track:
            return None
        try:
            return load_track(self.track)
        except TrackError as e:
            raise ConfigError(f"--track: {e}") from None


def is_loopback(host: str) -> bool:
    name = host.strip("[]").lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------------------
# Camera images for the page


def pack_image(meta: dict[str, Any], jpeg: bytes) -> bytes:
    """A binary WebSocket message: the length of the JSON metadata (4 bytes, big-endian), the metadata, the JPEG."""
    head = json.dumps(meta, separators=(",", ":")).encode()
    return struct.pack(">I", len(head)) + head + jpeg


# ---------------------------------------------------------------------------------------------------------
# The web server


class _Client:
    def __init__(self, ws: Any, feed: ClientFeed):
        self.ws = ws
        self.feed = feed
        self.wake = asyncio.Event()


class WebServer:
    """aiohttp on an event loop of its own thread. Bus handlers change `state` under `lock` and call `notify()`;
    each page's feeder wakes, asks its `ClientFeed` what is due and sends it."""

    def __init__(self, host: str, port: int, state: DashboardState, lock: threading.Lock, *, update_hz: float,
                 image_hz: float, on_request: Any, counters: Counters, log: logging.Logger,
                 on_viewers: Any = None):
        if web is None:
            raise StartupError("the dashboard needs aiohttp: pip install 'omnirace[dashboard]'")
        self.host, self.port = host, port
        self.state, self.lock = state, lock
        self.update_hz, self.image_hz = update_hz, image_hz
        self.on_request = on_request  # called after a console request was accepted (sends its first Command)
        self.on_viewers = on_viewers  # called with the number of open pages whenever it changes
        self.counters, self.log = counters, log
        self.loopback = is_loopback(host)
        self.clients: set[_Client] = set()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="web", daemon=True)
        self.runner: Any = None
        self.url = ""
        self._notify_pending = False
        self.states_sent = 0
        self.images_sent = 0

    # --- lifecycle (called from the service's threads)
    def start(self) -> str:
        """Listen; the URL of the page. `StartupError` in one line when the port is taken or the host wrong."""
        self.thread.start()
        try:
            asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(10.0)
        except OSError as e:
            self.stop()
            if e.errno == errno.EADDRINUSE:
                raise StartupError(f"port {self.port} on {self.host} is in use (another dashboard?): "
                                   "choose another with --port") from None
            raise StartupError(f"cannot listen on {self.host}:{self.port}: {e.strerror or e}") from None
        return self.url

    async def _start(self) -> None:
        @web.middleware
        async def guard(request: Any, handler: Any) -> Any:
            return await self._guarded(request, handler)

        app = web.Application(middlewares=[guard], client_max_size=MAX_PAGE_MESSAGE)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/state.json", self._state_json)
        app.router.add_get("/favicon.ico", self._no_icon)
        app.router.add_static("/static/", STATIC, show_index=False, follow_symlinks=False)
        self.runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await self.runner.setup()
        site = web.TCPSite(self.runner, self.host, self.port)
        await site.start()
        port = self.runner.addresses[0][1] if self.runner.addresses else self.port
        shown = self.host if ":" not in self.host else f"[{self.host}]"
        self.url = f"http://{shown}:{port}/"

    def stop(self) -> None:
        if not self.thread.is_alive():
            return
        with contextlib.suppress(Exception):
            asyncio.run_coroutine_threadsafe(self._stop(), self.loop).result(3.0)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(2.0)
        if not self.thread.is_alive():
            self.loop.close()

    async def _stop(self) -> None:
        for c in list(self.clients):
            with contextlib.suppress(Exception):
                await c.ws.close(code=1001, message=b"dashboard stopping")
        if self.runner is not None:
            await self.runner.cleanup()

    def notify(self) -> None:
        """Something changed (any thread): wake every page's feeder, coalesced."""
        if self._notify_pending:
            return
        self._notify_pending = True
        with contextlib.suppress(RuntimeError):  # the loop is closing: nobody to tell
            self.loop.call_soon_threadsafe(self._wake_all)

    def _wake_all(self) -> None:
        self._notify_pending = False
        for c in self.clients:
            c.wake.set()

    # --- HTTP
    def _refusal(self, request: Any) -> str:
        """Why a request may not be served ("" when it may). Bound to loopback, only loopback host names are
        served, so a web page of another site cannot reach the dashboard by pointing its own name at 127.0.0.1;
        the WebSocket accepts only this page's own origin, so another site's page cannot press its buttons."""
        host = request.host or ""
        name = host.rsplit(":", 1)[0] if not host.startswith("[") else host[1:host.find("]")]
        if self.loopback and not is_loopback(name):
            return f"host {host!r} is not this loopback dashboard"
        origin = request.headers.get("Origin")
        if request.path == "/ws" and origin is not None and origin != f"{request.scheme}://{host}":
            return f"a WebSocket from origin {origin!r}"
        return ""

    async def _guarded(self, request: Any, handler: Any) -> Any:
        why = self._refusal(request)
        if why:
            self.counters.reject(self.log, "web", why)
            return web.Response(status=403, text=f"refused: {why}\n")
        response = await handler(request)
        if not isinstance(response, web.WebSocketResponse):
            response.headers.update(SECURITY_HEADERS)
        return response

    async def _index(self, request: Any) -> Any:
        return web.FileResponse(STATIC / "index.html")

    async def _no_icon(self, request: Any) -> Any:
        return web.Response(status=204)

    async def _state_json(self, request: Any) -> Any:
        with self.lock:
            view = self.state.view()
        return web.Response(text=json.dumps(view, allow_nan=False), content_type="application/json")

    async def _websocket(self, request: Any) -> Any:
        ws = web.WebSocketResponse(heartbeat=5.0, max_msg_size=MAX_PAGE_MESSAGE, compress=False)
        await ws.prepare(request)
        client = _Client(ws, ClientFeed(self.update_hz, self.image_hz))
        self.clients.add(client)
        await self._viewers_changed()
        feeder = asyncio.ensure_future(self._feed(client))
        try:
            async for msg in ws:
                if msg.type is WSMsgType.TEXT:
                    await self._from_page(client, msg.data)
                elif msg.type is WSMsgType.BINARY:
                    self.counters.reject(self.log, "web", "a binary message from the page")
        finally:
            self.clients.discard(client)
            await self._viewers_changed()
            feeder.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await feeder
        return ws

    async def _viewers_changed(self) -> None:
        n = len(self.clients)
        with self.lock:
            self.state.viewers = n
        if self.on_viewers is not None:
            try:
                await self.loop.run_in_executor(None, self.on_viewers, n)
            except Exception as e:  # the page is served all the same
                self.counters.error(self.log, "pages changed", e)

    async def _from_page(self, client: _Client, text: str) -> None:
        try:
            msg = json.loads(text)
            kind = msg.get("type") if isinstance(msg, dict) else None
        except ValueError:
            kind = None
        if kind == "ack":
            client.feed.ack()
            client.wake.set()
            return
        if kind != "command":
            self.counters.reject(self.log, "web", f"a page message that is not an ack or a command: {text[:80]!r}")
            return
        try:
            action = Action(str(msg.get("action", "")))
        except ValueError:
            ok, reply = False, f"unknown action {str(msg.get('action'))[:32]!r}"
        else:
            with self.lock:
                ok, reply = self.state.console_request(action, msg.get("confirmed") is True)
        self.log.info("page asked for %s: %s", msg.get("action"), reply)
        await client.ws.send_str(json.dumps({"type": "reply", "ok": ok, "message": reply}))
        if ok:
            await self.loop.run_in_executor(None, self.on_request)
        self.notify()

    async def _feed(self, client: _Client) -> None:
        ws, feed, state = client.ws, client.feed, self.state
        while not ws.closed:
            client.wake.clear()
            now = time.monotonic()
            text = blob = None
            with self.lock:
                if feed.state_due(now, state.version):
                    view = state.view()
                    if feed.track_sent:  # it never changes: once per page is enough
                        del view["track"]
                    feed.track_sent = True
                    points, cursor, reset = state.trajectory.since(feed.cursor)
                    view["type"] = "state"
                    view["trajectory"] = {"reset": reset, "points": points}
                    text = json.dumps(view, separators=(",", ":"), allow_nan=False)
                    feed.sent_state(now, state.version, cursor)
                if state.image is not None and state.image_meta is not None and feed.image_due(now, state.image_id):
                    blob = pack_image(state.image_meta, state.image)
                    feed.sent_image(now, state.image_id)
                wait = feed.wait_s(now, state.version, state.image_id)
            try:
                if text is not None:
                    await ws.send_str(text)
                    self.states_sent += 1
                if blob is not None:
                    await ws.send_bytes(blob)
                    self.images_sent += 1
            except (ConnectionError, RuntimeError):
                return  # the page went
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(client.wake.wait(), timeout=wait)


class FrameTap:
    """The frame stream, subscribed only while a page is open: every subscriber of raw frames costs the capture
    service one more copy of each (tens of MB/s), which nobody should pay for a dashboard nobody looks at."""

    def __init__(self, ctx: ServiceContext, on_frame: Any):
        self.ctx, self.on_frame = ctx, on_frame
        self.lock = threading.Lock()
        self.sub: Subscription | None = None
        self.subscribed = 0  # times a first page opened it

    def want(self, on: bool) -> None:
        with self.lock:
            if on and self.sub is None:
                self.sub = self.ctx.subscribe(Stream.FRAME, self.on_frame)
                self.subscribed += 1
            elif not on and self.sub is not None:
                sub, self.sub = self.sub, None
                sub.close()


# ---------------------------------------------------------------------------------------------------------
# The service


def setup(ctx: ServiceContext) -> None:
    cfg: DashboardConfig = ctx.cfg
    keys = ctx.keys
    lock = threading.Lock()
    track = cfg.load_track()
    state = DashboardState(keys.vehicle, services=[s.value for s in PIPELINE],
                           trajectory_points=cfg.trajectory_points, image_hz=cfg.image_hz,
                           console=ConsoleRequests(cfg.command_timeout_s), track=track)
    if track is not None:
        ctx.log.info("track %s: %d gates drawn", track.name, len(track.gates))
    console_pub = ctx.publisher(Stream.COMMAND, CommandSource.CONSOLE)
    send_lock = threading.Lock()  # one console publication at a time, so their seqs go out in order

    def send_console() -> None:
        with send_lock:
            with lock:
                cmd = state.console_due()
            if cmd is not None:
                console_pub.put(cmd)
                server.notify()

    tap: list[FrameTap] = []  # set below, once the frame handler exists

    def on_viewers(n: int) -> None:
        if tap:
            tap[0].want(n > 0)

    server = WebServer(cfg.host, cfg.port, state, lock, update_hz=cfg.update_hz, image_hz=cfg.image_hz,
                       on_request=send_console, counters=ctx.counters, log=ctx.log, on_viewers=on_viewers)
    ctx.on_stop(server.stop)
    url = server.start()

    def fed(fn: Any) -> Any:
        def handler(msg: Any) -> None:
            with lock:
                fn(msg)
            server.notify()

        return handler

    images = ImageMaker(cfg.image_width, cfg.image_quality, ctx.log)

    def on_frame(frame: Frame) -> None:
        with lock:
            state.on_frame(frame)
            wanted = state.want_image()
        if wanted:
            try:
                made = images.make(frame)
            except MessageError as e:
                ctx.counters.reject(ctx.log, keys.stream(Stream.FRAME), str(e))
                made = None
            if made is not None:
                with lock:
                    state.on_image(made[0], made[1], made[2], frame.header.seq)
        server.notify()

    if cfg.camera:
        tap.append(FrameTap(ctx, on_frame))
        ctx.on_stop(lambda: tap[0].want(False))
        with lock:
            watched = state.viewers > 0
        if watched:  # a page opened while the service was starting
            tap[0].want(True)
    ctx.subscribe(Stream.HAND, fed(state.on_hand))
    ctx.subscribe(Stream.GESTURE, fed(state.on_gesture))
    ctx.subscribe(Stream.COMMAND, fed(state.on_command))
    ctx.subscribe(Stream.TELEMETRY, fed(state.on_telemetry))

    def on_alive(service: str, alive: bool) -> None:
        with lock:
            state.service_alive(service, alive)
        server.notify()

    ctx.watch_alive([s.value for s in Service], on_alive)

    def poll_status() -> None:
        # every status queryable at once, the slowest bounded by the timeout
        statuses = ctx.query_statuses(timeout=max(0.2, cfg.status_poll_s * 0.8))
        with lock:
            for status in statuses:
                state.on_status(status)
        server.notify()

    def poll_arbiter() -> None:
        status = ctx.query_status(Service.ARBITER, timeout=max(0.05, cfg.arbiter_poll_s * 0.8))
        if status is not None:
            with lock:
                state.on_status(status)
            server.notify()

    ctx.every(cfg.status_poll_s, poll_status, "status")
    ctx.every(cfg.arbiter_poll_s, poll_arbiter, "arbiter-status")
    ctx.every(1.0 / COMMAND_RATE_HZ, send_console, "console")

    def details() -> dict[str, Any]:
        with lock:
            pending = state.console.pending
            return {"url": url, "pages": state.viewers, "frames_subscribed": bool(tap and tap[0].sub is not None),
                    "states_sent": server.states_sent,
                    "images_sent": server.images_sent, "images_made": state.image_id,
                    "console_sent": state.console.sent, "console_pending": pending.action.value if pending else ""}

    ctx.status_details(details)
    ctx.log.info("dashboard at %s%s", url, "" if cfg.loopback else
                 " (every interface: open it with this machine's address)" if cfg.host in ("0.0.0.0", "::") else "")


def main(argv: list[str] | None = None) -> int:
    cfg = load(DashboardConfig, argv, "omnirace dashboard",
               "The operator's live web page: the camera with the hand drawn over it, the gesture, the arbiter's "
               "state and demand, the vehicle, its trajectory and every service's health, with HOVER and LAND.")
    if cfg.nice:
        yield_cpu(cfg.nice)
    return run_service(NAME, cfg, cfg.bus, setup)


def yield_cpu(nice: int) -> None:
    """Lower this process's scheduling priority by `nice`. Linux's niceness is per thread and a new thread inherits
    its maker's, so this runs before the bus's threads exist, and renices the few that imports started."""
    level = os.nice(nice)
    with contextlib.suppress(OSError):  # no /proc (not Linux): the calling thread and its children only
        for task in Path("/proc/self/task").iterdir():
            with contextlib.suppress(OSError, ValueError):  # a thread that ended meanwhile
                os.setpriority(os.PRIO_PROCESS, int(task.name), level)
