"""The track reference the stack drives: a line (centre, racing or fastest), its speed profile within
the stack's limits (lateral, speeding up, braking; optionally the friction circle), ξ over time along
it, and the limit laps the report measures the car against."""

from __future__ import annotations

import bisect
import dataclasses
import functools
import math

import numpy as np

from collectors.plants.carracing import GEOMETRY
from collectors.racing.fastest_line import fastest_offsets
from collectors.racing.racing_line import normals, racing_line
from collectors.racing.stack_config import StackConfig, interp_scalar, limit_knots


def curvature(points: np.ndarray, window: int) -> np.ndarray:
    """Signed curvature of a closed polyline at each point, from the circle through the points
    ``window`` before and after."""
    a, b, c = np.roll(points, window, axis=0), points, np.roll(points, -window, axis=0)
    ab, bc, ca = b - a, c - b, a - c
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    lengths = np.linalg.norm(ab, axis=1) * np.linalg.norm(bc, axis=1) * np.linalg.norm(ca, axis=1)
    return 2.0 * cross / np.maximum(lengths, 1e-9)


def speed_profile(points: np.ndarray, config: StackConfig) -> np.ndarray:
    """The fastest speed at each centreline point that respects the lateral and longitudinal limits
    (a closed track: each pass runs twice around so the lap's start and end agree). With
    ``config.friction_circle`` a bend's cornering shares the tyres with speeding up and slowing down
    there: each longitudinal limit is shrunk by :func:`grip_left`."""
    kappa = np.maximum(np.abs(curvature(points, config.curvature_window)), 1e-9)
    speed = np.full(len(points), config.top_speed)
    for _ in range(30):  # V = √(lateral(V)/κ): a fixed point, reached from above (the limit rises with V)
        speed = np.minimum(config.top_speed, np.sqrt(config.lateral_at(speed) / kappa))
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)  # point i → i+1
    share = functools.partial(grip_left, config=config) if config.friction_circle else lambda v, k: 1.0
    n = len(points)
    for _ in range(2):
        for i in range(2 * n - 1, -1, -1):  # braking: reach each point slow enough
            j, k = i % n, (i + 1) % n
            brake = float(config.brake_at(speed[k])) * share(speed[k], kappa[k])
            speed[j] = min(speed[j], math.sqrt(speed[k] ** 2 + 2 * brake * step[j]))
    for _ in range(2):
        for i in range(2 * n):  # speeding up: no faster than the engine allows
            j, k = i % n, (i + 1) % n
            accel = float(config.accel_at(speed[j])) * share(speed[j], kappa[j])
            speed[k] = min(speed[k], math.sqrt(speed[j] ** 2 + 2 * accel * step[j]))
    return speed


def grip_left(speed: float, kappa: float, config: StackConfig) -> float:
    """The share of a longitudinal limit left at ``speed`` on a bend of curvature ``kappa`` when the
    tyres' grip is a friction circle: √(1 − (V²κ/lateral(V))²), 0 at the cornering limit."""
    used = min(speed * speed * kappa / float(config.lateral_at(speed)), 1.0)
    return math.sqrt(1.0 - used * used)


