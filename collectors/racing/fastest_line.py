"""The line that laps fastest under the stack's limits: the racing line's offsets, optimized for lap time.

The racing line (:mod:`collectors.racing.racing_line`) bends least in the sum Σ κ² d⁴, which is not the lap
time: on CarRacing's weak engine (44 units/s² against 218 of grip) the slowest corners cost most, and
a line that opens them up laps faster though it bends more elsewhere. Here the offsets e along the
centreline's normals (|e| ≤ half width, e_0 = 0 where the car starts) minimize the standing-start
lap time of the speed profile itself, by gradient descent (Adam, torch's autograd) on a
differentiable copy of :func:`collectors.racing.reference.speed_profile`:

- the passes are written in V²: braking to each point, V_j² = min_k (V_k² + 2 Σ_{i=j}^{k−1} b_i d_i),
  and speeding up, V_k² = min_j (V_j² + 2 Σ_{i=j}^{k−1} a_i d_i), each a cumulative minimum, with
  the limits a_i, b_i (functions of speed) taken at the last pass's speeds;
- the curvature is the circle through each point's neighbours (window 1), not the profile's wider
  window, which a wiggling line can fool (a line optimized against window 3 zig-zags between its
  points); the offsets are lightly smoothed (a Gaussian over ``smoothing`` points) for the same reason;
- the lap time does not care how the line bends where the profile sits at the top speed, and the
  tracker does: the objective adds ``bend_weight`` · Σ κ² d and ``bend_rate_weight`` · Σ (dκ/ds)² d.

The optimized line is kept only if the stack's own profile (its curvature window, its passes) laps it
faster than the racing line it started from.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

import numpy as np

from lfbl_data.config import Domain


@dataclass(frozen=True)
class FastestLineConfig:
    """How the fastest line is searched for."""

    iterations: Annotated[int, Domain(ge=1, le=10_000)] = 300
    """Adam steps on the offsets (about 3 ms each on a 300-point track)"""
    step: Annotated[float, Domain(gt=0, le=10)] = 0.05
    """Adam's learning rate [units of offset]"""
    smoothing: Annotated[float, Domain(ge=0, le=50)] = 1.0
    """the offsets' Gaussian smoothing, its standard deviation in points (0: none)"""
    bend_weight: Annotated[float, Domain(ge=0, le=1e3)] = 5.0
    """the lap time is minimized plus this times Σ κ² d [s·units]: where the profile is at the top
    speed the lap time does not care how the line bends, and a line at the cornering limit there (a
    flat-out chicane) is more than the tracker can follow"""
    bend_rate_weight: Annotated[float, Domain(ge=0, le=1e6)] = 200.0
    """and plus this times Σ (dκ/ds)² d [s·units³]: a line whose curvature flips quickly at the top
    speed (an S from +200 to −130 units/s² of lateral acceleration in 0.2 s) put two wheels off the
    road with make e3's own pedal net; 200 kept every wheel on on the validation tracks with both
    nets"""


Limit = Callable[[np.ndarray], np.ndarray]


def fastest_offsets(
    centre: np.ndarray,
    normal: np.ndarray,
    start: np.ndarray,
    half_width: float,
    top_speed: float,
    limits: tuple[Limit, Limit, Limit],
    config: FastestLineConfig,
) -> np.ndarray:
    """Offsets along ``normal`` from ``centre`` (starting from ``start``, e.g. the racing line's), at
    most ``half_width``, that minimize the standing-start lap time of the speed profile under
    ``limits`` = (speed-up, slow-down, cornering), each a numpy function of speed (plus
    ``bend_weight`` · Σ κ² d and ``bend_rate_weight`` · Σ (dκ/ds)² d)."""
    import torch  # here: only this line and the nets need torch

    n = len(centre)
    c = torch.tensor(np.array(centre, dtype=float))
    nrm = torch.tensor(np.array(normal, dtype=float))
    kernel = _gaussian(n, config.smoothing)
    spectrum = torch.fft.rfft(torch.as_tensor(kernel))
    z = torch.tensor(start, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.Adam([z], lr=config.step)
    best_time, best = float("inf"), np.asarray(start, dtype=float)
    for _ in range(config.iterations):
        optimizer.zero_grad()
        e = torch.fft.irfft(torch.fft.rfft(z) * spectrum, n=n)
        e = (e - e[0]).clamp(-half_width, half_width)  # the car starts on the centreline
        time, bend, bend_rate = _lap_time(c + e[:, None] * nrm, top_speed, limits)
        (time + config.bend_weight * bend + config.bend_rate_weight * bend_rate).backward()
        optimizer.step()
        if time.item() < best_time:
            best_time, best = time.item(), e.detach().numpy().copy()
    return best


def _gaussian(n: int, width: float) -> np.ndarray:
    """A closed Gaussian kernel over n points (a unit impulse for width 0)."""
    distance = np.minimum(np.arange(n), n - np.arange(n)).astype(float)
    kernel = np.exp(-0.5 * (distance / width) ** 2) if width > 0 else (distance == 0).astype(float)
    return kernel / kernel.sum()


def _lap_time(points, top_speed: float, limits: tuple[Limit, Limit, Limit]):
    """The standing-start lap time [s] of the speed profile on closed ``points`` (a torch tensor), with
    the line's Σ κ² d and Σ (dκ/ds)² d."""
    import torch

    accel_at, brake_at, lateral_at = limits
    n = len(points)
    before, after = torch.roll(points, 1, 0), torch.roll(points, -1, 0)
    ab, bc, ca = points - before, after - points, before - after
    cross = ab[:, 0] * bc[:, 1] - ab[:, 1] * bc[:, 0]
    signed = 2 * cross / (ab.norm(dim=1) * bc.norm(dim=1) * ca.norm(dim=1))
    kappa = signed.abs().clamp_min(1e-9)
    step = bc.norm(dim=1)
    limit = lambda f, v: torch.as_tensor(f(v.detach().numpy()), dtype=torch.float64)  # noqa: E731
    corner = torch.full_like(kappa, top_speed)
    for _ in range(8):  # V = √(lateral(V)/κ), the fixed point from above
        corner = torch.sqrt(limit(lateral_at, corner) / kappa).clamp_max(top_speed)
    speed = corner
    for _ in range(3):  # the limits at the last pass's speeds
        braking = 2 * limit(brake_at, speed) * step
        total = torch.cat([torch.zeros(1, dtype=step.dtype), torch.cumsum(torch.cat([braking, braking]), 0)])
        reach = torch.cat([corner, corner]) ** 2 + total[:-1]  # two laps: the track is closed
        flying = (torch.flip(torch.cummin(torch.flip(reach, [0]), 0).values, [0]) - total[:-1])[:n]
        speeding = 2 * limit(accel_at, speed) * step
        gained = torch.cat([torch.zeros(1, dtype=step.dtype), torch.cumsum(speeding, 0)])
        start = torch.cat([torch.zeros(1, dtype=step.dtype), flying[1:]])  # at rest on the first point
        standing = torch.cummin(start - gained[:-1], 0).values + gained[:-1]
        speed = torch.sqrt(standing.clamp_min(1e-6))
    end = torch.cat([speed[1:], torch.sqrt(flying[:1].clamp_min(1e-6))])  # the lap closes at flying speed
    time = (step / (0.5 * (speed + end)).clamp_min(1e-3)).sum()
    bend_rate = ((torch.roll(signed, -1) - signed) ** 2 / step).sum()  # Σ (Δκ/d)² d
    return time, (kappa**2 * step).sum(), bend_rate
