"""The simulated ArduCopter as a process, spoken to by a plain pymavlink client over TCP: streams, ACKs and
who may command it, compared with the real SITL recordings."""

from __future__ import annotations

import csv
import json
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from common import mavlink
from tests.support import Mesh

mavutil = mavlink.mavutil()
mav = mavutil.mavlink


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def char(shared: Path) -> dict:
    return json.loads((shared / "ardupilot" / "characteristics.json").read_text())


def connect(port: int) -> Any:
    c = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, source_component=190, retries=0)
    assert c.wait_heartbeat(timeout=5) is not None
    return c


def ack(c: Any, command: int, timeout: float = 2.0, texts: list[str] | None = None) -> Any:
    """The COMMAND_ACK of `command`; the STATUSTEXTs seen on the way go into `texts`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=deadline - time.monotonic())
        if m is not None and m.get_type() == "STATUSTEXT" and texts is not None:
            texts.append(m.text)
        elif m is not None and m.get_type() == "COMMAND_ACK" and m.command == command:
            return m
    return None


def send(c: Any, command: int, *params: float, target: int = 1) -> None:
    p = list(params) + [0.0] * (7 - len(params))
    c.mav.command_long_send(target, 1, command, 0, *p)


def count(c: Any, seconds: float) -> dict[str, int]:
    counts: dict[str, int] = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = c.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
        if m is not None:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    return counts


def test_streams_only_when_asked_at_the_asked_rate(mesh: Mesh, char: dict, tmp_path: Path) -> None:
    port = free_tcp_port()
    traj = tmp_path / "trajectory.csv"
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "6",
               "--trajectory", str(traj))
    c = connect(port)
    try:
        idle = count(c, 1.0)
        assert set(idle) <= {"HEARTBEAT", "STATUSTEXT"}  # ArduPilot sends nothing else unasked
        recorded = char["2_guided_velocity_steps"]["message_rates_hz"]
        for name in ("LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT", "HEARTBEAT", "SYS_STATUS"):
            send(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, getattr(mav, f"MAVLINK_MSG_ID_{name}"), 1e6 / 20)
            assert ack(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL).result == mav.MAV_RESULT_ACCEPTED
        rates = count(c, 2.0)
        assert "LOCAL_POSITION_NED" not in rates  # no position estimate yet, as on a real SITL
        for name in ("ATTITUDE", "GLOBAL_POSITION_INT", "HEARTBEAT", "SYS_STATUS"):
            assert rates[name] / 2.0 == pytest.approx(recorded[name], rel=0.15)
        assert c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=6) is not None
        rates = count(c, 2.0)
        assert rates["LOCAL_POSITION_NED"] / 2.0 == pytest.approx(recorded["LOCAL_POSITION_NED"], rel=0.15)
        send(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1)
        assert ack(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL).result == mav.MAV_RESULT_ACCEPTED
        c.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1)
        assert "ATTITUDE" not in count(c, 0.5)
    finally:
        c.close()
    rows = list(csv.DictReader(traj.open()))
    assert rows and {"time", "north", "east", "down", "vn", "yaw", "armed", "mode"} <= set(rows[0])


def test_acks_and_refusals_like_arducopter(mesh: Mesh, shared: Path) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0")
    with (shared / "ardupilot" / "6_bad_commands_events.csv").open() as f:
        recorded = {r["note"]: r for r in csv.DictReader(f)}
    c = connect(port)
    try:
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 4)
        assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        send(c, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2)
        want = recorded["BAD: takeoff while disarmed (GUIDED)"]["ack_result_name"]
        assert mav.enums["MAV_RESULT"][ack(c, mav.MAV_CMD_NAV_TAKEOFF).result].name == f"MAV_RESULT_{want}"
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 99)
        want = recorded["BAD: unknown custom mode 99 mode 99"]["ack_result_name"]
        texts: list[str] = []
        got = ack(c, mav.MAV_CMD_DO_SET_MODE, texts=texts)
        assert mav.enums["MAV_RESULT"][got.result].name == f"MAV_RESULT_{want}"
        assert texts == ["No such mode 99"]
        send(c, mav.MAV_CMD_USER_1, 1, 2, 3)
        want = recorded["BAD: unsupported command id 31010 (MAV_CMD_USER_1)"]["ack_result_name"]
        assert mav.enums["MAV_RESULT"][ack(c, mav.MAV_CMD_USER_1).result].name == f"MAV_RESULT_{want}"
        # the legacy SET_MODE message gets no ACK at all, only the text
        c.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 99)
        text = c.recv_match(type="STATUSTEXT", blocking=True, timeout=2)
        assert text is not None and text.text == "No such mode 99"
        assert ack(c, mav.MAV_CMD_DO_SET_MODE, timeout=0.5) is None
    finally:
        c.close()


def test_wrong_system_ids_are_ignored(mesh: Mesh, char: dict) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0")
    c = connect(port)
    try:
        send(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_RC_CHANNELS, 1e6 / 20)
        assert ack(c, mav.MAV_CMD_SET_MESSAGE_INTERVAL) is not None
        # a command addressed to another vehicle is not ours: no ACK, no effect
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 5, target=42)
        assert ack(c, mav.MAV_CMD_DO_SET_MODE, timeout=0.5) is None
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        assert hb.custom_mode == 0
        # RC override from a system that is not MAV_GCS_SYSID: ignored, as the recording shows
        ignored = char["6_bad_commands"]["rc_channels_1_4_seen_during_sysid200_override"][0]
        obeyed = char["6_bad_commands"]["rc_channels_1_4_seen_during_sysid255_override"][0]
        c.mav.srcSystem = 200
        for _ in range(3):
            c.mav.rc_channels_override_send(1, 1, *obeyed, 65535, 65535, 65535, 65535)
        c.mav.srcSystem = 255
        send(c, mav.MAV_CMD_DO_SEND_BANNER)  # a marker: everything before it has been handled
        assert ack(c, mav.MAV_CMD_DO_SEND_BANNER) is not None
        rc = c.recv_match(type="RC_CHANNELS", blocking=True, timeout=2)
        assert [rc.chan1_raw, rc.chan2_raw, rc.chan3_raw, rc.chan4_raw] == ignored
        c.mav.rc_channels_override_send(1, 1, *obeyed, 65535, 65535, 65535, 65535)
        send(c, mav.MAV_CMD_DO_SEND_BANNER)
        assert ack(c, mav.MAV_CMD_DO_SEND_BANNER) is not None
        rc = c.recv_match(type="RC_CHANNELS", blocking=True, timeout=2)
        assert [rc.chan1_raw, rc.chan2_raw, rc.chan3_raw, rc.chan4_raw] == obeyed
        # COMMAND_LONG from another system id is accepted, as ArduPilot does
        c.mav.srcSystem = 200
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 5)
        c.mav.srcSystem = 255
        m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
        assert m.result == mav.MAV_RESULT_ACCEPTED and m.target_system == 200
    finally:
        c.close()


def test_one_tcp_client_at_a_time_then_the_next(mesh: Mesh) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0")
    first = connect(port)
    second = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, retries=0)
    try:
        assert second.wait_heartbeat(timeout=1.5) is None  # refused while the first is connected
    except ConnectionError:
        pass
    finally:
        second.close()
    first.close()
    third = connect(port)
    third.close()


# --- MAVLink 2 signing, as the 11_signing recording shows ArduPilot doing it

KEY = bytes(range(1, 33))
WRONG_KEY = b"\x5a" * 32


def sim_state(mesh: Mesh) -> dict:
    """The simulated copter's own state, from the sim's status (not from what the link reports)."""
    from common.messages import ServiceStatus, decode

    with mesh.session() as s:
        for r in s.get(mesh.cfg.keys.status("sim"), timeout=3.0):
            if r.ok is not None:
                return decode(r.ok.payload.to_bytes(), ServiceStatus).details
    raise AssertionError("no status from the sim")


def setup_signing(c: Any, key: bytes, timestamp: int | None = None) -> None:
    if timestamp is None:
        timestamp = int((time.time() - 1420070400) * 100_000)
    c.mav.setup_signing_send(1, 1, key, timestamp)


def use_key(c: Any, key: bytes | None) -> None:
    """The client signs with `key` and accepts only packets signed with it (None: plain MAVLink 2)."""
    if key is None:
        c.disable_signing()
    else:
        c.setup_signing(key, sign_outgoing=True, link_id=2)


def param_answered(c: Any, name: str = "FS_GCS_ENABLE", timeout: float = 1.0) -> bool:
    """Asked with the client's current key; the answer listened for with KEY (what the autopilot signs with)."""
    c.mav.param_request_read_send(1, 1, name.encode(), -1)
    use_key(c, KEY)
    return c.recv_match(type="PARAM_VALUE", blocking=True, timeout=timeout) is not None


