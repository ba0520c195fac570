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


def test_from_a_cruise_full_gas_speeds_up_a_quarter_less_than_from_rest_in_the_same_band(limits):
    """From rest the wheels spin up ahead of the car; from a cruise at 70 the engine's power feeds
    them slowly: the corner-exit speed-up is well under the from-rest band's."""
    from_rest = limits["straight_line"]["accel_by_speed"]["60-80"]
    rolling = limits["from_cruise"]
    assert rolling["70"] < 0.85 * from_rest
    assert rolling["90"] < rolling["70"] < rolling["40"]  # the engine's power: less at speed
    assert "from a cruise" in format_limits(limits)


def test_braking_grows_with_the_brake_and_cornering_grip_is_near_200(limits):
    decel = list(limits["braking"].values())
    assert all(b > a for a, b in itertools.pairwise(decel)) and decel[-1] > 150.0
    assert 150.0 < limits["cornering"]["40"] < 250.0 and 150.0 < limits["cornering"]["70"] < 300.0
    assert "top speed" in format_limits(limits)
