"""The dynamically extended kinematic bicycle: dynamics, RK4 step and a gymnasium env.

State x = (p_x, p_y, ψ, V, β), input u = (a, β̇)::

    ṗ_x = V cos(ψ+β)    ṗ_y = V sin(ψ+β)    ψ̇ = (V / l_r) sin β
    V̇ = k_a·a − c_d·V    β̇ = k_b·β̇_cmd

Beyond the paper, the plant has an input gain on each channel (k_a, k_b) and a linear speed drag c_d,
so a model can be wrong in more than l_r. Every function here takes arrays of shape (..., 5), so one
call steps a whole batch of episodes; the env steps one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import gymnasium as gym
import numpy as np

from lfbl_data.config import Domain

ENV_ID = "lfbl/Bicycle-v0"


@dataclass(frozen=True)
class BicycleParams:
    """Physical parameters of a bicycle, used both for the plant and for the controller's model."""

    l_r: Annotated[float, Domain(gt=0, le=1e3)] = 1.0
    """distance from the centre of gravity to the rear axle [m]"""
    l_f: Annotated[float, Domain(ge=0, le=1e3)] = 1.0
    """distance from the centre of gravity to the front axle [m]; only the steering angle uses it"""
    accel_gain: Annotated[float, Domain(nonzero=True, ge=-1e3, le=1e3)] = 1.0
    """k_a: the plant's acceleration per unit of commanded acceleration"""
    slip_rate_gain: Annotated[float, Domain(nonzero=True, ge=-1e3, le=1e3)] = 1.0
    """k_b: the plant's slip rate per unit of commanded slip rate"""
    drag: Annotated[float, Domain(ge=0, le=1e3)] = 0.0
    """c_d: linear speed drag [1/s], V̇ = k_a·a − c_d·V"""


BETA_LIMIT = 0.5 * np.pi - 1e-3
"""The plant keeps |β| below π/2, where the kinematic bicycle stops being physical."""


def dynamics(x: np.ndarray, u: np.ndarray, p: BicycleParams) -> np.ndarray:
    """ẋ = f(x) + g(x) u for arrays of shape (..., 5) and (..., 2)."""
    psi, speed, beta = x[..., 2], x[..., 3], x[..., 4]
    heading = psi + beta
    return np.stack(
        [
            speed * np.cos(heading),
            speed * np.sin(heading),
            speed / p.l_r * np.sin(beta),
            p.accel_gain * u[..., 0] - p.drag * speed,
            p.slip_rate_gain * u[..., 1],
        ],
        axis=-1,
    )


def rk4_step(x: np.ndarray, u: np.ndarray, p: BicycleParams, dt: float) -> np.ndarray:
    """One classical Runge-Kutta step with u held over the step.

    Afterwards ψ is wrapped to [−π, π) (the dynamics only see cos and sin of it) and β is kept inside
    ±BETA_LIMIT.
    """
    k1 = dynamics(x, u, p)
    k2 = dynamics(x + 0.5 * dt * k1, u, p)
    k3 = dynamics(x + 0.5 * dt * k2, u, p)
    k4 = dynamics(x + dt * k3, u, p)
    out = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    out[..., 2] = np.mod(out[..., 2] + np.pi, 2 * np.pi) - np.pi
    out[..., 4] = np.clip(out[..., 4], -BETA_LIMIT, BETA_LIMIT)
    return out


