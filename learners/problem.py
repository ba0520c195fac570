"""The LFBL learning problem for RL: offline datasets from logs and an online env.

Two framings:

- residual: the action is Δu ∈ ℝ² given features of (x, v); from a log, Δu_k = u_k − u_m(x_k, v_k)
  with u_m the nominal law of the log's model, so any logged exploration is a logged action;
- structured: the action is the six numbers (Δβ, Δα) given features of x alone; the env applies
  û = (β_m + Δβ) + (α_m + Δα) v for a v drawn after the action (online only: a log does not identify
  six numbers from two applied inputs).

Actions are normalized to [−1, 1] and scaled (``residual_scale``, ``structured_scale``). The reward
is r_k = −log(1 + s·ℓ_k) with ℓ_k = ‖B̄ v_k − H_k‖² and s = ``reward_scale`` = 1e7: at Δt = 0.02, ℓ runs
from ~1e-8 (the zero-order-hold floor, r ≈ −0.1) to ~1e-5 (the nominal E1 controller with ‖v‖ ≤ 1,
r ≈ −4.6), a range SAC's critic fits and its entropy term (temperature ≤ 1, two action dimensions)
neither swamps nor ignores. The log keeps the maximizer, since ℓ is a deterministic function of the
action given (x, v); the linear reward's measured failure is in docs/experiments/e1-learners.md. The
problem is one-step: γ = 0 by default. The paper's own setting, reward −‖ξ_k − ξ_ref,k‖ along the planned E1
path (``reward = "tracking"``), is there to compare against.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Literal

import gymnasium as gym
import numpy as np
import polars as pl

from collectors.collection.policies import sample_ball, xi_of_state
from collectors.control.controller import ControllerConfig, LinearizingController, clip_input
from collectors.control.features import (
    FEATURES,
    RESIDUAL_FEATURES,
    STRUCTURED_FEATURES,
    correction_state,
    features,
    next_correction_state,
)
from collectors.control.planner import Planner
from collectors.plants.bicycle import BicycleEnv, BicycleParams, Bounds, InitialStateBox, InputLimits
from learners.quiet_d3rlpy import d3rlpy
from lfbl_data.config import Domain
from lfbl_data.errors import LfblError
from lfbl_data.linear import lfbl_loss, next_xi, step_loss, xi
from lfbl_data.schema import columns


@dataclass(frozen=True)
class ProblemConfig:
    """The RL problem: framing, reward and scales."""

    framing: Literal["residual", "structured"] = "residual"
    """residual: action Δu given (x, v); structured: action (Δβ, Δα) given x (online only)"""
    features: Annotated[tuple[str, ...], Domain(unique=True)] = ()
    """the policy's observation, feature names of collectors/control/corrections.py; empty: the framing's
    default (residual: V, sin β, cos β, cos θ, sin θ, v; structured: the bicycle's physics features).
    On CarRacing logs, the lag features (prev_gas, prev_brake, wheel_angle_lag, rear_wheel_slip) let the
    policy see the actuators' lag"""
    reward: Literal["lfbl", "tracking"] = "lfbl"
    """lfbl: −reward_scale·‖B̄v − H‖² on random v; tracking: the paper's −‖ξ − ξ_ref‖ on E1's plan"""
    reward_scale: Annotated[float | None, Domain(gt=0, le=1e15)] = None
    """s in r = −log(1 + s·ℓ) (or r = −s·ℓ with the linear transform); None: 1e7 on simulated plants
    (see above), 1 / the median logged ℓ on recorded ones (their ℓ is set by the car and the sensors,
    orders of magnitude above the simulated one's)"""
    reward_transform: Literal["linear", "log"] = "log"
    """linear: r = −reward_scale·ℓ; log: r = −log(1 + reward_scale·ℓ) (same maximizer, since ℓ is
    a deterministic function of the action given (x, v), but a range the critic can fit)"""
    residual_scale: Annotated[tuple[float, ...] | None, Domain(length=2, gt=0, le=1e6)] = None
    """Δu = residual_scale ⊙ a for a ∈ [−1, 1]² (residual framing) [m/s², rad/s]; None: (1, 2) on
    simulated plants, on a recorded car 2× the spread (standard deviation) of each logged input (a
    real car's slip rate may stay within ±0.16 rad/s, where a scale of 2 leaves the policy no room)"""
    structured_scale: Annotated[float, Domain(gt=0, le=1e6)] = 1.0
    """Δβ, Δα = structured_scale·a for a ∈ [−1, 1]⁶ (structured framing)"""
    v_max: Annotated[float, Domain(gt=0, le=1e6)] = 1.0
    """online: radius of the disc v is drawn from [m/s²]"""
    episode_steps: Annotated[int, Domain(ge=1, le=1_000_000)] = 250
    """online: steps per episode"""
    relabel: Annotated[float | None, Domain(ge=0, le=1e6)] = None
    """offline: std [m/s²] of Gaussian noise added to each logged v, the action becoming
    u − u_m(x, v′) and the reward that of v′ (any v is a valid label of a logged (x, u, H)); a
    recorded log needs it, since its v is the nominal model's own for the applied u and every logged
    action is 0. None: 1.0 on recorded logs, 0 (the log as it is) on the others"""

    def __post_init__(self) -> None:
        if unknown := [name for name in self.features if name not in FEATURES]:
            raise ValueError(f"unknown feature(s) {unknown}; the features are {sorted(FEATURES)}")


SIMULATED_REWARD_SCALE = 1e7
"""``reward_scale`` on simulated plants (see the module docstring)."""
SIMULATED_RESIDUAL_SCALE = (1.0, 2.0)
"""``residual_scale`` on simulated plants [m/s², rad/s]."""


def resolved_problem(
    config: ProblemConfig, recorded: bool, train: pl.DataFrame, episodes: pl.DataFrame, dt: float
):
    """``config`` with its None (automatic) settings made numbers for this log: ``relabel`` 1.0 on a
    recorded log (0 elsewhere) and ``reward_scale`` 1e7 on a simulated one, 1/median ℓ on a recorded one."""
    relabel = config.relabel if config.relabel is not None else (1.0 if recorded else 0.0)
    scale = config.reward_scale
    if scale is None:
        median = float(np.nanmedian(lfbl_loss(train, episodes, dt))) if recorded else 0.0
        scale = float(f"{1.0 / median:.2g}") if median > 0 else SIMULATED_REWARD_SCALE
    residual = config.residual_scale
    if residual is None:
        spread = train.select(columns("u")).to_numpy().std(axis=0) if recorded else None
        residual = tuple(float(f"{2 * s:.2g}") for s in spread) if recorded else SIMULATED_RESIDUAL_SCALE
        residual = tuple(r if r > 0 else 1.0 for r in residual)
    return dataclasses.replace(config, relabel=relabel, reward_scale=scale, residual_scale=residual)


def lfbl_reward(loss: np.ndarray, config: ProblemConfig) -> np.ndarray:
    """The reward of LFBL loss values (see ``ProblemConfig.reward_transform``)."""
    scale = SIMULATED_REWARD_SCALE if config.reward_scale is None else config.reward_scale
    scaled = scale * np.asarray(loss)
    return -np.log1p(scaled) if config.reward_transform == "log" else -scaled


def observation_features(config: ProblemConfig) -> tuple[str, ...]:
    """The policy's observation: ``config.features``, or the framing's default set."""
    if config.features:
        return config.features
    return RESIDUAL_FEATURES if config.framing == "residual" else STRUCTURED_FEATURES


def residual_transitions(
    steps: pl.DataFrame,
    episodes: pl.DataFrame,
    model: BicycleParams,
    dt: float,
    config: ProblemConfig,
    relabel: float = 0.0,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Arrays of the residual framing, one row per logged step whose next state is in the log:
    observations, actions, rewards, next observations (at an episode's end, the final state's with
    v = 0: the next v was never drawn) and the episode-end flags (``terminals`` where it terminated,
    ``timeouts`` where it was truncated or where a cut log ends). ``relabel`` > 0 draws each row's v
    again around the logged one (see ``ProblemConfig.relabel``), seeded by ``seed``."""
    xi_next = next_xi(steps, episodes)
    names = observation_features(config)
    x_next = next_correction_state(steps, episodes)
    keep = np.isfinite(xi_next).all(axis=1)
    steps, xi_next, x_next = steps.filter(pl.Series(keep)), xi_next[keep], x_next[keep]
    x = correction_state(steps)
    v = steps.select(columns("v")).to_numpy()
    if relabel > 0:
        v = v + np.random.default_rng(seed).normal(0.0, relabel, v.shape)
    loss = step_loss(v, xi(steps), xi_next, dt)
    u = steps.select(columns("u")).to_numpy()
    nominal = LinearizingController(model)(x, v).u_cmd
    actions = np.clip(
        (u - nominal) / np.asarray(config.residual_scale or SIMULATED_RESIDUAL_SCALE), -1.0, 1.0
    )
    episode = steps["episode"].to_numpy()
    episode_end = np.append(episode[1:] != episode[:-1], True)
    v_next = np.where(episode_end[:, None], 0.0, np.roll(v, -1, axis=0))
    terminals = steps["terminated"].to_numpy()
    return {
        "observations": features(names, x, v).astype(np.float32),
        "next_observations": features(names, x_next, v_next).astype(np.float32),
        "actions": actions.astype(np.float32),
        "rewards": lfbl_reward(loss, config).astype(np.float32),
        "terminals": terminals.astype(np.float32),
        "timeouts": (episode_end & ~terminals).astype(np.float32),
    }


def check_finite_arrays(arrays: dict[str, np.ndarray]) -> None:
    """Refuse a dataset with NaN or inf, naming the array and the row."""
    for name, values in arrays.items():
        bad = ~np.isfinite(values).reshape(len(values), -1).all(axis=1)
        if bad.any():
            raise LfblError(f"dataset {name} holds a non-finite value at row {int(np.argmax(bad))}")


def to_mdp_dataset(arrays: dict[str, np.ndarray]) -> d3rlpy.dataset.MDPDataset:
    """A d3rlpy dataset of every transition (for d3rlpy's own ``fit`` and its other offline
    algorithms), and a non-finite value refused with the row that holds it.

    d3rlpy reads a truncated episode's last row as its final observation only, not as a transition,
    and drops steps after the last flag; so after each truncated episode the next observation is
    appended as its own row (action and reward 0) carrying the timeout flag.
    """
    check_finite_arrays(arrays)
    timeouts = arrays["timeouts"].astype(bool)
    if not (arrays["terminals"][-1] or timeouts[-1]):
        raise LfblError("the last transition carries no terminal or timeout flag")
    ends = np.flatnonzero(timeouts) + 1
    rows = {
        "observations": np.insert(
            arrays["observations"], ends, arrays["next_observations"][ends - 1], axis=0
        ),
        "actions": np.insert(arrays["actions"], ends, 0.0, axis=0),
        "rewards": np.insert(arrays["rewards"], ends, 0.0),
        "terminals": np.insert(arrays["terminals"], ends, 0.0),
        "timeouts": np.insert(np.zeros_like(arrays["timeouts"]), ends, 1.0),
    }
    return d3rlpy.dataset.MDPDataset(
        **rows,
        action_space=d3rlpy.constants.ActionSpace.CONTINUOUS,
    )


class LFBLEnv(gym.Wrapper):
    """The bicycle plant (:class:`collectors.plants.bicycle.BicycleEnv`) under the nominal controller of
    ``model``, corrected by the agent's action: the wrapper turns the action into the applied input u
    and scores the plant's step with the LFBL reward; the plant's env steps, bounds and truncates.

    lfbl reward: each step draws v on the disc and random initial states come from ``initial``;
    tracking reward (the paper's): each episode follows E1's plan open loop from its start.
    """

    def __init__(
        self,
        plant: BicycleParams,
        model: BicycleParams,
        config: ProblemConfig | None = None,
        dt: float = 0.02,
        initial: InitialStateBox | None = None,
        limits: InputLimits | None = None,
        controller: ControllerConfig | None = None,
        plan: tuple[np.ndarray, np.ndarray] | None = None,
        start: np.ndarray | None = None,
    ) -> None:
        self.config = config or ProblemConfig()
        self.limits = limits or InputLimits()
        super().__init__(BicycleEnv(plant, dt, self.config.episode_steps, initial, self.limits, Bounds()))
        self.model, self.dt = model, dt
        self.controller = controller or ControllerConfig()
        self.names = observation_features(self.config)
        structured = self.config.framing == "structured"
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(6 if structured else 2,), dtype=np.float32)
        # Every feature is bounded: |V| ≤ bounds.speed, 1/V ≤ 1/speed_floor, |v| ≤ v_max, sin and cos.
        bound = max(Bounds().speed, 1.0 / self.controller.speed_floor, self.config.v_max, 1.0)
        self.observation_space = gym.spaces.Box(-bound, bound, shape=(len(self.names),), dtype=np.float32)
        if self.config.reward == "tracking" and (plan is None or start is None):
            raise ValueError("the tracking reward needs the plan (xi, v) and the start state")
        self.plan, self.start = plan, start
        self._x = np.zeros(5)
        self._v = np.zeros(2)
        self._k = 0

    def _draw_v(self) -> np.ndarray:
        if self.config.reward == "tracking":
            v_plan = self.plan[1]
            return v_plan[min(self._k, len(v_plan) - 1)]
        return sample_ball(self.np_random, 1, self.config.v_max)[0]

    def _observe(self) -> np.ndarray:
        v = self._v if self.config.framing == "residual" else None
        return features(self.names, self._x, v).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        tracking = self.config.reward == "tracking"
        self._x, _ = self.env.reset(seed=seed, options={"state": self.start} if tracking else None)
        self._k = 0
        self._v = self._draw_v()
        return self._observe(), {}

    def control(self, action: np.ndarray) -> np.ndarray:
        """The input the corrected controller applies for the current x, v and ``action``."""
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        if self.config.framing == "residual":
            du = np.asarray(self.config.residual_scale or SIMULATED_RESIDUAL_SCALE) * a
            controller = LinearizingController(self.model, self.controller, residual=lambda x, v: du)
        else:
            s = self.config.structured_scale
            correction = (s * a[:2], s * a[2:].reshape(2, 2))
            controller = LinearizingController(self.model, self.controller, correction=lambda x: correction)
        u = controller(self._x, self._v).u_cmd
        return clip_input(u, self._x, self.limits, self.controller.beta_max, self.dt)[0]

    def step(self, action):
        u = self.control(action)
        xi_now = xi_of_state(self._x)
        scale = np.array([self.limits.accel, self.limits.slip_rate])
        self._x, _, terminated, truncated, info = self.env.step(u / scale)  # u is within the limits
        xi_next = xi_of_state(self._x)
        self._k += 1
        if self.config.reward == "tracking":
            reward = -float(np.linalg.norm(xi_next - self.plan[0][min(self._k, len(self.plan[0]) - 1)]))
        else:
            reward = float(lfbl_reward(step_loss(self._v, xi_now, xi_next, self.dt), self.config))
        self._v = self._draw_v()
        return self._observe(), reward, terminated, truncated, {"y": info["y"]}


def e1_plan(dt: float, steps: int, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    plan = Planner(dt=dt, horizon=steps).plan(xi_of_state(start), goal)
    return plan.xi, plan.v
