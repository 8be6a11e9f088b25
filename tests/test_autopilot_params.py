"""flightlink's MAVLink side against a small autopilot made of pymavlink bytes on a real TCP socket: the parameter
client (read by name with a retry, ACK-checked writes, a cache fed by every PARAM_VALUE, the safety parameters read
at each connect) and the reconnect back-off against an endpoint that accepts and closes at once.

The peer answers as ArduPilot does (SOURCES.md, scenarios 7-11): PARAM_VALUE for a known name, nothing for an
unknown one, the stored value echoed after PARAM_SET, and PARAM_VALUE broadcast when a parameter changes.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Iterator

import pytest

from common.mavlink import mavutil
from common.messages import LinkState
from services.flightlink import safety
from services.flightlink.mavlink_io import MavlinkAutopilot

mavutil = mavutil()
mavlink = mavutil.mavlink


class FakeAutopilot:
    """One TCP client at a time; HEARTBEAT and EXTENDED_SYS_STATE at 10 Hz from system 1, component 1; the
    parameter protocol."""

    def __init__(self, params: dict[str, float], *, drop_first_reads: int = 0, limits: dict[str, float] | None = None):
        self.params = dict(params)
        self.drop_first_reads = drop_first_reads
        self.limits = limits or {}  # name -> the highest value it takes (a write above it is clamped)
        self.reads: list[str] = []
        self.writes: list[tuple[str, float]] = []
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.conn: socket.socket | None = None
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def link(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def send(self, msg: object) -> None:
        with self._send_lock:
            if self.conn is not None:
                with contextlib.suppress(OSError):
                    self.conn.sendall(msg.pack(self.mav))

    def param_value(self, name: str) -> object:
        names = sorted(self.params)
        return mavlink.MAVLink_param_value_message(name.encode(), self.params[name], mavlink.MAV_PARAM_TYPE_REAL32,
                                                   len(names), names.index(name))

    def broadcast(self, name: str, value: float) -> None:
        """A parameter changed on the autopilot (another ground station, or itself): ArduPilot says so unasked."""
        self.params[name] = value
        self.send(self.param_value(name))

    def _serve(self) -> None:
        self.server.settimeout(0.1)
        while not self._stop.is_set():
            try:
                conn, _ = self.server.accept()
            except TimeoutError:
                continue
            conn.settimeout(0.1)
            self.conn = conn
            next_hb = 0.0
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_hb:
                    self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR,
                                                                mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4,
                                                                mavlink.MAV_STATE_STANDBY, 3))
                    self.send(mavlink.MAVLink_extended_sys_state_message(0, mavlink.MAV_LANDED_STATE_ON_GROUND))
                    next_hb = now + 0.1
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                for m in self.mav.parse_buffer(data) or []:
                    self._answer(m)
            self.conn = None
            conn.close()

    def _answer(self, m: object) -> None:
        kind = m.get_type()
        if kind == "PARAM_REQUEST_READ":
            name = m.param_id
            self.reads.append(name)
            if self.drop_first_reads > 0:
                self.drop_first_reads -= 1
                return
            if name in self.params:
                self.send(self.param_value(name))
        elif kind == "PARAM_SET":
            name = m.param_id
            self.writes.append((name, m.param_value))
            if name in self.params:
                self.params[name] = min(m.param_value, self.limits.get(name, float("inf")))
                self.send(self.param_value(name))

    def drop(self) -> None:
        """The link goes (a cable, a restarted autopilot): the client must connect again."""
        conn = self.conn
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.server.close()


@contextlib.contextmanager
def connected(peer: FakeAutopilot, **kwargs: object) -> Iterator[MavlinkAutopilot]:
    ap = MavlinkAutopilot(peer.link, **kwargs)
    ap.start()
    try:
        assert ap.wait_until(lambda s: s.link is LinkState.CONNECTED, 10), "no heartbeat from the fake autopilot"
        yield ap
    finally:
        ap.close()


@pytest.fixture
def peer() -> Iterator[FakeAutopilot]:
    p = FakeAutopilot({"FS_GCS_ENABLE": 0.0, "FS_GCS_TIMEOUT": 5.0, "MAV_GCS_SYSID": 255.0, "FENCE_ENABLE": 0.0,
                       "FENCE_TYPE": 7.0, "FENCE_ALT_MAX": 100.0, "FENCE_RADIUS": 150.0, "FENCE_ACTION": 1.0})
    yield p
    p.close()


def test_parameters_are_read_by_name_and_a_missing_one_is_asked_again_then_none(peer):
    with connected(peer) as ap:
        got = ap.read_params(("FS_GCS_TIMEOUT", "MAV_GCS_SYSID", "NO_SUCH_PARAM"))
    assert got == {"FS_GCS_TIMEOUT": 5.0, "MAV_GCS_SYSID": 255.0, "NO_SUCH_PARAM": None}
    assert peer.reads.count("NO_SUCH_PARAM") == 2, "one retry for the unanswered name"
    assert peer.reads.count("FS_GCS_TIMEOUT") == 1, "an answered name is not asked again"


def test_a_lost_request_is_retried(peer):
    peer.drop_first_reads = 1
    with connected(peer) as ap:
        assert ap.read_param("FS_GCS_TIMEOUT") == 5.0
    assert peer.reads.count("FS_GCS_TIMEOUT") == 2


def test_a_write_is_confirmed_by_the_echo_and_a_clamped_one_is_not(peer):
    peer.limits["FS_GCS_TIMEOUT"] = 120.0
    with connected(peer) as ap:
        assert ap.write_param("FS_GCS_ENABLE", 5.0) == 5.0
        echoed = ap.write_param("FS_GCS_TIMEOUT", 500.0)
    assert peer.params["FS_GCS_ENABLE"] == 5.0  # the autopilot really holds it
    assert echoed == 120.0 and not safety.confirmed(500.0, echoed), "the echo reports what the autopilot holds"
    assert peer.writes.count(("FS_GCS_TIMEOUT", 500.0)) == 1, "the echo was the answer: not written again"


def test_a_write_nobody_answers_is_sent_again_then_returns_none(peer):
    with connected(peer) as ap:
        assert ap.write_param("NO_SUCH_PARAM", 1.0, timeout=0.2) is None
    assert peer.writes.count(("NO_SUCH_PARAM", 1.0)) == 2


def test_the_safety_parameters_are_read_at_connect_and_follow_what_the_autopilot_broadcasts(peer):
    with connected(peer, watch_params=safety.SAFETY_PARAMS) as ap:
        assert ap.params_ready.wait(5), "the connect's read did not finish"
        assert ap.watched_params() == dict(peer.params)
        assert set(peer.reads) == set(safety.SAFETY_PARAMS)
        peer.broadcast("FS_GCS_ENABLE", 5.0)
        deadline = time.monotonic() + 3
        while ap.watched_params()["FS_GCS_ENABLE"] != 5.0:
            assert time.monotonic() < deadline, "a broadcast PARAM_VALUE did not update the cache"
            time.sleep(0.01)


def test_the_safety_parameters_are_read_again_after_a_reconnect(peer):
    with connected(peer, watch_params=safety.SAFETY_PARAMS) as ap:
        assert ap.params_ready.wait(5)
        connects = ap.counters["connects"]
        peer.params["FS_GCS_ENABLE"] = 5.0  # changed while we were away: no broadcast reached us
        peer.drop()
        deadline = time.monotonic() + 10
        while not all(peer.reads.count(name) == 2 for name in safety.SAFETY_PARAMS):
            assert time.monotonic() < deadline, f"not read again after the reconnect: {peer.reads}"
            time.sleep(0.02)
        assert ap.counters["connects"] == connects + 1
        assert ap.params_ready.wait(5), "the reconnect's read did not finish"
        assert ap.watched_params()["FS_GCS_ENABLE"] == 5.0
    assert all(peer.reads.count(name) == 2 for name in safety.SAFETY_PARAMS), peer.reads


@contextlib.contextmanager
def accept_and_close() -> Iterator[tuple[int, list[float]]]:
    """A TCP endpoint that accepts every connection and closes it at once: (its port, the accept times)."""
    server = socket.create_server(("127.0.0.1", 0))
    accepts: list[float] = []
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.05)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            accepts.append(time.monotonic())
            conn.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield server.getsockname()[1], accepts
    finally:
        stop.set()
        t.join(2)
        server.close()


def test_reconnects_to_an_endpoint_that_accepts_and_closes_back_off_and_log_once(caplog):
    caplog.set_level(logging.INFO, logger="omnirace.flightlink.mavlink")
    with accept_and_close() as (port, accepts):
        ap = MavlinkAutopilot(f"tcp:127.0.0.1:{port}")
        try:
            ap.start()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                time.sleep(0.05)  # observing a rate over a fixed window: there is no event to await
        finally:
            ap.close()
    # quick retries at first, then at most one a second: 0, 0.1, 0.35, 0.85, 1.85, 2.85 s
    assert 2 <= len(accepts) <= 8, f"{len(accepts)} connections in 3 s"
    lines = [r.getMessage() for r in caplog.records if r.name == "omnirace.flightlink.mavlink"]
    assert 1 <= len(lines) <= 3, f"{len(lines)} log lines for {len(accepts)} identical attempts: {lines[:5]}"


def test_the_flightlink_process_backs_off_from_an_endpoint_that_accepts_and_closes(mesh):
    with accept_and_close() as (port, accepts):
        fl = mesh.start("flightlink", "--link", f"tcp:127.0.0.1:{port}")
        first = time.monotonic()
        while not accepts and time.monotonic() < first + 10:
            time.sleep(0.05)  # the first attempt comes as the service starts
        assert accepts, "flightlink never connected"
        window_start = accepts[0]
        time.sleep(max(0.0, window_start + 3.0 - time.monotonic()))  # a rate over a fixed window
        in_window = [a for a in accepts if a <= window_start + 3.0]
        mavlink_lines = [ln for ln in fl.output.splitlines() if "omnirace.flightlink.mavlink" in ln]
    assert 2 <= len(in_window) <= 8, f"{len(in_window)} connections in 3 s"
    assert 1 <= len(mavlink_lines) <= 3, f"{len(mavlink_lines)} log lines for {len(in_window)} attempts: {mavlink_lines[:5]}"


def test_autopilot_setup_stops_at_the_first_write_the_autopilot_does_not_confirm(peer, capsys):
    from services.flightlink import autopilot

    peer.limits["FS_GCS_TIMEOUT"] = 2.0  # this autopilot clamps it below the 3 s asked for
    assert autopilot.main(["setup", "--link", peer.link]) == autopilot.EXIT_FAILED
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "autopilot setup failed: FS_GCS_TIMEOUT=3 not confirmed (the autopilot holds 2)", out
    assert [n for n, _ in peer.writes if n != "FS_GCS_TIMEOUT"] == ["MAV_GCS_SYSID", "FS_GCS_ENABLE"], \
        "nothing is written after the first failure"
    assert peer.params["FS_GCS_ENABLE"] == 5.0 and peer.params["FENCE_ENABLE"] == 0.0


def test_autopilot_setup_writes_every_parameter_and_the_autopilot_holds_them(peer, capsys):
    from services.flightlink import autopilot

    assert autopilot.main(["setup", "--link", peer.link, "--max-altitude", "20", "--max-radius", "40"]) == 0
    out = capsys.readouterr().out
    assert "GCS failsafe: LAND after 3 s without our heartbeat" in out
    # ArduCopter's FENCE_MARGIN (2 m) outside flightlink's envelope; ALT_MAX | CIRCLE; RTL or land
    assert {n: peer.params[n] for n in safety.SAFETY_PARAMS} == {
        "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 3.0, "MAV_GCS_SYSID": 255.0, "FENCE_ENABLE": 1.0, "FENCE_TYPE": 3.0,
        "FENCE_ALT_MAX": 22.0, "FENCE_RADIUS": 42.0, "FENCE_ACTION": 1.0}
