"""Exploratory virtual-input policies.

A policy gives the virtual input v for a batch of episodes. Its randomness is drawn up front, per
episode, from that episode's own generator (:meth:`draw`), so an episode is reproduced by its seed
alone, whatever batch it ran in. Planner policies (closed loop in x) draw nothing and read x instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from collectors.control.planner import PlanInfeasible, Planner, Waypoint
from collectors.plants.bicycle import outputs
from lfbl_data.linear import xi_from_outputs


class VirtualInputPolicy(Protocol):
    def draw(self, rng: np.random.Generator, steps: int) -> np.ndarray:
        """This episode's random draws, shape (steps, 2)."""
        ...

    def __call__(self, k: int, x: np.ndarray, drawn: np.ndarray) -> np.ndarray:
        """v at step ``k`` for states x (n, 5), given each episode's draws at step k (n, 2)."""
        ...


def sample_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """n points uniform on the disc ‖v‖ ≤ radius."""
    angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, size=n))
    return np.stack([r * np.cos(angle), r * np.sin(angle)], axis=-1)


@dataclass(frozen=True)
class RandomBallPolicy:
    """v uniform on the disc ‖v‖ ≤ v_max, a fresh draw every ``hold_steps`` steps.

    With ``speed_gain`` > 0 each episode also draws a target speed s* uniformly from ``speed_range``
    and v gains a pull speed_gain · (s* − V) along the direction of travel (ψ + β): random draws
    alone keep the speed near where the episode started, so a log would hold few of the stops,
    slow starts and speed-guard states that tasks ending at rest visit.
    """

    v_max: float = 1.0
    hold_steps: int = 1
    speed_gain: float = 0.0
    speed_range: tuple[float, float] = (0.0, 3.0)

    def draw(self, rng: np.random.Generator, steps: int) -> np.ndarray:
        holds = -(-steps // self.hold_steps)
        drawn = np.repeat(sample_ball(rng, holds, self.v_max), self.hold_steps, axis=0)[:steps]
        if self.speed_gain == 0:
            return drawn
        target = rng.uniform(*self.speed_range)
        return np.column_stack([drawn, np.full(steps, target)])

    def __call__(self, k: int, x: np.ndarray, drawn: np.ndarray) -> np.ndarray:
        if self.speed_gain == 0:
            return drawn
        heading = x[:, 2] + x[:, 4]
        pull = self.speed_gain * (drawn[:, 2] - x[:, 3])
        return drawn[:, :2] + pull[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


class PlanPolicy:
    """Follow a plan: open loop (v = v_ref, the paper's way) or tracked (v = v_ref − K (ξ − ξ_ref)).

    Args:
        xi_ref: planned ξ_0 … ξ_N, shape (N+1, 4) shared by every episode, or (n, N+1, 4).
        v_ref: planned v_0 … v_{N−1}, shape (N, 2) or (n, N, 2).
        gain: the tracker's K (2, 4); None executes the plan open loop.

    Past the plan's end the reference stays at ξ_N with v_ref = 0.
    """

    def __init__(self, xi_ref: np.ndarray, v_ref: np.ndarray, gain: np.ndarray | None = None) -> None:
        self.xi_ref = np.asarray(xi_ref, dtype=float)
        self.v_ref = np.asarray(v_ref, dtype=float)
        self.gain = gain

    def draw(self, rng: np.random.Generator, steps: int) -> np.ndarray:
        return np.zeros((steps, 2))

    @property
    def goal(self) -> np.ndarray:
        return self.xi_ref[..., -1, :]

    def reference(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(ξ_ref,k, v_ref,k) in force at step k."""
        if k >= self.v_ref.shape[-2]:
            return self.goal, np.zeros_like(self.v_ref[..., 0, :])
        return self.xi_ref[..., k, :], self.v_ref[..., k, :]

    def __call__(self, k: int, x: np.ndarray, drawn: np.ndarray) -> np.ndarray:
        xi_ref, v_ref = self.reference(k)
        v = np.broadcast_to(v_ref, drawn.shape).copy()
        if self.gain is not None:
            v -= (xi_of_state(x) - xi_ref) @ self.gain.T
        return v


def xi_of_state(x: np.ndarray) -> np.ndarray:
    """ξ = (p_x, ṗ_x, p_y, ṗ_y) of bicycle states (..., 5)."""
    return xi_from_outputs(*outputs(x))


class RecedingPolicy(PlanPolicy):
    """Re-plan every ``replan_every`` steps from the measured ξ to the goal over the remaining horizon
    (the paper's "MPC-like" future work), following each plan open loop or tracked in between.

    A re-plan that the bound makes infeasible keeps the plan in force (counted in ``failed_replans``).
    """

    def __init__(
        self,
        planner: Planner,
        goal: np.ndarray,
        replan_every: int,
        waypoints: tuple[Waypoint, ...] = (),
        gain: np.ndarray | None = None,
    ) -> None:
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        horizon = planner.horizon
        super().__init__(np.tile(np.asarray(goal, float), (horizon + 1, 1)), np.zeros((horizon, 2)), gain)
        self.planner = planner
        self.goal_state = np.asarray(goal, dtype=float)
        self.replan_every = replan_every
        self.waypoints = waypoints
        self.failed_replans = 0

    def __call__(self, k: int, x: np.ndarray, drawn: np.ndarray) -> np.ndarray:
        remaining = self.planner.horizon - k
        if k % self.replan_every == 0 and remaining >= 2:
            if k == 0:  # a new batch: one reference per episode
                self.xi_ref = np.tile(self.goal_state, (len(x), self.planner.horizon + 1, 1))
                self.v_ref = np.zeros((len(x), self.planner.horizon, 2))
            ahead = tuple(Waypoint(w.step - k, w.position) for w in self.waypoints if w.step > k)
            for i, start in enumerate(xi_of_state(x)):
                try:
                    plan = self.planner.plan(start, self.goal_state, ahead, remaining)
                except PlanInfeasible:
                    self.failed_replans += 1
                    continue
                self.xi_ref[i, k:] = plan.xi
                self.v_ref[i, k:] = plan.v
        return super().__call__(k, x, drawn)
