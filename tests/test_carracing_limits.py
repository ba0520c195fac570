"""The CarRacing car's limits, measured on gymnasium's own Box2D car (issue #12's figures)."""

from __future__ import annotations

import itertools

import pytest

from collectors.racing.limits import LimitsConfig, format_limits, measure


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
    them slowly, and the gas's ramp (0.1 a step) takes a fifth of a second: over the first half
    second the corner-exit speed-up is well under the from-rest band's."""
    from_rest = limits["straight_line"]["accel_by_speed"]["60-80"]
    rolling = limits["from_cruise"]
    assert rolling["70"] < 0.85 * from_rest
    assert rolling["90"] < rolling["70"] < rolling["40"]  # the engine's power: less at speed
    assert "from a cruise" in format_limits(limits)


def test_a_rolling_car_speeds_up_on_the_engines_power_curve_below_the_spinning_wheels_grip(limits):
    """Once the gas's ramp is over, a car that starts from a cruise gets the engine's power, which
    falls with speed, and never the from-rest band's spinning-wheel 44 above 60 units/s; the first
    half second from a cruise (the ramp included) gives less still."""
    from_rest = limits["straight_line"]["accel_by_speed"]["60-80"]
    bands = [limits["rolling"][band] for band in ("60-65", "65-70", "70-75", "75-80", "80-85")]
    assert all(b < a for a, b in itertools.pairwise(bands))
    assert bands[0] < 0.97 * from_rest and bands[-1] > 0.6 * from_rest
    assert limits["from_cruise"]["70"] < limits["rolling"]["70-75"]
    assert "rolling full gas" in format_limits(limits)


def test_braking_grows_with_the_brake_and_cornering_grip_is_near_200(limits):
    decel = list(limits["braking"].values())
    assert all(b > a for a, b in itertools.pairwise(decel)) and decel[-1] > 150.0
    assert 150.0 < limits["cornering"]["40"] < 250.0 and 150.0 < limits["cornering"]["70"] < 300.0
    assert "top speed" in format_limits(limits)
