"""Linear planning and tracking on the linearized car (DESIGN.md §3, the paper's constrained DLQR).

Planner: over ξ = (p_x, ṗ_x, p_y, ṗ_y) and v, with the exact zero-order-hold model ξ⁺ = Ā ξ + B̄ v,

    minimize    Σ_{k<N} q·‖ξ_k − ξ_f‖² + r·‖v_k‖²
    subject to  ξ_0 = ξ_start,  ξ_N = ξ_f,  ξ_{k+1} = Ā ξ_k + B̄ v_k,
                waypoints: (p_x, p_y) at step k equal to w (or within a tolerance, ∞-norm),
                ‖v_k‖_∞ ≤ v_max.

It is built once per structure (horizon, waypoint steps, whether v is bounded) as a parameterized
(DPP) cvxpy problem, so a new start, goal, waypoint position or bound only re-solves with Clarabel.
With q = 0 and no bound the plan is the minimum-energy control, which :func:`minimum_energy_plan`
gives in closed form (the test and benchmark baseline).

Tracker: the continuous-time LQR on (A′, B′) from the CARE, v = v_ref − K (ξ − ξ_ref).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Annotated

import cvxpy as cp
import numpy as np
import scipy.linalg

from lfbl_data.config import Domain
from lfbl_data.errors import LfblError
from lfbl_data.linear import continuous_reference, discrete_reference


class PlanInfeasible(LfblError, ValueError):
    """No plan meets the requested constraints; the message names the one that cannot be met."""


@dataclass(frozen=True)
class PlannerConfig:
    """The constrained discrete LQR planner."""

    state_weight: Annotated[float, Domain(ge=0, le=1e9)] = 0.0
    """q, weight on ‖ξ_k − ξ_f‖² (0: the minimum-energy plan)"""
    input_weight: Annotated[float, Domain(gt=0, le=1e9)] = 1.0
    """r, weight on ‖v_k‖²"""
    v_max: Annotated[float, Domain(gt=0, finite=False)] = float("inf")
    """bound on ‖v_k‖_∞ [m/s²]; inf for none"""
    waypoint_tolerance: Annotated[float, Domain(ge=0)] = 0.0
    """0: pass each waypoint exactly; > 0: within this distance per axis [m]"""


@dataclass(frozen=True)
class Waypoint:
    step: int
    """plan step at which to pass"""
    position: tuple[float, float]
    """(p_x, p_y) [m]"""


@dataclass
class Plan:
    xi: np.ndarray
    """ξ_0 … ξ_N, shape (N+1, 4)"""
    v: np.ndarray
    """v_0 … v_{N−1}, shape (N, 2)"""
    solve_seconds: float


class Planner:
    """Constrained DLQR plans; one compiled cvxpy problem per structure, re-solved with new data.

    Args:
        config: weights, bound and waypoint tolerance.
        dt: the plan's step [s], equal to the plant's.
        horizon: N, the default number of steps of a plan.
    """

    def __init__(self, config: PlannerConfig | None = None, dt: float = 0.02, horizon: int = 250) -> None:
        if horizon < 2 or dt <= 0:
            raise ValueError(f"the plan horizon must be >= 2 steps and dt > 0, got {horizon}, {dt}")
        self.config = config or PlannerConfig()
        self.dt = dt
        self.horizon = horizon
        self._problems: dict[tuple, tuple[cp.Problem, dict]] = {}

    def _problem(self, horizon: int, waypoint_steps: tuple[int, ...], bounded: bool):
        key = (horizon, waypoint_steps, bounded)
        if key in self._problems:
            return self._problems[key]
        c = self.config
        a_bar, b_bar = discrete_reference(self.dt)
        xi = cp.Variable((horizon + 1, 4), name="xi")
        v = cp.Variable((horizon, 2), name="v")
        params = {
            "start": cp.Parameter(4, name="start"),
            "goal": cp.Parameter(4, name="goal"),
            "waypoints": cp.Parameter((max(len(waypoint_steps), 1), 2), name="waypoints"),
            "v_max": cp.Parameter(nonneg=True, name="v_max"),
        }
        constraints = [
            xi[0] == params["start"],
            xi[1:] == xi[:-1] @ a_bar.T + v @ b_bar.T,
            xi[horizon] == params["goal"],
        ]
        for i, step in enumerate(waypoint_steps):
            position = xi[step, [0, 2]]
            if c.waypoint_tolerance > 0:
                offset = position - params["waypoints"][i]
                constraints += [offset <= c.waypoint_tolerance, -offset <= c.waypoint_tolerance]
            else:
                constraints.append(position == params["waypoints"][i])
        if bounded:  # as two linear sides: cp.abs would add an auxiliary variable per entry
            constraints += [v <= params["v_max"], -v <= params["v_max"]]
        cost = c.input_weight * cp.sum_squares(v)
        if c.state_weight > 0:
            goal_rows = np.ones((horizon, 1)) @ cp.reshape(params["goal"], (1, 4), order="C")
            cost += c.state_weight * cp.sum_squares(xi[:-1] - goal_rows)
        problem = cp.Problem(cp.Minimize(cost), constraints)
        assert problem.is_dpp()
        self._problems[key] = (problem, {"xi": xi, "v": v, **params})
        return self._problems[key]

    def plan(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        waypoints: tuple[Waypoint, ...] = (),
        horizon: int | None = None,
    ) -> Plan:
        """Plan from ξ ``start`` to ξ ``goal`` in ``horizon`` steps (default: the config's).

        Raises:
            PlanInfeasible: the goal or a waypoint cannot be met within ‖v‖_∞ ≤ v_max in time.
        """
        horizon = horizon or self.horizon
        for w in waypoints:
            if not 0 < w.step < horizon:
                raise PlanInfeasible(
                    f"waypoint step {w.step} lies outside the plan's steps 1 … {horizon - 1}"
                )
        bounded = np.isfinite(self.config.v_max)
        problem, var = self._problem(horizon, tuple(w.step for w in waypoints), bounded)
        var["start"].value = np.asarray(start, dtype=float)
        var["goal"].value = np.asarray(goal, dtype=float)
        var["waypoints"].value = (
            np.array([w.position for w in waypoints], dtype=float) if waypoints else np.zeros((1, 2))
        )
        var["v_max"].value = self.config.v_max if bounded else 0.0
        began = time.perf_counter()
        problem.solve(solver=cp.CLARABEL)
        seconds = time.perf_counter() - began
        if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            raise PlanInfeasible(self._explain(start, goal, waypoints, horizon, problem.status))
        return Plan(xi=np.asarray(var["xi"].value), v=np.asarray(var["v"].value), solve_seconds=seconds)

    def _explain(self, start, goal, waypoints, horizon, status) -> str:
        """Name the constraint that cannot be met: without the bound the problem is always feasible
        (the double integrator is controllable), so the bound is what fails; say by how much."""
        if not np.isfinite(self.config.v_max):
            return f"the planner's QP ended with status '{status}' (unbounded v): check start and goal"
        free = Planner(dataclasses.replace(self.config, v_max=float("inf")), self.dt, horizon)
        needed = np.abs(free.plan(start, goal, waypoints, horizon).v).max()
        what = "the goal" + (f" and {len(waypoints)} waypoint(s)" if waypoints else "")
        return (
            f"{what} cannot be reached in {horizon} steps ({horizon * self.dt:g} s) with "
            f"‖v‖_∞ ≤ v_max = {self.config.v_max:g} m/s²; the unbounded plan needs {needed:.3g}. "
            "Raise v_max, lengthen the horizon, or move the goal"
        )


def minimum_energy_plan(start: np.ndarray, goal: np.ndarray, horizon: int, dt: float) -> Plan:
    """The unconstrained minimum-energy plan in closed form (controllability Gramian).

    v_k = B̄ᵀ (Āᵀ)^{N−1−k} W⁻¹ (ξ_f − Ā^N ξ_0) with W = Σ_j Ā^j B̄ B̄ᵀ (Āᵀ)^j.
    """
    began = time.perf_counter()
    a_bar, b_bar = discrete_reference(dt)
    powers = [np.eye(4)]
    for _ in range(horizon):
        powers.append(a_bar @ powers[-1])
    # Column block k of the reachability matrix: Ā^{N−1−k} B̄.
    reach = np.hstack([powers[horizon - 1 - k] @ b_bar for k in range(horizon)])
    gramian = reach @ reach.T
    multiplier = np.linalg.solve(gramian, np.asarray(goal) - powers[horizon] @ np.asarray(start))
    v = (reach.T @ multiplier).reshape(horizon, 2)
    xi = np.empty((horizon + 1, 4))
    xi[0] = start
    for k in range(horizon):
        xi[k + 1] = a_bar @ xi[k] + b_bar @ v[k]
    return Plan(xi=xi, v=v, solve_seconds=time.perf_counter() - began)


@dataclass(frozen=True)
class TrackerConfig:
    """The continuous-time LQR tracker v = v_ref − K (ξ − ξ_ref)."""

    position_weight: Annotated[float, Domain(gt=0, le=1e9)] = 100.0
    """Q entries on p_x, p_y"""
    velocity_weight: Annotated[float, Domain(ge=0, le=1e9)] = 10.0
    """Q entries on ṗ_x, ṗ_y"""
    input_weight: Annotated[float, Domain(gt=0, le=1e9)] = 1.0
    """R = r·I"""


def tracker_gain(config: TrackerConfig | None = None) -> np.ndarray:
    """K = R⁻¹ B′ᵀ P with P from the continuous algebraic Riccati equation, shape (2, 4)."""
    c = config or TrackerConfig()
    a, b = continuous_reference()
    q = np.diag([c.position_weight, c.velocity_weight, c.position_weight, c.velocity_weight])
    r = c.input_weight * np.eye(2)
    p = scipy.linalg.solve_continuous_are(a, b, q, r)
    return np.linalg.solve(r, b.T @ p)
