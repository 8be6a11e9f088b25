"""The bus's subscription worker: hostile payloads and lying clocks are counted and dropped, the worker goes on.

Unit tests drive the worker with a scripted channel (what zenoh's handler channel gives it); the service tests
put the same payloads on a key of the in-memory mesh, through the same receive path, to a service on the
runtime and ask its status. (tests/test_contract.py does the same to a real process on a real Zenoh key.)
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

import msgspec
import pytest
import zenoh

from common.bus import Bus, BusConfig, untimely
from common.keys import Stream
from common.memory import MemoryMesh
from common.messages import Hand, Header, ServiceState, encode, new_header
from common.service import RuntimeContext, ServiceContext
from tests import echo_service

DEEP = b"\x81\xa3zzz" + b"\x91" * 1000 + b"\xc0"  # 1 kB: one nested array per level, past msgspec's recursion
DAY = 86400.0


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    def __init__(self, data: bytes):
        self.payload = _Payload(data)


class ScriptedChannel:
    """zenoh's handler channel as the worker sees it: `recv()` blocks for the next sample; ZError once closed."""

    def __init__(self) -> None:
        self._q: queue.Queue[Any] = queue.Queue()

    def put(self, data: bytes) -> None:
        self._q.put(_Sample(data))

    def raise_in_recv(self, exc: BaseException) -> None:
        self._q.put(exc)

    def close(self) -> None:
        self._q.put(zenoh.ZError("closed"))

    def recv(self) -> Any:
        item = self._q.get(timeout=30)
        if isinstance(item, BaseException):
            raise item
        return item


def _bus() -> Bus:
    return Bus(session=None, cfg=BusConfig(vehicle="test"), logger=logging.getLogger("test.bus"))  # type: ignore[arg-type]


def _hand(seq: int, **header: Any) -> Hand:
    h = new_header("test", seq)
    return Hand(header=msgspec.structs.replace(h, **header) if header else h, detected=False)


def _worker(bus: Bus, channel: ScriptedChannel, handler) -> threading.Thread:
    bus._start_worker("sub-test", channel, "omnirace/test/hand", Hand, handler)
    return bus._threads[-1]