def signed_on_wire(m: Any) -> bool:
    """Whether the packet carried a signature at all. get_signed() is true only for a signature checked against
    the client's key, so with no key it is false for a signed packet too."""
    return bool(m.get_msgbuf()[2] & mav.MAVLINK_IFLAG_SIGNED)


def until_signed(c: Any, on: bool, timeout: float = 3.0) -> None:
    """Wait for a heartbeat signed with KEY (on) or unsigned (off): what the copter sends shows its signing."""
    use_key(c, KEY if on else None)
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        assert left > 0, f"no {'signed' if on else 'unsigned'} heartbeat"
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=left)
        if hb is None:
            continue
        if (hb.get_signed() if on else not signed_on_wire(hb)):
            return


def test_signing_set_up_refuses_unsigned_and_wrong_key_on_a_radio_channel(mesh: Mesh) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0")
    c = connect(port)
    try:
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 4)  # GUIDED, unsigned: accepted before signing is set up
        assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        setup_signing(c, KEY)
        assert c.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.5) is None  # no answer
        until_signed(c, True)  # the client now hears only packets signed with KEY
        for key in (None, WRONG_KEY):
            use_key(c, key)
            send(c, mav.MAV_CMD_DO_SET_MODE, 1, 9)  # LAND
            c.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 9)
            send(c, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)
            use_key(c, KEY)  # listen for what the autopilot would have answered
            assert ack(c, mav.MAV_CMD_DO_SET_MODE, 1.0) is None
            use_key(c, key)
            assert not param_answered(c)
            state = sim_state(mesh)
            assert state["mode"] == "GUIDED" and not state["armed"]
        assert sim_state(mesh)["mavlink_stats"]["rejected_signature"] >= 8
        use_key(c, KEY)
        assert param_answered(c)
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 9)
        assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        assert sim_state(mesh)["mode"] == "LAND"
        # 32 zero bytes and timestamp 0 clear it: unsigned output, unsigned commands obeyed again
        setup_signing(c, bytes(32), 0)
        use_key(c, None)  # an unsigned client from here on: it hears unsigned packets and sends them
        until_signed(c, False)
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 4)
        assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        assert sim_state(mesh)["mode"] == "GUIDED"
    finally:
        c.close()


