"""The Foxglove relay's shell: the live bus into `core.Relay`, and its output to the Foxglove app over Foxglove's
WebSocket protocol, served by the SDK (`foxglove-sdk`) on 127.0.0.1:8765 by default. In the app: Open connection
-> Foxglove WebSocket -> ws://127.0.0.1:8765, then import deploy/foxglove/layout.json.

The server is read-only: it advertises no client publishing, no services and no parameters, so a viewer sees the
flight and can change nothing. Frames are subscribed to only while a client is subscribed to the image (every
subscriber of raw frames costs the capture service one more copy of each), and made into JPEG at most
--image-hz.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

from common.bus import BusConfig, Subscription
from common.config import ConfigError, load, option
from common.imaging import ImageMaker
from common.keys import PIPELINE, Service, Stream
from common.messages import Frame, MessageError
from common.service import ServiceContext, StartupError, run_service
from common.track import TrackError, load_track

try:
    import foxglove
except ImportError:  # a core-only install: the service says so in one line at start
    foxglove = None

NAME = Service.FOXGLOVE
DEFAULT_PORT = 8765  # the Foxglove app's default for a WebSocket connection
TICK_S = 0.1  # the periodic outputs' and the frame subscription's check
LOOPBACK = frozenset({"127.0.0.1", "::1", "localhost"})


@dataclass(frozen=True)
class FoxgloveConfig:
    bus: BusConfig = option(factory=BusConfig)
    # ws_ names: a plain --port would share OMNIRACE_PORT with the dashboard, and both would take the same port
    ws_host: str = option("127.0.0.1", "address the WebSocket server listens on; 0.0.0.0 serves other machines "
                                       "too (the protocol has no login: anyone who reaches the port sees the camera)")
    ws_port: int = option(DEFAULT_PORT, "WebSocket port (0 = any free port; the address is logged at start)")
    camera: bool = option(True, "relay the camera image while a client shows it (a subscriber of raw frames costs "
                                "the capture service one more copy of every frame)")
    image_hz: float = option(15.0, "most camera images a second")
    image_width: int = option(0, "downscale images wider than this, in pixels (0 = as captured); the hand's "
                                 "landmarks are drawn at the same scale")
    image_quality: int = option(80, "JPEG quality of images made from raw frames, 1-100")
    track: str = option("", "a race track to show, numbered, in 3-D: a shipped one (short, paper) or a track "
                            "TOML file; none = no track")
    origin: str = option("", "LAT,LON,ALT of the autopilot's home, to place the vehicle on the map "
                             "(/vehicle/fix); none = no map position")
    name: str = option("", "the server's name in the app (none = omnirace <vehicle>)")

    def validate(self) -> None:
        if not self.ws_host or any(c.isspace() for c in self.ws_host):
            raise ConfigError(f"--ws-host {self.ws_host!r} must be an address or a host name")
        if not 0 <= self.ws_port <= 65535:
            raise ConfigError(f"--ws-port {self.ws_port} must be between 0 and 65535")
        if not 0.5 <= self.image_hz <= 60.0:
            raise ConfigError(f"--image-hz {self.image_hz} must be between 0.5 and 60")
        if self.image_width != 0 and not 64 <= self.image_width <= 4096:
            raise ConfigError(f"--image-width {self.image_width} must be 0 (as captured) or 64-4096 pixels")
        if not 1 <= self.image_quality <= 100:
            raise ConfigError(f"--image-quality {self.image_quality} must be between 1 and 100")
        self.gates()
        self.home()

    def gates(self) -> tuple[Any, ...]:
        if not self.track:
            return ()
        try:
            return load_track(self.track).gates
        except TrackError as e:
            raise ConfigError(f"--track: {e}") from None

    def home(self) -> Any:
        if not self.origin or foxglove is None:  # without the SDK, setup says so in one line
            return None
        from services.foxglove.core import Origin

        try:
            return Origin.parse(self.origin)
        except ValueError as e:
            raise ConfigError(f"--origin: {e}") from None


class FrameFeed:
    """The frame stream, subscribed only while someone shows the image."""

    def __init__(self, ctx: ServiceContext, handler: Any):
        self.ctx, self.handler = ctx, handler
        self.lock = threading.Lock()
        self.sub: Subscription | None = None
        self.opened = 0

    def want(self, on: bool) -> None:
        with self.lock:
            if on and self.sub is None:
                self.sub = self.ctx.subscribe(Stream.FRAME, self.handler)
                self.opened += 1
            elif not on and self.sub is not None:
                sub, self.sub = self.sub, None
                sub.close()


def setup(ctx: ServiceContext) -> None:
    if foxglove is None:
        raise StartupError("the Foxglove relay needs the Foxglove SDK: pip install 'omnirace[foxglove]'")
    from services.foxglove.channels import Channels
    from services.foxglove.core import ImagePacer, Relay, Topic

    cfg: FoxgloveConfig = ctx.cfg
    lock = threading.Lock()
    relay = Relay(image_width=cfg.image_width, gates=cfg.gates(), origin=cfg.home(),
                  services=[s.value for s in PIPELINE], services_state="gone")
    context = foxglove.Context()
    channels = Channels(context)
    try:
        server = foxglove.start_server(name=cfg.name or f"omnirace {ctx.keys.vehicle}", host=cfg.ws_host,
                                       port=cfg.ws_port, context=context)
    except Exception as e:  # the SDK raises its own error type for a port in use or a bad address
        raise StartupError(f"cannot serve Foxglove's WebSocket on {cfg.ws_host}:{cfg.ws_port}: {e} "
                           "(another relay? choose another --ws-port)") from None
    ctx.on_stop(server.stop)
    shown = cfg.ws_host if ":" not in cfg.ws_host else f"[{cfg.ws_host}]"
    url = f"ws://{shown}:{server.port}"
    images = ImageMaker(cfg.image_width, cfg.image_quality, ctx.log)
    pacer = ImagePacer(cfg.image_hz)
    made = {"images": 0}

    def emit(outputs: list[Any]) -> None:
        if outputs:
            channels.log(outputs)

    def on_frame(frame: Frame) -> None:
        now = time.monotonic()
        with lock:
            relay.frame_seen(frame, now)
        if not channels.wanted(Topic.IMAGE, Topic.CALIBRATION) or not pacer.take(now):
            return
        try:
            image = images.make(frame)
        except MessageError as e:
            ctx.counters.reject(ctx.log, ctx.keys.stream(Stream.FRAME), str(e))
            return
        if image is None:
            return
        with lock:
            out = relay.image(frame, *image)
        made["images"] += 1
        emit(out)

    def handled(fn: Any) -> Any:
        def handler(msg: Any) -> None:
            with lock:
                out = fn(msg, time.monotonic())
            emit(out)

        return handler

    ctx.subscribe(Stream.HAND, handled(relay.hand))
    ctx.subscribe(Stream.GESTURE, handled(relay.gesture))
    ctx.subscribe(Stream.TELEMETRY, handled(relay.telemetry))
    ctx.subscribe(Stream.COMMAND, handled(relay.command))
    frames = FrameFeed(ctx, on_frame) if cfg.camera else None
    if frames is not None:
        ctx.on_stop(lambda: frames.want(False))

    def on_alive(service: str, alive: bool) -> None:
        with lock:
            relay.alive(service, alive)

    ctx.watch_alive([s.value for s in Service if s is not NAME], on_alive)

    def tick() -> None:
        if frames is not None:
            frames.want(channels.wanted(Topic.IMAGE, Topic.CALIBRATION))
        with lock:
            out = relay.tick(time.monotonic())
        emit(out)

    ctx.every(TICK_S, tick, "tick")

    def details() -> dict[str, Any]:
        return {"url": url, "watched": sorted(t for t in channels.channels if channels.wanted(t)),
                "frames_subscribed": frames is not None and frames.sub is not None,
                "images_made": made["images"], "logged": {k: v for k, v in channels.logged.items() if v}}

    ctx.status_details(details)
    exposed = "" if cfg.ws_host in LOOPBACK else " (not loopback: anyone who reaches this port sees the camera)"
    ctx.log.info("Foxglove WebSocket at %s%s; the layout: deploy/foxglove/layout.json", url, exposed)


def main(argv: list[str] | None = None) -> int:
    cfg = load(FoxgloveConfig, argv, "omnirace foxglove",
               "Relay the live bus to the Foxglove app over Foxglove's WebSocket protocol: the camera with the "
               "hand's landmarks and gesture, the palm's pose, the vehicle's pose, path and state, the race "
               "track, the demand and every service's health, in Foxglove's own message types. Connect the app "
               f"to ws://127.0.0.1:{DEFAULT_PORT} and import deploy/foxglove/layout.json.")
    return run_service(NAME, cfg, cfg.bus, setup)