class TrackReference:
    """The centreline (or the racing line) driven at its speed profile, as ξ = (p_x, ṗ_x, p_y, ṗ_y)
    over time."""

    def __init__(self, centerline: np.ndarray, config: StackConfig) -> None:
        self.points = np.asarray(centerline, dtype=float)
        if config.line != "centre":
            self.points = racing_line(self.points, GEOMETRY.track_half_width - config.line_margin)
        self.speed = speed_profile(self.points, config)
        if config.line == "fastest":
            self._fastest(np.asarray(centerline, dtype=float), config)
        segment = np.roll(self.points, -1, axis=0) - self.points
        self.length = np.linalg.norm(segment, axis=1)
        self.tangent = segment / np.maximum(self.length[:, None], 1e-9)
        self.arc = np.concatenate([[0.0], np.cumsum(self.length)])  # arc length at each point; [-1]: lap
        self._lists = (self.arc.tolist(), self.length.tolist(), self.speed.tolist())
        self.index = 0

    def _fastest(self, centre: np.ndarray, config: StackConfig) -> None:
        """Replace the racing line by the line of the fastest limit lap, if the profile laps it faster."""
        normal = normals(centre)
        start = np.einsum("ij,ij->i", self.points - centre, normal)
        limits = (config.accel_at, config.brake_at, config.lateral_at)
        half_width = GEOMETRY.track_half_width - config.line_margin
        offsets = fastest_offsets(centre, normal, start, half_width, config.top_speed, limits, config.fastest)
        points = centre + offsets[:, None] * normal
        speed = speed_profile(points, config)
        if standing_lap_time(points, speed, config) < standing_lap_time(self.points, self.speed, config):
            self.points, self.speed = points, speed

    def progress(self, position: np.ndarray) -> float:
        """Arc length of the point of the centreline nearest ``position``, searched near the last one
        (a lap's start and end are the same place, so a global search could jump a lap)."""
        n = len(self.points)
        window = (self.index + np.arange(-5, 40)) % n
        distances = np.sum((self.points[window] - position) ** 2, axis=1)
        self.index = int(window[np.argmin(distances)])
        i = self.index
        along = float(np.dot(position - self.points[i], self.tangent[i]))
        return self.arc[i] + along

    def states(self, s: float, speed: float, steps: int, dt: float, config: StackConfig) -> np.ndarray:
        """ξ at ``steps`` + 1 times dt apart from arc length s, starting at ``speed`` and moving toward
        the profile no faster than the config's speed-up and slow-down limits allow, along the line.
        The speeds are stepped in plain floats (this runs every replan), the positions in one go."""
        lap, n = float(self.arc[-1]), len(self.points)
        arc, length, profile = self._lists
        accel, brake = limit_knots(config.accel_limit), limit_knots(config.brake_limit)
        at, speeds = np.empty(steps + 1), np.empty(steps + 1)
        for k in range(steps + 1):
            at[k], speeds[k] = s, speed
            along = s % lap
            i = (bisect.bisect_right(arc, along) - 1) % n
            t = (along - arc[i]) / max(length[i], 1e-9)
            target = (1 - t) * profile[i] + t * profile[(i + 1) % n]
            s += speed * dt
            speed = min(
                max(target, speed - interp_scalar(speed, *brake) * dt),
                speed + interp_scalar(speed, *accel) * dt,
            )
        along = at % lap
        i = (np.searchsorted(self.arc, along, side="right") - 1) % n
        t = ((along - self.arc[i]) / np.maximum(self.length[i], 1e-9))[:, None]
        position = (1 - t) * self.points[i] + t * self.points[(i + 1) % n]
        velocity = speeds[:, None] * self.tangent[i]
        return np.stack([position[:, 0], velocity[:, 0], position[:, 1], velocity[:, 1]], axis=1)


def limit_lap_time(reference: TrackReference, config: StackConfig) -> float:
    """The lap of the reference's speed profile from a standing start at its line's first point, as
    CarRacing starts: the fastest lap the limits the stack plans with (``config``) allow [s]."""
    return standing_lap_time(reference.points, reference.speed, config)


def friction_circle_lap_time(reference: TrackReference, config: StackConfig) -> float:
    """:func:`limit_lap_time` on the same line when the tyres' grip is a friction circle (speeding
    up and braking in a bend take from its cornering grip, :func:`grip_left`): a tighter bound on the
    lap the car can drive, the stack's own unless it plans on the circle (``friction_circle``) [s]."""
    circle = dataclasses.replace(config, friction_circle=True)
    return standing_lap_time(reference.points, speed_profile(reference.points, circle), circle)


def standing_profile(points: np.ndarray, speed: np.ndarray, config: StackConfig) -> np.ndarray:
    """The profile ``speed`` on the closed line ``points`` from rest at its first point (speeding up
    no faster than ``config`` allows, on the friction circle with its ``friction_circle``)."""
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    kappa = np.abs(curvature(points, config.curvature_window))
    start = speed.copy()
    start[0] = 0.0
    for i in range(len(speed) - 1):
        share = grip_left(start[i], kappa[i], config) if config.friction_circle else 1.0
        accel = float(config.accel_at(start[i])) * share
        start[i + 1] = min(start[i + 1], math.sqrt(start[i] ** 2 + 2 * accel * step[i]))
    return start


def segment_times(points: np.ndarray, speed: np.ndarray, config: StackConfig) -> np.ndarray:
    """The time [s] from each point of the closed line to the next at the standing-start profile
    (:func:`standing_profile`; the last segment closes the lap at the flying speed)."""
    step = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    start = standing_profile(points, speed, config)
    end = np.append(start[1:], speed[0])
    return step / np.maximum(0.5 * (start + end), 1e-9)


def standing_lap_time(points: np.ndarray, speed: np.ndarray, config: StackConfig) -> float:
    """The lap [s] of the closed line ``points`` at the profile ``speed``, from rest at its first point
    (speeding up no faster than ``config`` allows, on the friction circle with its ``friction_circle``)."""
    return float(np.sum(segment_times(points, speed, config)))