def test_setup_signing_refused_while_armed(mesh: Mesh) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0")
    c = connect(port)
    try:
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 4)
        assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        send(c, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert ack(c, mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
        setup_signing(c, KEY)
        text = c.recv_match(type="STATUSTEXT", blocking=True, timeout=3)
        assert text is not None and text.text == "ERROR: Won't setup signing when armed"
        assert text.severity == mav.MAV_SEVERITY_ERROR
        assert sim_state(mesh).get("signing") is False
        send(c, mav.MAV_CMD_DO_SET_MODE, 1, 9)  # still unsigned and obeyed: no key was taken
        assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=3)
        assert hb is not None and not signed_on_wire(hb)
    finally:
        c.close()


def test_channel_0_accepts_unsigned_and_wrong_key_as_recorded(mesh: Mesh) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0",
               "--mavlink-channel", "0")
    c = connect(port)
    try:
        setup_signing(c, KEY)
        until_signed(c, True)
        for key, mode, name in ((None, 4, "GUIDED"), (WRONG_KEY, 5, "LOITER"), (KEY, 4, "GUIDED")):
            use_key(c, key)
            send(c, mav.MAV_CMD_DO_SET_MODE, 1, mode)
            use_key(c, KEY)  # the answer is signed with the autopilot's key
            assert ack(c, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
            assert sim_state(mesh)["mode"] == name
        use_key(c, None)
        c.mav.param_request_read_send(1, 1, b"FS_GCS_ENABLE", -1)
        use_key(c, KEY)
        answer = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
        assert answer is not None and answer.get_signed()
    finally:
        c.close()


def test_signing_set_up_over_serial0_protects_the_other_link_only(mesh: Mesh) -> None:
    """The recording's layout: SITL's tcp:5760 (channel 0) and tcp:5762 (channel 1) on one copter, the key set up
    over channel 0: channel 1 refuses unsigned commands, channel 0 still obeys them, both links send signed."""
    usb, radio = free_tcp_port(), free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{usb}", "--mavlink-channel", "0", "--position-estimate-s", "0",
               "--second-mavlink", f"tcp:127.0.0.1:{radio}", "--second-channel", "1")
    a, b = connect(usb), connect(radio)
    try:
        setup_signing(a, KEY)
        until_signed(a, True)
        until_signed(b, True)
        use_key(b, None)
        send(b, mav.MAV_CMD_DO_SET_MODE, 1, 5)  # LOITER, unsigned over the radio
        use_key(b, KEY)
        assert ack(b, mav.MAV_CMD_DO_SET_MODE, 1.0) is None
        assert sim_state(mesh)["mode"] == "STABILIZE"
        use_key(a, None)
        send(a, mav.MAV_CMD_DO_SET_MODE, 1, 5)  # the same over USB
        use_key(a, KEY)
        assert ack(a, mav.MAV_CMD_DO_SET_MODE).result == mav.MAV_RESULT_ACCEPTED
        assert sim_state(mesh)["mode"] == "LOITER"
    finally:
        a.close()
        b.close()
