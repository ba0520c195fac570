"""The feedback-linearizing controller of the bicycle, with a hook for learned corrections.

With θ = ψ + β the outputs y = (p_x, p_y) have relative degree (2, 2)::

    ÿ = b(x) + A(x) u
    A(x) = [k_a e(θ) | k_b V e⊥(θ)],   b(x) = −c_d V e(θ) + (V² sin β / l_r) e⊥(θ)

with e(θ) = (cos θ, sin θ) and e⊥(θ) = (−sin θ, cos θ); det A = k_a k_b V. The law u = A⁻¹(v − b)
written as u = β_m(x) + α_m(x) v has the closed form::

    α_m = [[cos θ / k_a, sin θ / k_a], [−sin θ / (k_b V), cos θ / (k_b V)]]
    β_m = (c_d V / k_a, −(V / l_r) sin β / k_b)

(the paper's b(x) and its sign of v are wrong; here ``offset`` is β_m and ``gain`` is α_m so neither
collides with the slip angle β or the slip-rate input). A learned controller adds corrections:
û = [β_m + Δβ(x)] + [α_m + Δα(x)] v + Δu(x, v).

V → 0 guard: A is singular at V = 0. Where |V| < ``speed_floor`` the 1/V in α_m uses ±speed_floor
(the sign of V, + at V = 0) instead, so u stays finite and bounded for every finite state; the step is
flagged ``speed_guard`` in the log.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Protocol

import numpy as np

from collectors.plants.bicycle import BicycleParams, InputLimits
from lfbl_data.config import Domain


class StructuredCorrection(Protocol):
    """Learned (Δβ(x), Δα(x)) for states of shape (..., 5): returns shapes (..., 2) and (..., 2, 2)."""

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class ResidualCorrection(Protocol):
    """Learned Δu(x, v) for states (..., 5) and virtual inputs (..., 2): returns shape (..., 2)."""

    def __call__(self, x: np.ndarray, v: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of the linearizing controller (its model's parameters are set separately)."""

    speed_floor: Annotated[float, Domain(gt=0, le=1e3)] = 0.1
    """below this |V| [m/s] the inverse uses ±speed_floor in place of V (the V → 0 guard)"""
    beta_max: Annotated[float, Domain(gt=0, lt=1.5707)] = 1.0
    """slip angle |β| [rad] the controller never steers past; must stay below π/2"""


def _unit_vectors(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    theta = x[..., 2] + x[..., 4]
    return np.cos(theta), np.sin(theta)


def decoupling_matrix(x: np.ndarray, p: BicycleParams) -> np.ndarray:
    """A(x) of ÿ = b(x) + A(x) u, shape (..., 2, 2)."""
    c, s = _unit_vectors(x)
    speed = x[..., 3]
    return np.stack(
        [
            np.stack([p.accel_gain * c, -p.slip_rate_gain * speed * s], axis=-1),
            np.stack([p.accel_gain * s, p.slip_rate_gain * speed * c], axis=-1),
        ],
        axis=-2,
    )


def drift(x: np.ndarray, p: BicycleParams) -> np.ndarray:
    """b(x) of ÿ = b(x) + A(x) u, shape (..., 2)."""
    c, s = _unit_vectors(x)
    speed, beta = x[..., 3], x[..., 4]
    lateral = speed**2 * np.sin(beta) / p.l_r
    return np.stack([-p.drag * speed * c - lateral * s, -p.drag * speed * s + lateral * c], axis=-1)


def guarded_speed(speed: np.ndarray, speed_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """V, or ±speed_floor where |V| < speed_floor; and where the guard acted."""
    guard = np.abs(speed) < speed_floor
    floor = np.where(speed < 0, -speed_floor, speed_floor)
    return np.where(guard, floor, speed), guard


def nominal_terms(
    x: np.ndarray, p: BicycleParams, speed_floor: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(β_m(x), α_m(x), guard) of the model ``p``: offset (..., 2), gain (..., 2, 2), guard (...)."""
    c, s = _unit_vectors(x)
    speed, beta = x[..., 3], x[..., 4]
    safe_speed, guard = guarded_speed(speed, speed_floor)
    ka, kb = p.accel_gain, p.slip_rate_gain
    offset = np.stack([p.drag * speed / ka, -speed / p.l_r * np.sin(beta) / kb], axis=-1)
    gain = np.stack(
        [
            np.stack([c / ka, s / ka], axis=-1),
            np.stack([-s / (kb * safe_speed), c / (kb * safe_speed)], axis=-1),
        ],
        axis=-2,
    )
    return offset, gain, guard


def clip_input(
    u: np.ndarray, x: np.ndarray, limits: InputLimits, beta_max: float, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Clip u so that β stays within ±beta_max after one step and u within ``limits``.

    Returns the clipped input and a flag per row telling where anything changed.
    """
    beta = x[..., 4]
    slip_rate = np.clip(u[..., 1], (-beta_max - beta) / dt, (beta_max - beta) / dt)
    clipped = limits.clip(np.stack([u[..., 0], slip_rate], axis=-1))
    return clipped, np.any(clipped != u, axis=-1)


@dataclass
class ControlOutput:
    u_cmd: np.ndarray
    """what the linearizing law asks for, before any limit"""
    speed_guard: np.ndarray
    """where the V → 0 guard changed the law"""


class LinearizingController:
    """u = [β_m(x) + Δβ(x)] + [α_m(x) + Δα(x)] v + Δu(x, v), from a model's parameters.

    Args:
        model: the parameters the controller believes (wrong ones make the nominal controller).
        config: speed floor and slip-angle limit.
        correction: optional learned (Δβ, Δα) (the structured framing).
        residual: optional learned Δu (the residual framing).
    """

    def __init__(
        self,
        model: BicycleParams,
        config: ControllerConfig | None = None,
        correction: StructuredCorrection | None = None,
        residual: ResidualCorrection | None = None,
    ) -> None:
        self.model = model
        self.config = config or ControllerConfig()
        self.correction = correction
        self.residual = residual

    def __call__(self, x: np.ndarray, v: np.ndarray) -> ControlOutput:
        offset, gain, guard = nominal_terms(x, self.model, self.config.speed_floor)
        if self.correction is not None:
            d_offset, d_gain = self.correction(x)
            offset = offset + d_offset
            gain = gain + d_gain
        u = offset + np.einsum("...ij,...j->...i", gain, v)
        if self.residual is not None:
            u = u + self.residual(x, v)
        return ControlOutput(u_cmd=u, speed_guard=guard)
