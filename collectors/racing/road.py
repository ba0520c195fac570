"""Closed roads in metres for a car with real tyres, and the reference a lap of one is driven to.

A road is a smooth closed curve drawn from a seed: a circle of ``radius`` whose radius swings with a
few random harmonics (so the curve never crosses itself), mirrored for half the seeds (as many right
bends as left), redrawn until no bend is tighter than ``min_radius``, and sampled every ``spacing``
metres along its arc. A lap is driven at a fraction of the tyres' grip: the speed profile corners at
``grip`` · μ g and shares the same friction circle with speeding up (no more than the engine gives)
and braking; the reference is that profile in time, ξ = (p_x, ṗ_x, p_y, ṗ_y) with its acceleration
(the tracker's feed-forward v), from a rolling start at the road's first point.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

HARMONICS = (2, 3, 4, 5)
"""the radius' harmonics (k-fold swings around the lap)"""


@dataclass(frozen=True)
class RoadConfig:
    """The roads' shape."""

    radius: float = 70.0
    """mean radius of the curve [m] (a lap of about 450 m)"""
    swing: float = 0.35
    """the largest sum of the harmonics' amplitudes, as a fraction of ``radius``"""
    min_radius: float = 20.0
    """the tightest bend [m]"""
    half_width: float = 3.5
    """half the road's width [m] (a two-lane road)"""
    spacing: float = 0.5
    """the centreline's sample spacing [m] (the nearest that divides the lap evenly)"""


@dataclass(frozen=True)
class Road:
    """A closed centreline: points (n, 2), unit tangents and left normals, signed curvature (left
    positive) and arc length at each point; ``length`` is the lap's."""

    points: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    curvature: np.ndarray
    arc: np.ndarray
    length: float
    half_width: float
    seed: int


def _curve(theta: np.ndarray, amplitude: np.ndarray, phase: np.ndarray, radius: float) -> tuple:
    """Points of the polar curve and their first two derivatives in θ."""
    k = np.asarray(HARMONICS)[:, None]
    r = radius * (1 + np.sum(amplitude[:, None] * np.sin(k * theta + phase[:, None]), axis=0))
    dr = radius * np.sum(amplitude[:, None] * k * np.cos(k * theta + phase[:, None]), axis=0)
    ddr = -radius * np.sum(amplitude[:, None] * k**2 * np.sin(k * theta + phase[:, None]), axis=0)
    c, s = np.cos(theta), np.sin(theta)
    p = np.stack([r * c, r * s], axis=1)
    d1 = np.stack([dr * c - r * s, dr * s + r * c], axis=1)
    d2 = np.stack([ddr * c - 2 * dr * s - r * c, ddr * s + 2 * dr * c - r * s], axis=1)
    return p, d1, d2


