"""The RC service shell: a stick device read at a fixed rate, the `RcPilot` core, `Command` out at a steady
rate on `command/rc`. flightlink flies it in LOITER through RC override when started with `--control rc`: the
sticks' demand becomes a body-frame set-point here and PWM there, so flightlink's gate, consent, silence rules
and envelope hold for this source as for the gesture pipeline's."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from common.bus import BusConfig
from common.config import ConfigError, load, option
from common.keys import Service, Stream
from common.messages import CommandSource, Telemetry, new_header
from common.service import ServiceContext, run_service
from services.rc.core import GestureRules, Rates, RcPilot, StickGestures, StickMap
from services.rc.devices import StickDevice, open_device, parse_axes, parse_buttons

NAME = Service.RC
BURST = 10


@dataclass(frozen=True)
class RcConfig:
    bus: BusConfig = option(factory=BusConfig)
    device: str = option("joystick:0", "the sticks: joystick[:N] (a gamepad or an RC transmitter in USB joystick "
                                       "mode), recorded:FILE (a stick log CSV) or synthetic (a fixed script)")
    axes: str = option("0,1,3,4", "the joystick's axis numbers for left x, left y, right x, right y (an Xbox "
                                  "pad under SDL: 0,1,3,4; many RC transmitters: 3,2,0,1)")
    buttons: str = option("", "joystick buttons for actions, e.g. arm=0,land=1 (stick gestures work without)")
    read_hz: float = option(50.0, "how often the device is read, Hz")
    rate_hz: float = option(20.0, "minimum Command rate, Hz (flightlink treats silence as failure: >= 20)")
    max_rate_hz: float = option(100.0, "most Commands a second on changes, on average")
    sticks: StickMap = option(factory=StickMap)
    rates: Rates = option(factory=Rates)
    gestures: GestureRules = option(factory=GestureRules)

    def validate(self) -> None:
        if not 20.0 <= self.rate_hz <= 200.0:
            raise ConfigError(f"--rate-hz {self.rate_hz}: must be 20..200 (silence on the command key means failure)")
        if not 10.0 <= self.read_hz <= 500.0:
            raise ConfigError(f"--read-hz {self.read_hz}: must be 10..500")
        if not 30.0 <= self.max_rate_hz <= 1000.0:
            raise ConfigError(f"--max-rate-hz {self.max_rate_hz}: must be 30..1000")
        try:
            parse_axes(self.axes)
            parse_buttons(self.buttons)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.device.partition(":")[0] not in ("joystick", "recorded", "synthetic"):
            raise ConfigError(f"--device {self.device!r}: expected joystick[:N], recorded:FILE or synthetic")


def make_setup(open_: Callable[[RcConfig], StickDevice] | None = None) -> Callable[[ServiceContext], None]:
    """The service's setup; `open_` replaces the configured device (the study's virtual RC pilot)."""

    def setup(ctx: ServiceContext) -> None:
        cfg: RcConfig = ctx.cfg
        device = open_(cfg) if open_ is not None else open_device(cfg.device, cfg.axes, cfg.buttons)
        ctx.on_stop(device.close)
        core = RcPilot(cfg.sticks, cfg.rates, StickGestures(cfg.gestures))
        lock = threading.RLock()
        out = ctx.steady(Stream.COMMAND, CommandSource.RC, period_s=1.0 / cfg.rate_hz, max_hz=cfg.max_rate_hz,
                         burst=BURST, make_message=lambda: core.command(new_header(NAME, ctx.next_seq())),
                         lock=lock, name="command")
        observe = getattr(device, "observe", None)
        t0 = time.monotonic()
        gone = threading.Event()

        def on_telemetry(t: Telemetry) -> None:
            if observe is not None:
                observe(t)
            with lock:
                if core.on_telemetry(t):
                    out.changed()

        def poll() -> None:
            if gone.is_set():
                return
            now = time.monotonic() - t0
            s = device.read(now)
            if s is None:
                gone.set()
                ctx.log.warning("the stick device has gone: no more Commands (flightlink hovers, then lands)")
                ctx.stop.set()
                return
            with lock:
                if core.on_sticks(s, now):
                    out.changed()

        ctx.subscribe(Stream.TELEMETRY, on_telemetry)
        ctx.every(1.0 / cfg.read_hz, poll, name="sticks")

        def details() -> dict[str, Any]:
            with lock:
                return {**core.status(), "device": cfg.device if open_ is None else "injected"}

        ctx.status_details(details)

    return setup


def main(argv: list[str] | None = None) -> int:
    cfg = load(RcConfig, argv, "omnirace rc",
               "Fly with a gamepad or an RC transmitter in USB joystick mode (the paper's remote-controller "
               "baseline). Sticks in Mode 2 by default; throttle down + yaw right held 2 s arms, throttle up "
               "takes off, throttle down + yaw left on the ground disarms. Publishes Command on command/rc; "
               "start flightlink with --control rc to fly it in LOITER through RC override.")
    return run_service(NAME, cfg, cfg.bus, make_setup())

