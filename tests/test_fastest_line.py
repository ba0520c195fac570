"""The fastest line: its differentiable lap time is the stack's own, and it laps faster than the racing
line inside the same road."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from collectors.plants.carracing import GEOMETRY
from collectors.racing.fastest_line import FastestLineConfig, _lap_time
from collectors.racing.racing_line import normals
from collectors.racing.reference import TrackReference, limit_lap_time, speed_profile, standing_lap_time
from collectors.racing.stack_config import StackConfig
from tests.test_racing_line import stadium


@pytest.mark.parametrize(
    "config",
    [
        StackConfig(curvature_window=1, line="centre"),  # the defaults' limits, functions of speed
        StackConfig(
            curvature_window=1,
            line="centre",
            accel_limit=((0.0, 40.0),),
            brake_limit=((0.0, 90.0),),
            lateral_limit=((0.0, 150.0),),
        ),
    ],
)
def test_the_differentiable_lap_is_the_stacks_standing_lap(config):
    """The cumulative-minimum passes in V² give the lap of the stack's own speed profile (window 1)."""
    points = stadium(radius=15.0, straight=150.0, spacing=3.0)
    limits = (config.accel_at, config.brake_at, config.lateral_at)
    time, bend, bend_rate = _lap_time(torch.as_tensor(points), config.top_speed, limits)
    expected = standing_lap_time(points, speed_profile(points, config), config)
    assert time.item() == pytest.approx(expected, rel=2e-3)
    # The stadium's bends: two half circles of radius 15, so Σ κ² d ≈ 2π/15; its curvature jumps
    # 0 → 1/15 four times (spread over a point or two by the three-point circle).
    assert bend.item() == pytest.approx(2 * np.pi / 15.0, rel=0.05)
    assert bend_rate.item() > 4 * (1 / 15.0) ** 2 / 6.0


def test_the_fastest_line_laps_faster_than_the_racing_line_inside_the_same_road():
    centre = stadium(radius=15.0, straight=60.0, spacing=3.5)
    racing = StackConfig(line="racing")
    fastest = StackConfig(line="fastest", fastest=FastestLineConfig(iterations=150))
    by_racing, by_fastest = TrackReference(centre, racing), TrackReference(centre, fastest)
    assert limit_lap_time(by_fastest, fastest) < 0.99 * limit_lap_time(by_racing, racing)
    offset = np.einsum("ij,ij->i", by_fastest.points - centre, normals(centre))
    room = GEOMETRY.track_half_width - fastest.line_margin
    assert np.all(np.abs(offset) <= room + 1e-9)
    assert offset[0] == pytest.approx(0.0, abs=1e-9)  # the car starts on the centreline
    assert_allclose(by_fastest.speed, speed_profile(by_fastest.points, fastest))


def test_a_line_the_search_cannot_improve_stays_the_racing_line():
    """With no room to move (margin = the road's half width) the search keeps the line it started from."""
    centre = stadium(radius=15.0, straight=60.0, spacing=3.5)
    config = StackConfig(line="fastest", line_margin=GEOMETRY.track_half_width)
    racing = TrackReference(centre, dataclasses.replace(config, line="racing"))
    assert_allclose(TrackReference(centre, config).points, racing.points)
