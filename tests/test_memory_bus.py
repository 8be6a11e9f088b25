"""The in-memory transport and the runtime on it: the Zenoh bus's delivery semantics (latest-only, FIFO), the
same receive path (decode, times, sender, counting), liveliness, the steady publisher, a service's lifecycle."""

from __future__ import annotations

import threading
import time
from typing import Any

import msgspec
import pytest

from common.keys import Stream
from common.memory import MemoryMesh, key_matches
from common.messages import (
    Command,
    CommandSource,
    Gesture,
    GestureLabel,
    Hand,
    ServiceState,
    encode,
    new_header,
)
from common.service import ServiceContext, StartupError

DAY = 86400.0
DEEP = b"\x81\xa3zzz" + b"\x91" * 1000 + b"\xc0"


def _hand(seq: int, **header: Any) -> Hand:
    h = new_header("test", seq)
    return Hand(header=msgspec.structs.replace(h, **header) if header else h, detected=False)


def _command(seq: int, source: CommandSource = CommandSource.ARBITER) -> Command:
    return Command(header=new_header("test", seq), source=source)


def _until(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.002)


@pytest.fixture
def memory():
    with MemoryMesh() as m:
        yield m


def test_key_expressions_match_like_zenoh():
    assert key_matches("omnirace/v/command/*", "omnirace/v/command/arbiter")
    assert not key_matches("omnirace/v/command/*", "omnirace/v/command")
    assert not key_matches("omnirace/v/hand", "omnirace/v/hand/x")
    assert key_matches("omnirace/v/**", "omnirace/v/alive/arbiter") and key_matches("omnirace/**", "omnirace")
    assert not key_matches("omnirace/v/alive/*", "omnirace/w/alive/arbiter")


def test_a_slow_handler_of_a_latest_only_stream_sees_the_newest_sample_not_a_queue(memory):
    entered, release, got = threading.Event(), threading.Event(), []

    def slow(h: Hand) -> None:
        got.append(h.header.seq)
        entered.set()
        release.wait(10)

    memory.bus.subscribe(Stream.HAND, slow)
    memory.put(Stream.HAND, _hand(1))
    assert entered.wait(5)
    for seq in range(2, 11):
        memory.put(Stream.HAND, _hand(seq))
    release.set()
    _until(lambda: got[-1] == 10)
    assert got == [1, 10]
    assert memory.bus.counters.received == 2  # the replaced samples never reached the receive path


def test_a_reliable_stream_delivers_every_sample_in_order(memory):
    entered, release, got = threading.Event(), threading.Event(), []

    def slow(c: Command) -> None:
        got.append(c.header.seq)
        entered.set()
        release.wait(10)

    memory.bus.subscribe(Stream.COMMAND, slow)
    pub = memory.bus.publisher(Stream.COMMAND, CommandSource.ARBITER)
    pub.put(_command(1))
    assert entered.wait(5)
    sender = threading.Thread(target=lambda: [pub.put(_command(s)) for s in range(2, 101)], daemon=True)
    sender.start()  # past the queue's depth the publisher waits (BLOCK), it never drops
    release.set()
    sender.join(10)
    _until(lambda: len(got) == 100)
    assert got == list(range(1, 101))


def test_the_receive_path_is_zenohs_lying_hostile_and_impostor_payloads_are_counted_and_dropped(memory):
    hands, cmds = [], []
    memory.bus.subscribe(Stream.HAND, hands.append)
    memory.bus.subscribe(Stream.COMMAND, cmds.append)
    now = time.time()
    bad_hands = [
        DEEP,
        b"not msgpack",
        encode(_hand(1, capture_time=now + DAY, stamps={"test": now + DAY})),
        encode(Hand(detected=False)),  # capture time 0
    ]
    for data in bad_hands:  # one at a time: the key is latest-only
        before = memory.bus.counters.received
        memory.put(Stream.HAND, data)
        _until(lambda b=before: memory.bus.counters.received > b)
    # a Command claiming the console's source on the arbiter's key: the key is the proof of who sent it
    memory.put(Stream.COMMAND, _command(2, CommandSource.CONSOLE), sender=CommandSource.ARBITER)
    memory.put(Stream.COMMAND, _command(3), sender=CommandSource.ARBITER)
    memory.put(Stream.HAND, _hand(4))
    _until(lambda: hands and cmds)
    c = memory.bus.counters
    assert [h.header.seq for h in hands] == [4] and [m.header.seq for m in cmds] == [3]
    assert c.rejected == len(bad_hands) + 1 and c.errors == 0 and c.received == len(bad_hands) + 3
    assert "published on the key of 'arbiter'" in c.last_error