def _until(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def test_a_deeply_nested_payload_is_rejected_and_the_worker_takes_the_next_message():
    bus, ch, got = _bus(), ScriptedChannel(), []
    worker = _worker(bus, ch, got.append)
    ch.put(DEEP)
    ch.put(encode(_hand(1)))
    _until(lambda: got)
    assert [h.header.seq for h in got] == [1]
    assert worker.is_alive()
    assert bus.counters.received == 2 and bus.counters.rejected == 1 and bus.counters.errors == 0
    assert "nested" in bus.counters.last_error
    ch.close()
    worker.join(5)
    assert not worker.is_alive()


def test_messages_without_a_time_or_from_the_future_never_reach_the_handler():
    bus, ch, got = _bus(), ScriptedChannel(), []
    worker = _worker(bus, ch, got.append)
    now = time.time()
    lying = [
        _hand(1, capture_time=0.0, stamps={}),  # a default Header(): skips every staleness check downstream
        _hand(2, capture_time=now + DAY, stamps={"test": now + DAY}),
        _hand(3, capture_time=now + 2.0, stamps={"test": now + 2.0}),
        _hand(4, stamps={"test": now, "handpose": now + DAY}),  # a later stage's clock lies
        _hand(5, stamps={"test": 0.0}),
        Hand(detected=False),
    ]
    for h in lying:
        ch.put(encode(h))
    ch.put(encode(_hand(6)))
    _until(lambda: got)
    assert [h.header.seq for h in got] == [6]
    assert bus.counters.rejected == len(lying) and bus.counters.errors == 0
    assert worker.is_alive()
    ch.close()


def test_the_clock_skew_allowed_is_the_configured_one():
    now = 1_800_000_000.0
    h = Header(seq=1, capture_time=now + 0.2, stamps={"capture": now + 0.2})
    assert untimely(h, now, 0.25) == ""
    assert untimely(h, now, 0.1) != ""
    assert untimely(Header(seq=1, capture_time=now - 3600, stamps={"capture": now - 3600}), now, 0.25) == ""


def test_an_exception_anywhere_in_the_loop_is_counted_and_the_worker_goes_on():
    bus, ch, got = _bus(), ScriptedChannel(), []

    def handler(h: Hand) -> None:
        if h.header.seq == 1:
            raise RecursionError("a handler that recursed too deep")
        got.append(h)

    worker = _worker(bus, ch, handler)
    ch.put(encode(_hand(1)))
    ch.raise_in_recv(RuntimeError("the channel hiccuped"))
    ch.put(encode(_hand(2)))
    _until(lambda: got)
    assert [h.header.seq for h in got] == [2]
    assert bus.counters.errors == 2 and worker.is_alive()
    ch.close()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_the_watchdog_degrades_the_service_when_a_worker_stops_anyway():
    bus, ch = _bus(), ScriptedChannel()
    ctx = RuntimeContext("echo", None, bus, threading.Event(), logging.getLogger("test.svc"))
    ctx.state = ServiceState.RUNNING
    worker = _worker(bus, ch, lambda h: None)
    ctx.check_workers()
    assert ctx.state is ServiceState.RUNNING
    ch.raise_in_recv(SystemExit(3))  # what no `except Exception` catches: the thread ends
    worker.join(5)
    assert not worker.is_alive()
    ctx.check_workers()
    st = ctx.status(time.time())
    assert st.state is ServiceState.DEGRADED
    assert "sub-test" in st.last_error and st.details["dead_workers"] == ["sub-test"]


def test_a_closing_bus_is_not_degraded_by_its_workers_ending():
    bus, ch = _bus(), ScriptedChannel()
    ctx = RuntimeContext("echo", None, bus, threading.Event(), logging.getLogger("test.svc"))
    ctx.state = ServiceState.RUNNING
    worker = _worker(bus, ch, lambda h: None)
    bus.closing = True
    ch.close()
    worker.join(5)
    ctx.check_workers()
    assert ctx.state is ServiceState.RUNNING


def test_a_service_keeps_hearing_its_key_after_hostile_and_lying_payloads():
    now = time.time()
    hostile = [
        DEEP,
        b"\x81\xa6header\x81\xa3zzz" + b"\x91" * 100_000 + b"\xc0",
        encode(_hand(1, capture_time=now + DAY, stamps={"test": now + DAY})),
        encode(Hand(detected=False)),  # capture time 0
    ]
    with MemoryMesh() as mesh:
        gestures = mesh.spy(Stream.GESTURE)
        ctx = mesh.start("echo", echo_service.EchoConfig(), echo_service.setup)
        before = mesh.status("echo")
        for i, data in enumerate(hostile):
            mesh.put(Stream.HAND, data)
            _until(lambda i=i: mesh.status("echo").received >= before.received + i + 1)  # one at a time: latest-only
        seq = 4242
        mesh.put(Stream.HAND, encode(_hand(seq)))
        assert gestures.wait(lambda g: g.header.seq == seq, 10) is not None, "no answer to a valid hand"
        after = mesh.status("echo")
        answers = [g.header.seq for g in gestures.messages]
        assert not ctx.stop.is_set()
    assert seq in answers and 1 not in answers, answers
    assert after.state is ServiceState.RUNNING
    assert after.rejected - before.rejected == len(hostile), after
    assert after.errors == before.errors


WORKER_ENDING_SEQ = 666


def _crashing_setup(ctx: ServiceContext) -> None:
    def on_hand(hand: Hand) -> None:
        if hand.header.seq == WORKER_ENDING_SEQ:
            raise SystemExit  # a BaseException: past the worker's `except Exception`, the thread ends
    ctx.subscribe(Stream.HAND, on_hand)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_the_runtime_reports_degraded_when_a_worker_ends():
    with MemoryMesh() as mesh:
        ctx = mesh.start("echo", echo_service.EchoConfig(), _crashing_setup)
        assert mesh.status("echo").state is ServiceState.RUNNING
        mesh.put(Stream.HAND, encode(_hand(WORKER_ENDING_SEQ)))
        deadline = time.monotonic() + 20
        while (st := mesh.status("echo")).state is not ServiceState.DEGRADED:
            assert time.monotonic() < deadline, f"never degraded: {st}"
            time.sleep(0.05)  # the watchdog's period: polled, as `omnirace status` would
        assert not ctx.stop.is_set()
    assert "sub-hand" in st.last_error and st.details["dead_workers"] == ["sub-hand"], st
