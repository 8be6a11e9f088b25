"""`omnirace bench foxglove`: does the Foxglove relay, with a client watching every channel, cost the pipeline
anything?

Each round flies the end-to-end bench's pipeline once (`tools.bench.e2e`: frames of a real video through capture
-> handpose -> gesture -> arbiter -> flightlink -> MAVLink to the simulated ArduCopter, six processes, timed at the
wire) and measures three windows: without the relay, with `omnirace foxglove` running and a client subscribed to
every channel it advertises (the camera image included, so the relay subscribes to frames and makes JPEGs), and
without it again. The two windows without it give the round's noise; the ratio is the window with it over the
two without, the median of the rounds'.

The client speaks Foxglove's WebSocket protocol (subprotocol foxglove.sdk.v1) as the app does, with aiohttp's
client; it only counts what arrives.
"""

from __future__ import annotations

import asyncio
import importlib.util
import json
import logging
import math
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError, option
from common.keys import Service
from common.process import ServiceStartError
from tools.bench.e2e import (
    DEFAULT_VIDEO,
    cpu_seconds,
    extract_frames,
    fmt,
    measure,
    pipeline,
    say,
    summary_ms,
)
from tools.options import needs, parse

SUBPROTOCOL = "foxglove.sdk.v1"
READY_S = 30.0  # the client must have had a camera image by then
IMAGE_TOPIC = "/camera/image"


class Client:
    """A Foxglove client subscribed to every channel of the relay at `port`, on a thread of its own, while the
    block runs; entering returns once a camera image has arrived."""

    def __init__(self, port: int):
        self.port = port
        self.ready = threading.Event()
        self.stop = threading.Event()
        self.error = ""
        self.counts: dict[str, int] = {}
        self.bytes = 0
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="foxglove-client", daemon=True)

    def __enter__(self) -> Client:
        self.thread.start()
        if not self.ready.wait(READY_S) or self.error:
            self.stop.set()
            raise RuntimeError(f"the Foxglove client got no camera image within {READY_S:g} s"
                               f"{': ' + self.error if self.error else ''}")
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop.set()
        self.thread.join(10.0)
        if self.error and exc[0] is None:
            raise RuntimeError(f"the Foxglove client failed while it was measured: {self.error}")

    def snapshot(self) -> tuple[float, dict[str, int]]:
        return time.monotonic(), dict(self.counts)

    async def _run(self) -> None:
        import aiohttp

        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(f"ws://127.0.0.1:{self.port}",
                                                                        protocols=[SUBPROTOCOL]) as ws:
                topics: dict[int, str] = {}
                while not self.stop.is_set():
                    try:
                        msg = await ws.receive(timeout=0.25)
                    except TimeoutError:
                        continue
                    if msg.type is aiohttp.WSMsgType.TEXT:
                        op = json.loads(msg.data)
                        if op.get("op") == "advertise":
                            subs = [{"id": len(topics) + i + 1, "channelId": c["id"]}
                                    for i, c in enumerate(op["channels"])]
                            for s, c in zip(subs, op["channels"], strict=True):
                                topics[s["id"]] = c["topic"]
                            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    elif msg.type is aiohttp.WSMsgType.BINARY:
                        topic = topics.get(int.from_bytes(msg.data[1:5], "little"), "?")
                        self.counts[topic] = self.counts.get(topic, 0) + 1
                        self.bytes += len(msg.data)
                        if topic == IMAGE_TOPIC:
                            self.ready.set()
                    else:
                        raise RuntimeError("the relay closed the connection")
        except Exception as e:  # said by the measuring thread
            self.error = f"{type(e).__name__}: {e}"
            self.ready.set()


@dataclass
class Round:
    before: list[float]  # glass-to-MAVLink, seconds
    with_client: list[float]
    after: list[float]
    rates: dict[str, float]  # messages a second the client got, by topic
    relay_cpu: float  # share of one core
    load: tuple[float, float, float]


def _glass(res: Any) -> list[float]:
    return [t.written - t.capture for t in res.traces]


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def one_round(frames: Path, ns: Any) -> Round:
    with pipeline(frames, ns.fps, ns.min_confidence) as (rig, _op, watch):
        say(f"without the relay: measuring {ns.seconds:g} s ...")
        before = measure(rig, watch, ns.seconds)
        port = free_port()
        relay = rig.start(Service.FOXGLOVE, "--ws-port", str(port), "--image-width", str(ns.image_width))
        with Client(port) as client:
            say(f"with the relay and a client on every channel: measuring {ns.seconds:g} s ...")
            t0, c0 = client.snapshot()
            cpu0 = cpu_seconds(relay.proc.pid)
            during = measure(rig, watch, ns.seconds)
            t1, c1 = client.snapshot()
            cpu = (cpu_seconds(relay.proc.pid) - cpu0) / (t1 - t0)
        relay.terminate()
        del rig.procs[Service.FOXGLOVE]
        say(f"without the relay again: measuring {ns.seconds:g} s ...")
        after = measure(rig, watch, ns.seconds)
    rates = {k: (v - c0.get(k, 0)) / (t1 - t0) for k, v in c1.items()}
    return Round(_glass(before), _glass(during), _glass(after), rates, cpu, os.getloadavg())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def figures(rounds: list[Round]) -> dict[str, Any]:
    ratios, noise = [], []
    for r in rounds:
        off = _median(r.before + r.after)
        ratios.append(_median(r.with_client) / off if off > 0 else float("nan"))
        first = _median(r.before)
        noise.append(_median(r.after) / first if first > 0 else float("nan"))
    finite = [x for x in ratios if math.isfinite(x)]
    spread = max((abs(x - 1.0) for x in noise if math.isfinite(x)), default=float("nan"))
    ratio = statistics.median(finite) if finite else float("nan")
    return {"rounds": len(rounds), "without_ms": summary_ms([v for r in rounds for v in r.before + r.after]),
            "with_client_ms": summary_ms([v for r in rounds for v in r.with_client]), "round_ratios": ratios,
            "ratio_median": ratio, "noise_ratios": noise, "noise_max_deviation": spread,
            "within_noise": math.isfinite(ratio) and math.isfinite(spread) and abs(ratio - 1.0) <= spread,
            "client_rates": [r.rates for r in rounds], "relay_cpu_share": [r.relay_cpu for r in rounds],
            "load": [list(r.load) for r in rounds]}


