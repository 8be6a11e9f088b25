"""The simulated ArduCopter's parameters: the MAVLink parameter protocol as ArduCopter 4.7 answers it, `--param`,
and parameters that change what the copter does. Recorded values and types come from params.csv and the
scenario 7-9 event files."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Any

import pytest

from common import mavlink
from common.config import ConfigError
from common.mavlink import CopterMode, MavResult
from services.sim.core import Copter
from services.sim.main import SimConfig
from tests.support import Mesh
from tests.test_sim_core import DT, flying, near, run
from tests.test_sim_link import connect, free_tcp_port

mavutil = mavlink.mavutil()
mav = mavutil.mavlink


@pytest.fixture(scope="module")
def char(shared: Path) -> dict:
    return json.loads((shared / "ardupilot" / "characteristics.json").read_text())


@pytest.fixture(scope="module")
def recorded(shared: Path) -> dict[str, tuple[float, int]]:
    """name -> (value, mav_param_type) of ArduCopter 4.7 SITL's full parameter list."""
    with (shared / "ardupilot" / "params.csv").open() as f:
        return {r["name"]: (float(r["value"]), int(r["mav_param_type"])) for r in csv.DictReader(f)}


def test_every_parameter_has_the_recorded_default(recorded: dict[str, tuple[float, int]]) -> None:
    c = Copter()
    assert len(c.parameters) >= 20
    for name, value in c.parameters.items():
        assert value == recorded[name][0], name


def test_param_set_stores_like_arducopter() -> None:
    c = Copter()
    assert c.set_param("NO_SUCH_PARAM", 1.0) is None
    assert c.set_param("FS_GCS_TIMEOUT", float("nan")) is None
    assert c.param("FS_GCS_TIMEOUT") == 5.0
    assert c.set_param("FS_GCS_TIMEOUT", 2.5) == 2.5  # REAL32 as given
    assert c.set_param("FS_GCS_ENABLE", 4.6) == 5.0  # INT8 rounded
    assert c.set_param("FS_GCS_ENABLE", 300.0) == 5.0  # out of INT8's range: unchanged


def test_guid_timeout_and_land_speed_parameters_change_the_flight(char: dict) -> None:
    rec = char["3_guided_timeout"]
    default, short = flying(), flying()
    assert short.set_param("GUID_TIMEOUT", 1.0) == 1.0
    for c in (default, short):
        c.set_velocity(1.0, 0.0, 0.0, None)
        run(c, 2.0)
    # the default keeps flying the set-point for the recorded 3 s; one second makes it stop much earlier
    assert near(default.vel[0], rec["vx_at_last_tx_plus_2.9s"], 0.1)
    assert short.vel[0] < 0.5 * default.vel[0]
    c = short
    c.set_param("LAND_SPEED", 25.0)
    assert c.set_mode("LAND", 9) is MavResult.ACCEPTED
    run(c, 3.0)
    assert c.vel[2] == pytest.approx(0.25, rel=0.05)


def test_disarm_delay_parameter() -> None:
    c = Copter()
    c.set_param("DISARM_DELAY", 3.0)
    c.set_mode("GUIDED", 4)
    assert c.arm() is MavResult.ACCEPTED
    run(c, 3.0 + 2 * DT)
    assert not c.armed
    c.set_param("DISARM_DELAY", 0.0)  # 0: never
    c.arm()
    run(c, 20.0)
    assert c.armed and c.mode is CopterMode.GUIDED


def test_param_option_is_validated() -> None:
    assert SimConfig(param=("fs_gcs_enable=5", "FS_GCS_TIMEOUT=3")).param_values() == {
        "FS_GCS_ENABLE": 5.0, "FS_GCS_TIMEOUT": 3.0}
    for bad in ("FS_GCS_ENABLE", "NOPE=1", "FS_GCS_TIMEOUT=inf", "FS_GCS_TIMEOUT=x", "FS_GCS_ENABLE=1000"):
        with pytest.raises(ConfigError) as e:
            SimConfig(param=(bad,)).validate()
        assert "\n" not in str(e.value)


def param_value(c: Any, name: str | None = None, timeout: float = 2.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=max(0.0, deadline - time.monotonic()))
        if m is not None and (name is None or m.param_id == name):
            return m
    return None


def test_parameter_protocol_through_the_mavlink_endpoint(mesh: Mesh, shared: Path,
                                                         recorded: dict[str, tuple[float, int]]) -> None:
    port = free_tcp_port()
    mesh.start("sim", "--mavlink", f"tcp:127.0.0.1:{port}", "--position-estimate-s", "0",
               "--param", "FS_GCS_TIMEOUT=2.5", "--param", "FENCE_ALT_MAX=12")
    with (shared / "ardupilot" / "7_gcs_failsafe_land_events.csv").open() as f:
        reads = [r for r in csv.DictReader(f) if r["action"] == "PARAM_REQUEST_READ"
                 and r["params"].split("=", 1)[1] in Copter().parameters]  # FS_THR_ENABLE: no RC failsafe here
    assert len(reads) >= 5
    c = connect(port)
    try:
        # a read by name answers the stored value with ArduCopter's type; --param started it off its default
        c.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
        m = param_value(c, "FS_GCS_TIMEOUT")
        assert m is not None and m.param_value == 2.5 and m.param_index == 65535
        for r in reads:
            name = r["params"].split("=", 1)[1]
            c.mav.param_request_read_send(1, 1, name.encode(), -1)
            m = param_value(c, name)
            assert m is not None, name
            assert m.param_type == int(r["note"].split("=")[1]), name
            if name != "FS_GCS_TIMEOUT":
                assert m.param_value == float(r["ack_result"]), name
        # a set is echoed with what was stored; an unknown name gets no answer
        c.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 5, mav.MAV_PARAM_TYPE_INT8)
        m = param_value(c, "FS_GCS_ENABLE")
        assert m is not None and m.param_value == 5 and m.param_type == recorded["FS_GCS_ENABLE"][1]
        c.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1, mav.MAV_PARAM_TYPE_REAL32)
        assert param_value(c, "NO_SUCH_PARAM", timeout=0.5) is None
        # the list: every parameter once, counted and indexed; a read by index matches it
        c.mav.param_request_list_send(1, 1)
        listed: dict[int, Any] = {}
        first = param_value(c)
        assert first is not None
        listed[first.param_index] = first
        while len(listed) < first.param_count:
            m = param_value(c, timeout=2.0)
            assert m is not None, f"only {len(listed)} of {first.param_count}"
            listed[m.param_index] = m
        assert sorted(listed) == list(range(first.param_count))
        by_name = {m.param_id: m for m in listed.values()}
        assert by_name["FS_GCS_ENABLE"].param_value == 5 and by_name["FENCE_ALT_MAX"].param_value == 12
        for name, m in by_name.items():
            assert m.param_type == recorded[name][1], name
        c.mav.param_request_read_send(1, 1, b"", 3)
        m = param_value(c)
        assert m is not None and m.param_index == 3 and m.param_id == listed[3].param_id
    finally:
        c.close()