def test_a_handler_exception_is_counted_and_the_stream_goes_on(memory):
    got = []

    def handler(h: Hand) -> None:
        if h.header.seq == 1:
            raise RuntimeError("a handler bug")
        got.append(h.header.seq)

    memory.bus.subscribe(Stream.HAND, handler)
    memory.put(Stream.HAND, _hand(1))
    _until(lambda: memory.bus.counters.errors == 1)
    memory.put(Stream.HAND, _hand(2))
    _until(lambda: got)
    assert got == [2] and "handler of omnirace/test/hand" in memory.bus.counters.last_error
    assert memory.bus.dead_workers() == []


def test_liveliness_is_reported_with_history_and_a_watchers_bug_does_not_end_the_watch(memory):
    events: list[tuple[str, bool]] = []
    changed = threading.Condition()
    early = memory.alive("handpose")

    def on_change(service: str, alive: bool) -> None:
        with changed:
            events.append((service, alive))
            changed.notify_all()
        if service == "capture":
            raise RuntimeError("a watcher's bug")

    def wait_events(n: int) -> None:
        with changed:
            assert changed.wait_for(lambda: len(events) >= n, 5), events

    memory.bus.watch_alive(["handpose", "capture", "flightlink"], on_change)
    wait_events(1)
    assert events == [("handpose", True)]  # alive before the watch began
    memory.alive("arbiter")  # not watched
    cap = memory.alive("capture")
    cap.undeclare()
    early.undeclare()
    wait_events(4)
    assert events[1:] == [("capture", True), ("capture", False), ("handpose", False)]
    assert memory.bus.counters.errors == 2 and "liveliness of capture" in memory.bus.counters.last_error


# --- services on the mesh


class _Echo:
    def __init__(self) -> None:
        self.stopped = threading.Event()

    def setup(self, ctx: ServiceContext) -> None:
        pub = ctx.publisher(Stream.GESTURE)

        def on_hand(hand: Hand) -> None:
            pub.put(Gesture(header=hand.header.stamped("echo", hand.header.seq), label=GestureLabel.FIVE, confidence=1.0))

        ctx.subscribe(Stream.HAND, on_hand)
        ctx.status_details(lambda: {"label": "five"})
        ctx.on_stop(self.stopped.set)


def test_a_service_runs_answers_status_and_its_liveliness_goes_when_it_stops(memory):
    alive: list[bool] = []
    memory.bus.watch_alive(["echo"], lambda _s, a: alive.append(a))
    echo = _Echo()
    gestures = memory.spy(Stream.GESTURE)
    memory.start("echo", None, echo.setup)
    _until(lambda: alive == [True])
    memory.put(Stream.HAND, _hand(7))
    assert gestures.wait(lambda g: g.header.seq == 7, 5) is not None
    st = memory.status("echo")
    assert st.state is ServiceState.RUNNING and st.details == {"label": "five"}
    assert st.received == 1 and st.published == 1 and st.service == "echo" and st.vehicle == "test"
    assert memory.stop("echo") == 0
    assert echo.stopped.is_set()
    _until(lambda: alive == [True, False])
    with pytest.raises(LookupError):
        memory.status("echo")


def test_a_startup_error_reaches_the_caller_after_the_stop_hooks_ran(memory):
    hooks = []

    def setup(ctx: ServiceContext) -> None:
        ctx.on_stop(lambda: hooks.append("closed"))
        raise StartupError("no camera")

    with pytest.raises(StartupError, match="no camera"):
        memory.start("capture", None, setup)
    assert hooks == ["closed"]
    with pytest.raises(LookupError):
        memory.status("capture")