def road(seed: int, config: RoadConfig | None = None) -> Road:
    """The road of ``seed``: the first draw of the seed's generator with no bend under
    ``min_radius``."""
    config = config or RoadConfig()
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.0, 2 * np.pi, 20_000, endpoint=False)
    for _ in range(1000):
        amplitude = rng.dirichlet(np.ones(len(HARMONICS))) * config.swing * rng.uniform(0.5, 1.0)
        phase = rng.uniform(0, 2 * np.pi, len(HARMONICS))
        p, d1, d2 = _curve(theta, amplitude, phase, config.radius)
        kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        if np.max(np.abs(kappa)) <= 1.0 / config.min_radius:
            break
    else:  # pragma: no cover - the defaults draw a road in a few tries
        raise ValueError(f"no road with bends of at least {config.min_radius} m: lower min_radius or swing")
    if rng.uniform() < 0.5:  # mirrored: the lap runs clockwise
        p, kappa = p * np.array([1.0, -1.0]), -kappa
    closed = np.vstack([p, p[:1]])
    arc_dense = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    length = float(arc_dense[-1])
    arc = np.linspace(0.0, length, round(length / config.spacing), endpoint=False)  # even, round the seam
    points = np.stack([np.interp(arc, arc_dense, closed[:, i]) for i in range(2)], axis=1)
    curvature = np.interp(arc, arc_dense, np.concatenate([kappa, kappa[:1]]))
    ahead, behind = np.roll(points, -1, axis=0), np.roll(points, 1, axis=0)
    tangent = (ahead - behind) / np.linalg.norm(ahead - behind, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    return Road(points, tangent, normal, curvature, arc, length, config.half_width, seed)


def speed_profile(
    road: Road,
    grip: float,
    top_speed: float,
    engine: Callable[[np.ndarray], np.ndarray],
    longitudinal: float = 0.5,
) -> np.ndarray:
    """The fastest speed at each point that corners within ``grip`` [m/s²] and speeds up and brakes
    within the friction ellipse whose longitudinal axis is ``longitudinal`` · ``grip`` (speeding up
    also within ``engine(V)``), around the closed lap (each pass goes round twice so the lap's start
    and end agree). A car that brakes hard in a bend moves load off its rear tyres and spins, so the
    longitudinal axis is shorter than the lateral one."""
    kappa = np.maximum(np.abs(road.curvature), 1e-9)
    speed = np.minimum(top_speed, np.sqrt(grip / kappa))
    step = np.diff(np.concatenate([road.arc, [road.length]]))
    n = len(speed)

    def left(v: float, k: float) -> float:
        used = min(v * v * k / grip, 1.0)
        return longitudinal * grip * np.sqrt(1.0 - used * used)

    for i in range(2 * n - 1, -1, -1):  # braking: reach each point slow enough
        j, k = i % n, (i + 1) % n
        speed[j] = min(speed[j], np.sqrt(speed[k] ** 2 + 2 * left(speed[k], kappa[k]) * step[j]))
    for i in range(2 * n):  # speeding up
        j, k = i % n, (i + 1) % n
        accel = min(left(speed[j], kappa[j]), float(engine(np.asarray(speed[j]))))
        speed[k] = min(speed[k], np.sqrt(speed[j] ** 2 + 2 * accel * step[j]))
    return speed


@dataclass(frozen=True)
class LapReference:
    """A lap of the profile in time, every ``dt`` seconds: arc length ``s``, ξ (steps, 4) and the
    feed-forward acceleration ``a`` (steps, 2); ``lap_time`` is when the profile's lap ends."""

    s: np.ndarray
    xi: np.ndarray
    a: np.ndarray
    lap_time: float


def lap_reference(road: Road, profile: np.ndarray, dt: float, extra: float = 5.0) -> LapReference:
    """The profile driven from the road's first point at its speed there, for a lap and ``extra``
    seconds more (the car may finish late); the feed-forward is V dV/ds along the tangent and V²κ
    along the normal."""
    closed_arc = np.concatenate([road.arc, [road.length]])
    closed_speed = np.concatenate([profile, profile[:1]])

    def speed_at(s: np.ndarray) -> np.ndarray:
        return np.interp(np.mod(s, road.length), closed_arc, closed_speed)

    s = [0.0]
    while s[-1] < road.length:
        s.append(s[-1] + dt * float(speed_at(s[-1] + 0.5 * dt * speed_at(s[-1]))))  # midpoint rule
    lap_time = float(np.interp(road.length, s, np.arange(len(s)) * dt))
    for _ in range(round(extra / dt)):
        s.append(s[-1] + dt * float(speed_at(s[-1] + 0.5 * dt * speed_at(s[-1]))))
    s = np.asarray(s)
    at = np.mod(s, road.length)
    point = np.stack(
        [np.interp(at, road.arc, road.points[:, i], period=road.length) for i in range(2)], axis=1
    )
    tangent = np.stack([np.interp(at, road.arc, road.tangent[:, i], period=road.length) for i in range(2)], 1)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    v = speed_at(s)
    dv_ds = np.interp(at, road.arc, np.gradient(profile, road.arc), period=road.length)
    kappa = np.interp(at, road.arc, road.curvature, period=road.length)
    a = (v * dv_ds)[:, None] * tangent + (v * v * kappa)[:, None] * normal
    xi = np.stack([point[:, 0], v * tangent[:, 0], point[:, 1], v * tangent[:, 1]], axis=1)
    return LapReference(s=s, xi=xi, a=a, lap_time=lap_time)
