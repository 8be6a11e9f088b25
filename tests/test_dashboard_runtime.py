"""What the dashboard needs of the runtime, on both transports: status queries of other services and a
subscription that ends before the service does; then the dashboard's shell on the in-memory mesh with the real
arbiter: its health from their status, the grammar's progress, the track, and frames only while a page is open."""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from common.bus import Bus, BusConfig, Transport, find_free_port_base, open_session
from common.keys import Service, Stream
from common.memory import Hub, MemoryBus, MemoryMesh
from common.messages import (
    ColorFormat,
    Frame,
    Gesture,
    GestureLabel,
    ServiceState,
    ServiceStatus,
    encode,
    new_header,
)
from common.track import load_track

WAIT_S = 5.0


class Inbox:
    """Messages a subscription handed over, in order, with a wait for one."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.seqs: list[int] = []

    def __call__(self, msg: Any) -> None:
        with self.cond:
            self.seqs.append(msg.header.seq)
            self.cond.notify_all()

    def wait_for(self, seq: int) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: seq in self.seqs, WAIT_S)


def gesture(seq: int, label: GestureLabel = GestureLabel.OKAY) -> Gesture:
    return Gesture(header=new_header("gesture", seq), label=label, confidence=0.95, hand_detected=True)


def status(service: str) -> ServiceStatus:
    return ServiceStatus(header=new_header(service, 1), service=service, vehicle="test", state=ServiceState.RUNNING,
                         pid=4242, uptime=3.0, received=12, published=34)


@contextlib.contextmanager
def transport(kind: str) -> Iterator[tuple[Transport, Any]]:
    """(a transport, a function declaring a status queryable answering bytes on it)."""
    if kind == "memory":
        hub = Hub()
        bus = MemoryBus(hub, BusConfig(vehicle="test"))
        try:
            yield bus, lambda key, data: hub.declare_queryable(key, lambda: data)
        finally:
            bus.closing = True
            bus.close()
        return
    cfg = BusConfig.of_this_user(vehicle="test", port_base=find_free_port_base())
    with open_session(cfg, None) as session:
        bus = Bus(session, cfg)
        queryables = []

        def declare(key: str, data: bytes) -> None:
            queryables.append(session.declare_queryable(key, lambda q: q.reply(key, data)))

        yield bus, declare
        bus.closing = True


@pytest.mark.parametrize("kind", ["memory", "zenoh"])
def test_a_closed_subscription_hears_nothing_more_and_its_ended_worker_is_not_dead(kind):
    with transport(kind) as (bus, _):
        closed, kept = Inbox(), Inbox()
        sub = bus.subscribe(Stream.GESTURE, closed)
        bus.subscribe(Stream.GESTURE, kept)
        pub = bus.publisher(Stream.GESTURE)
        assert pub.wait_matched(WAIT_S)
        pub.put(gesture(1))
        assert closed.wait_for(1) and kept.wait_for(1)
        sub.close()
        assert sub.thread is not None and not sub.thread.is_alive()
        assert bus.dead_workers() == [], "a subscription closed on purpose must not degrade the service"
        pub.put(gesture(2))
        assert kept.wait_for(2)  # delivered to the subscription still open...
        assert closed.seqs == [1]  # ...and not to the closed one
        sub.close()  # twice is harmless


@pytest.mark.parametrize("kind", ["memory", "zenoh"])
def test_status_queries_get_every_service_and_count_a_reply_that_does_not_decode(kind):
    with transport(kind) as (bus, declare):
        declare(bus.keys.status("alpha"), encode(status("alpha")))
        declare(bus.keys.status("beta"), encode(status("beta")))
        declare(bus.keys.status("liar"), b"\x93not a status")
        got = bus.query_statuses(timeout=2.0)
        assert sorted(s.service for s in got) == ["alpha", "beta"]
        assert bus.counters.rejected == 1 and "status/liar" in bus.counters.last_error
        one = bus.query_status("beta", timeout=2.0)
        assert one is not None and (one.service, one.pid, one.received) == ("beta", 4242, 12)
        assert bus.query_status("gamma", timeout=0.5) is None


# ---------------------------------------------------------------------------------------------------------
# The dashboard's shell on the in-memory mesh

aiohttp = pytest.importorskip("aiohttp", reason="the dashboard's web server needs aiohttp (omnirace[dashboard])")


def until(pred, timeout: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)  # polling a condition another thread makes true
    return True


def test_the_dashboard_shows_the_arbiters_grammar_progress_the_track_and_taps_frames_only_for_a_page():
    from services.arbiter.main import ArbiterConfig
    from services.arbiter.main import setup as arbiter_setup
    from services.dashboard.main import DashboardConfig
    from services.dashboard.main import setup as dashboard_setup

    with MemoryMesh() as mesh:
        mesh.start(Service.ARBITER, ArbiterConfig(), arbiter_setup)
        dash = mesh.start(Service.DASHBOARD, DashboardConfig(port=0, track="short", status_poll_s=0.3,
                                                              arbiter_poll_s=0.1), dashboard_setup)
        url = mesh.status(Service.DASHBOARD).details["url"]

        async def get_state(http: Any) -> dict:
            async with http.get(url + "state.json") as r:
                return await r.json()

        async def wait_state(http: Any, pred: Any, what: str) -> dict:
            deadline = time.monotonic() + WAIT_S
            while True:
                s = await get_state(http)
                if pred(s):
                    return s
                assert time.monotonic() < deadline, f"the dashboard never showed {what}: {json.dumps(s)[:2000]}"
                await asyncio.sleep(0.05)

        async def go() -> None:
            async with aiohttp.ClientSession() as http:
                # the arbiter's health and grammar, from its status (asked for through the runtime)
                s = await wait_state(http, lambda s: s["arbiter"] and s["arbiter"]["grammar"], "the grammar")
                arbiter = next(x for x in s["services"] if x["name"] == "arbiter")
                assert arbiter["health"] == "ok" and arbiter["state"] == "running"
                assert s["arbiter"]["grammar"]["rules"] == [["okay → thumbs_up", "arm"]]
                assert s["arbiter"]["grammar"]["sequence"] == []
                shipped = load_track("short")
                assert [g["centre"] for g in s["track"]["gates"]] == [list(g.position_ned[:2]) for g in shipped.gates]

                # okay held past the grammar's hold (at the camera's rate): half of okay -> thumbs_up
                for seq in range(1, 19):
                    mesh.put(Stream.GESTURE, gesture(seq))
                    await asyncio.sleep(1 / 30)  # the camera's pace, not a wait for anything
                s = await wait_state(http, lambda s: s["arbiter"]["grammar"]["sequence"] == ["okay"],
                                     "okay counted")
                assert s["arbiter"]["grammar"]["next"] == {"thumbs_up": "arm"}
                assert 0.0 < s["arbiter"]["grammar"]["window_s"] <= 2.0

                # frames: none subscribed without a page; with one, images; after it, none again
                assert not mesh.status(Service.DASHBOARD).details["frames_subscribed"]
                async with http.ws_connect(url + "ws") as ws:
                    seq = 0
                    while True:
                        seq += 1
                        mesh.put(Stream.FRAME, Frame(header=new_header("capture", seq), source="test", width=4,
                                                     height=2, color_format=ColorFormat.JPEG, jpeg=b"\xff\xd8img"))
                        try:
                            msg = await ws.receive(timeout=0.1)
                        except TimeoutError:
                            assert seq < 100, "no image for the page"
                            continue
                        if msg.type is aiohttp.WSMsgType.BINARY:
                            assert msg.data.endswith(b"\xff\xd8img")
                            break
                    assert mesh.status(Service.DASHBOARD).details["frames_subscribed"]

        asyncio.run(asyncio.wait_for(go(), 30.0))
        assert until(lambda: not mesh.status(Service.DASHBOARD).details["frames_subscribed"]), \
            "frames still subscribed with no page open"
        dash.check_workers()  # what the watchdog does twice a second
        assert mesh.status(Service.DASHBOARD).state is ServiceState.RUNNING
