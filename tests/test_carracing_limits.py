"""The CarRacing car's limits, measured on gymnasium's own Box2D car (issue #12's figures)."""

from __future__ import annotations

import itertools

import pytest

from collectors.carracing_limits import LimitsConfig, format_limits, measure


@pytest.fixture(scope="module")
def limits() -> dict:
    return measure(LimitsConfig(top_speed_seconds=12.0, cornering_speeds=(40.0, 70.0)))


def test_the_top_speed_is_box2ds_two_units_per_step(limits):
    assert limits["straight_line"]["top_speed"] == pytest.approx(100.0, abs=1.0)  # b2_maxTranslation × 50 FPS


def test_full_gas_accelerates_at_about_44_units_per_second_squared_below_80(limits):
    bands = limits["straight_line"]["accel_by_speed"]
    for band in ("10-20", "20-40", "40-60", "60-80"):
        assert 35.0 < bands[band] < 50.0, band


def test_braking_grows_with_the_brake_and_cornering_grip_is_near_200(limits):
    decel = list(limits["braking"].values())
    assert all(b > a for a, b in itertools.pairwise(decel)) and decel[-1] > 150.0
    assert 150.0 < limits["cornering"]["40"] < 250.0 and 150.0 < limits["cornering"]["70"] < 300.0
    assert "top speed" in format_limits(limits)