def test_a_loop_that_fails_stops_the_service_with_exit_code_1(memory):
    alive: list[bool] = []
    memory.bus.watch_alive(["pilot"], lambda _s, a: alive.append(a))

    def setup(ctx: ServiceContext) -> None:
        def loop() -> None:
            raise OSError("device gone")

        ctx.on_stop(lambda: None)
        ctx.thread(loop, "reader")

    ctx = memory.start("pilot", None, setup)
    assert ctx.stop.wait(5)
    _until(lambda: alive == [True, False])
    assert memory.stop("pilot") == 1 and "reader: device gone" in ctx.fatal


# --- the steady publisher


class _Steady:
    """A service whose one output is a Command stream on `ctx.steady`; `value` is what the Command says."""

    def __init__(self, period_s: float, max_hz: float, burst: int, fail: int = 0):
        self.period_s, self.max_hz, self.burst = period_s, max_hz, burst
        self.lock = threading.RLock()
        self.value = 0
        self.fail = fail  # how many of the first messages fail to be made
        self.out: Any = None

    def setup(self, ctx: ServiceContext) -> None:
        def make() -> Command:
            if self.fail:
                self.fail -= 1
                raise RuntimeError("no message this time")
            return Command(header=new_header("steady", ctx.next_seq()), source=CommandSource.ARBITER,
                           note=str(self.value))

        self.out = ctx.steady(Stream.COMMAND, CommandSource.ARBITER, self.period_s, self.max_hz, self.burst, make,
                              lock=self.lock)
        ctx.status_details(lambda: {"held_back": self.out.held_back})

    def change(self, value: int) -> None:
        with self.lock:
            self.value = value
            self.out.changed()


def test_steady_fills_silence_once_a_period_with_fresh_headers(memory):
    cmds = memory.spy(Stream.COMMAND)
    svc = _Steady(period_s=0.05, max_hz=100.0, burst=2)
    memory.start("arbiter", None, svc.setup)
    assert cmds.wait_count(21, 10)
    times = [t for t, _ in cmds.received[:21]]
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    # the mean: one late delivery to this spy shortens the next gap, but never the schedule
    assert sum(gaps) / len(gaps) >= 0.045 and max(gaps) < 0.2, gaps
    seqs = [c.header.seq for c in cmds.messages]
    assert seqs == sorted(set(seqs)), "every publication has a header of its own"


def test_steady_sends_a_change_at_once_bounds_a_flood_and_releases_the_held_change(memory):
    cmds = memory.spy(Stream.COMMAND)
    svc = _Steady(period_s=1.0, max_hz=50.0, burst=5)
    memory.start("arbiter", None, svc.setup)
    assert cmds.wait(lambda c: c.note == "0", 5) is not None
    time.sleep(0.2)  # the bucket refills: a whole burst is available
    t0 = time.monotonic()
    svc.change(1)
    first = cmds.wait(lambda c: c.note == "1", 1)
    assert first is not None and cmds.since(t0)[0][0] - t0 < 0.05, "a change goes out at once"
    t1 = time.monotonic()
    n = 1
    while time.monotonic() - t1 < 1.0:  # inputs that flap: a change every 0.1 ms for a second
        n += 1
        svc.change(n)
        time.sleep(0.0001)
    sent = len(cmds.since(t1))
    assert sent <= 50 + 5 + 1, f"{sent} Commands in a second with max_hz 50"
    last = cmds.wait(lambda c: c.note == str(n), 0.5)
    assert last is not None, "the last change, held back by the cap, goes out at its token"
    assert memory.status("arbiter").details["held_back"] > 0


def test_a_failing_message_is_counted_and_the_stream_goes_on(memory):
    cmds = memory.spy(Stream.COMMAND)
    svc = _Steady(period_s=0.02, max_hz=100.0, burst=2, fail=3)
    memory.start("arbiter", None, svc.setup)
    assert cmds.wait_count(3, 5)
    st = memory.status("arbiter")
    assert st.errors == 3 and "no message this time" in st.last_error and st.state is ServiceState.RUNNING
