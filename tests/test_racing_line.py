"""The minimum-curvature racing line: inside the road, on the centreline at the start, wider bends and
a faster profile than the centreline's."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from collectors.racing.racing_line import normals, racing_line
from collectors.racing.reference import speed_profile
from collectors.racing.stack_config import StackConfig


def stadium(radius: float = 20.0, straight: float = 100.0, spacing: float = 3.5) -> np.ndarray:
    """A closed stadium (two straights joined by half circles), counter-clockwise, points ``spacing``
    apart along it, starting mid-straight."""
    lap = 2 * straight + 2 * np.pi * radius
    out = []
    for s in np.arange(0.0, lap, spacing):
        s = (s + straight / 2) % lap
        if s < straight:
            out.append((s - straight / 2, -radius))
        elif s < straight + np.pi * radius:
            a = (s - straight) / radius - np.pi / 2
            out.append((straight / 2 + radius * np.cos(a), radius * np.sin(a)))
        elif s < 2 * straight + np.pi * radius:
            out.append((straight / 2 - (s - straight - np.pi * radius), radius))
        else:
            a = (s - 2 * straight - np.pi * radius) / radius + np.pi / 2
            out.append((-straight / 2 + radius * np.cos(a), radius * np.sin(a)))
    return np.array(out)


@pytest.fixture(scope="module")
def track():
    return stadium()


def test_normals_are_unit_and_point_left(track):
    n = normals(track)
    assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    assert_allclose(n[0], [0.0, 1.0], atol=1e-9)  # driving +x on the lower straight: left is +y


def test_the_line_stays_within_the_bound_and_starts_on_the_centreline(track):
    line = racing_line(track, 4.0)
    offset = np.einsum("ij,ij->i", line - track, normals(track))
    assert np.all(np.abs(offset) <= 4.0 + 1e-6)
    assert_allclose(np.linalg.norm(line - track - offset[:, None] * normals(track), axis=1), 0.0, atol=1e-9)
    assert offset[0] == pytest.approx(0.0, abs=1e-6)
    # In the bends the line swings to the inside (left, counter-clockwise) at the apex.
    apex = np.argmax(track[:, 0])
    assert offset[apex] > 3.0


def test_the_line_is_shorter_and_its_profile_laps_faster(track):
    line = racing_line(track, 4.0)

    def length(points):
        return float(np.sum(np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)))

    assert length(line) < length(track)
    config = StackConfig(lateral_limit=((0.0, 100.0),))

    def lap_time(points):
        step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
        return float(np.sum(step / speed_profile(points, config)))

    assert lap_time(line) < 0.97 * lap_time(track)


def test_no_room_gives_the_centreline(track):
    assert_allclose(racing_line(track, 0.0), track)