def outputs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y = (p_x, p_y) and ẏ = V (cos(ψ+β), sin(ψ+β))."""
    heading = x[..., 2] + x[..., 4]
    ydot = x[..., 3, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    return x[..., :2].copy(), ydot


def steering_angle(beta: np.ndarray, p: BicycleParams) -> np.ndarray:
    """Front wheel angle δ_f = atan((l_f + l_r)/l_r · tan β) that produces slip angle β."""
    return np.arctan((p.l_f + p.l_r) / p.l_r * np.tan(beta))


@dataclass(frozen=True)
class InitialStateBox:
    """Initial states are drawn uniformly from this box (one interval per state variable)."""

    p_x: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=-1e6, le=1e6)] = (-1.0, 1.0)
    """initial x position range [m]"""
    p_y: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=-1e6, le=1e6)] = (-1.0, 1.0)
    """initial y position range [m]"""
    psi: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=-1e3, le=1e3)] = (-np.pi, np.pi)
    """initial heading range [rad]"""
    V: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=0, le=1e3)] = (0.5, 3.0)
    """initial speed range [m/s]; keep it above the controller's speed floor"""
    beta: Annotated[tuple[float, float], Domain(length=2, ordered=True, gt=-1.5707, lt=1.5707)] = (-0.3, 0.3)
    """initial slip angle range [rad]"""

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        rows = np.array([self.p_x, self.p_y, self.psi, self.V, self.beta], dtype=float)
        return rows[:, 0], rows[:, 1]

    def sample(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        low, high = self.bounds()
        return rng.uniform(low, high, size=(5,) if n is None else (n, 5))


@dataclass(frozen=True)
class InputLimits:
    """Bounds on the applied input u; both the plant and the controller clip to them."""

    accel: Annotated[float, Domain(gt=0, le=1e6)] = 10.0
    """|a| bound [m/s²]"""
    slip_rate: Annotated[float, Domain(gt=0, le=1e6)] = 5.0
    """|β̇| bound [rad/s]"""

    def clip(self, u: np.ndarray) -> np.ndarray:
        bound = np.array([self.accel, self.slip_rate])
        return np.clip(u, -bound, bound)


@dataclass(frozen=True)
class Bounds:
    """Where an episode terminates: the car left the region any experiment uses."""

    position: Annotated[float, Domain(gt=0)] = 1e3
    """|p_x|, |p_y| bound [m]"""
    speed: Annotated[float, Domain(gt=0)] = 100.0
    """|V| bound [m/s]"""

    def violated(self, x: np.ndarray) -> np.ndarray:
        return (
            ~np.isfinite(x).all(axis=-1)
            | (np.abs(x[..., :2]).max(axis=-1) > self.position)
            | (np.abs(x[..., 3]) > self.speed)
        )


class BicycleEnv(gym.Env):
    """The bicycle plant as a gymnasium env.

    Observation: x = (p_x, p_y, ψ, V, β). Action: u = (a, β̇) scaled to [−1, 1] by ``limits``
    (action (1, −1) applies a = limits.accel, β̇ = −limits.slip_rate). The plant has no
    task of its own, so the reward is 0; the LFBL learning problems wrap it with their reward. An
    episode terminates when the state leaves ``position_limit`` or the speed limit (the car left the
    region any experiment uses, ``bounds``) and is truncated after ``max_steps``. ``info`` holds y and ẏ.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        params: BicycleParams | None = None,
        dt: float = 0.02,
        max_steps: int = 250,
        initial_states: InitialStateBox | None = None,
        limits: InputLimits | None = None,
        bounds: Bounds | None = None,
    ) -> None:
        self.params = params or BicycleParams()
        self.dt = dt
        self.max_steps = max_steps
        self.initial_states = initial_states or InitialStateBox()
        self.limits = limits or InputLimits()
        self.bounds = bounds or Bounds()
        b = self.bounds
        high = np.array([b.position, b.position, np.pi, b.speed, BETA_LIMIT])
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self._input_scale = np.array([self.limits.accel, self.limits.slip_rate])
        self._x = np.zeros(5)
        self._steps = 0

    @property
    def state(self) -> np.ndarray:
        return self._x.copy()

    def _info(self) -> dict:
        y, ydot = outputs(self._x)
        return {"y": y, "ydot": ydot}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset to a state from the initial-state box, or to ``options["state"]`` when given."""
        super().reset(seed=seed)
        if options and "state" in options:
            self._x = np.asarray(options["state"], dtype=np.float64).copy()
        else:
            self._x = self.initial_states.sample(self.np_random)
        self._steps = 0
        return self._x.copy(), self._info()

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) * self._input_scale
        self._x = rk4_step(self._x, u, self.params, self.dt)
        self._steps += 1
        terminated = bool(self.bounds.violated(self._x))
        truncated = self._steps >= self.max_steps
        return self._x.copy(), 0.0, terminated, truncated, self._info()


def register() -> None:
    """Register ``lfbl/Bicycle-v0`` with gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="collectors.plants.bicycle:BicycleEnv")
