"""The MAVLink vocabulary flightlink and the simulated copter share, held to pymavlink's own tables."""

from __future__ import annotations

from common.mavlink import CopterMode, MavResult, mavutil


def test_mode_numbers_are_arducopters():
    table = mavutil().mode_mapping_acm
    for number, name in table.items():
        if name in CopterMode.__members__:
            assert CopterMode(name).number == number
            assert CopterMode.of_number(number) is CopterMode(name)
    assert CopterMode.of_number(99) is None
    assert {m.number for m in CopterMode} <= set(table)


def test_results_are_mav_results():
    mav = mavutil().mavlink
    for r in MavResult:
        assert hasattr(mav, f"MAV_RESULT_{r.value}")
    assert mav.WIRE_PROTOCOL_VERSION == "2.0"
