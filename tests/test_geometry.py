"""The shared angle wrap: one range, (-pi, pi], for the arbiter's CONTROL mapping, the pilot and the simulator."""

from __future__ import annotations

import math

import pytest

from common.geometry import wrap_angle


def test_a_half_turn_is_plus_pi_whichever_way_it_was_reached() -> None:
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi


@pytest.mark.parametrize("a, wrapped", [
    (0.0, 0.0), (0.5, 0.5), (-0.5, -0.5), (2 * math.pi + 0.1, 0.1), (-2 * math.pi - 0.1, -0.1),
    (math.pi + 0.1, -math.pi + 0.1), (-math.pi - 0.1, math.pi - 0.1), (100.0, 100.0 - 32 * math.pi),
])
def test_every_angle_lands_in_the_open_closed_half_turn(a: float, wrapped: float) -> None:
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert w == pytest.approx(wrapped, abs=1e-12)