def report(figs: dict[str, Any], ns: Any, load_start: tuple[float, ...]) -> None:
    say("")
    say(f"omnirace bench foxglove: {figs['rounds']} round(s) at {ns.fps:g} fps, each a flight with three "
        f"{ns.seconds:g} s windows (without, with the relay and a client on every channel, without again)")
    say(f"  glass-to-MAVLink without the relay      {fmt(figs['without_ms'])}")
    say(f"  glass-to-MAVLink with it and a client   {fmt(figs['with_client_ms'])}")
    say(f"  ratio with / without at the median      {figs['ratio_median']:.3f}x, the median of the rounds' "
        f"({', '.join(f'{x:.3f}' for x in figs['round_ratios'])})")
    say(f"  noise: each round's second window without over its first: "
        f"{', '.join(f'{x:.3f}' for x in figs['noise_ratios'])} (largest deviation "
        f"{100 * figs['noise_max_deviation']:.1f} %)")
    for i, rates in enumerate(figs["client_rates"], start=1):
        shown = ", ".join(f"{k} {v:.1f}" for k, v in sorted(rates.items()) if v > 0)
        say(f"  round {i}: the client got (messages/s) {shown}; the relay used "
            f"{100 * figs['relay_cpu_share'][i - 1]:.0f}% of one core")
    loads = "; ".join(" ".join(f"{v:.2f}" for v in la) for la in figs["load"])
    say(f"  machine: {os.cpu_count()} cores, load average (1, 5, 15 min) {' '.join(f'{v:.2f}' for v in load_start)} "
        f"at the start, after each round {loads} (other processes share these cores)")
    verdict = "within" if figs["within_noise"] else "NOT within"
    say(f"  verdict: the relay's effect ({100 * (figs['ratio_median'] - 1):+.1f} %) is {verdict} the noise of the "
        f"runs without it ({100 * figs['noise_max_deviation']:.1f} %)")


@dataclass(frozen=True)
class FoxgloveBenchConfig:
    video: Path = option(DEFAULT_VIDEO, "a video with one hand")
    fps: float = option(30.0, "capture rate (the video's frames replayed at it)")
    seconds: float = option(10.0, "measured time of each window (after a 2 s warm-up each)")
    rounds: int = option(3, "flights, each with freshly started services; the ratio is the median of the rounds'")
    min_confidence: float = option(0.5, "gesture threshold and grammar min_confidence for the run (as bench e2e)")
    image_width: int = option(0, "the relay's --image-width (0 = as captured)")
    json: Path | None = option(None, "also write the figures to this JSON file")

    def validate(self) -> None:
        if not self.video.is_file():
            raise ConfigError(f"--video {self.video}: no such file")
        if not 1 <= self.fps <= 120 or self.seconds <= 0 or not 1 <= self.rounds <= 20:
            raise ConfigError("--fps must be 1..120, --seconds positive and --rounds 1..20")
        for module in ("foxglove", "aiohttp"):
            if importlib.util.find_spec(module) is None:
                raise ConfigError(f"bench foxglove {needs(module)}")


def main(argv: list[str] | None = None) -> int:
    _p, ns = parse(FoxgloveBenchConfig, "bench foxglove", argv, __doc__, raw_description=True)
    logging.basicConfig(level=logging.WARNING)
    load_start = os.getloadavg()
    rounds: list[Round] = []
    with tempfile.TemporaryDirectory(prefix="omnirace-fxbench-") as tmp:
        frames = Path(tmp) / "frames"
        frames.mkdir()
        say(f"{extract_frames(ns.video, frames)} frames of {ns.video.name}")
        try:
            for r in range(ns.rounds):
                say(f"round {r + 1} of {ns.rounds}")
                rounds.append(one_round(frames, ns))
        except (AssertionError, ServiceStartError) as e:
            sys.stderr.write(f"omnirace bench foxglove: the pipeline did not fly: {e}\n")
            return 1
        except RuntimeError as e:  # the relay or its client
            sys.stderr.write(f"omnirace bench foxglove: {e}\n")
            return 1
    figs = figures(rounds)
    report(figs, ns, load_start)
    if ns.json is not None:
        ns.json.write_text(json.dumps({"fps": ns.fps, "seconds": ns.seconds, **figs}, indent=2, default=str))
    return 0
