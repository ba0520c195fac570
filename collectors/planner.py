"""Linear planning and tracking on the linearized car (the paper's constrained DLQR).

Planner: over ξ = (p_x, ṗ_x, p_y, ṗ_y) and v, with the exact zero-order-hold model ξ⁺ = Ā ξ + B̄ v,

    minimize    Σ_{k<N} q·‖ξ_k − ξ_f‖² + r·‖v_k‖²
    subject to  ξ_0 = ξ_start,  ξ_N = ξ_f,  ξ_{k+1} = Ā ξ_k + B̄ v_k,
                waypoints: (p_x, p_y) at step k equal to w (or within a tolerance, ∞-norm),
                ‖v_k‖_∞ ≤ v_max (a box), or ‖v_k‖₂ ≤ v_max (the friction circle: a second-order cone).

The QP is built once per structure (horizon, waypoint steps, whether v is bounded) as Clarabel's
own data (P, A and the cones over z = (ξ_0 … ξ_N, v_0 … v_{N−1})); a new start, goal, waypoint
position or bound changes only the vectors q and b, which Clarabel updates in place before it
re-solves. (A parameterized cvxpy problem did the same at about 5 ms of canonicalization per solve,
four times Clarabel's own solve.)
With q = 0 and no bound the plan is the minimum-energy control, which :func:`minimum_energy_plan`
gives in closed form (the test and benchmark baseline).

Tracker: the continuous-time LQR on (A′, B′) from the CARE, v = v_ref − K (ξ − ξ_ref).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import clarabel
import numpy as np
import scipy.linalg
import scipy.sparse as sp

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
    """bound on ‖v_k‖ [m/s²] in the norm ``v_norm``; inf for none"""
    v_norm: Literal["inf", "2"] = "inf"
    """inf: a box, |v_x|, |v_y| ≤ v_max; 2: the friction circle ‖v_k‖₂ ≤ v_max (v is the output
    acceleration, so this is the tyres' limit), one second-order cone per step"""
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


@dataclass
class _Structure:
    """One QP structure in Clarabel's form: minimize ½ zᵀPz + qᵀz subject to Az + s = b, s in the
    cones (equalities first, then the inequality rows); the solver keeps its factorization symbolics
    between solves."""

    solver: clarabel.DefaultSolver
    base_q: np.ndarray
    equalities: int
    horizon: int


class Planner:
    """Constrained DLQR plans; one QP per structure, re-solved with new data.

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
        self._problems: dict[tuple, _Structure] = {}

    def _problem(self, horizon: int, waypoint_steps: tuple[int, ...], bounded: bool) -> _Structure:
        key = (horizon, waypoint_steps, bounded)
        if key not in self._problems:
            self._problems[key] = self._build(horizon, waypoint_steps, bounded)
        return self._problems[key]

    def _build(self, horizon: int, waypoint_steps: tuple[int, ...], bounded: bool) -> _Structure:
        c = self.config
        a_bar, b_bar = discrete_reference(self.dt)
        n_xi, n = 4 * (horizon + 1), 4 * (horizon + 1) + 2 * horizon
        xi = np.arange(n_xi).reshape(horizon + 1, 4)  # column of each ξ_k entry in z
        v = n_xi + np.arange(2 * horizon).reshape(horizon, 2)
        eye4 = sp.identity(4, format="csr")
        start = sp.csr_matrix((np.ones(4), (np.arange(4), xi[0])), shape=(4, n))
        goal = sp.csr_matrix((np.ones(4), (np.arange(4), xi[horizon])), shape=(4, n))
        # ξ_{k+1} − Ā ξ_k − B̄ v_k = 0 for every k, as one block-banded matrix.
        shift = sp.kron(sp.eye(horizon, horizon + 1, k=1), eye4) - sp.kron(
            sp.eye(horizon, horizon + 1), a_bar
        )
        dynamics = sp.hstack([shift, -sp.kron(sp.identity(horizon), b_bar)])
        positions = [xi[step, [0, 2]] for step in waypoint_steps]
        rows = sp.csr_matrix(
            (
                np.ones(2 * len(positions)),
                (np.arange(2 * len(positions)), np.ravel(positions or np.zeros((0, 2)))),
            ),
            shape=(2 * len(positions), n),
        )
        equalities = [start, dynamics, goal] + ([rows] if c.waypoint_tolerance == 0 else [])
        inequalities = [rows, -rows] if c.waypoint_tolerance > 0 else []
        pick = sp.csr_matrix(
            (np.ones(2 * horizon), (np.arange(2 * horizon), v.ravel())), shape=(2 * horizon, n)
        )
        circle = bounded and c.v_norm == "2"
        if bounded and not circle:
            inequalities += [pick, -pick]
        cones_of_v = []
        if circle:  # per step, s = (v_max, v_x, v_y) − (0, −v) … in the cone ‖(s_1, s_2)‖ ≤ s_0
            rows_per_step = [
                sp.vstack([sp.csr_matrix((1, n)), -pick[2 * k : 2 * k + 2]]) for k in range(horizon)
            ]
            inequalities += rows_per_step
            cones_of_v = [clarabel.SecondOrderConeT(3)] * horizon
        a = sp.vstack(equalities + inequalities, format="csc")
        n_eq = sum(m.shape[0] for m in equalities)
        n_soc = 3 * len(cones_of_v)
        weights = np.zeros(n)
        weights[v.ravel()] = 2 * c.input_weight
        weights[xi[:horizon].ravel()] = 2 * c.state_weight
        n_nonneg = a.shape[0] - n_eq - n_soc
        cones = (
            [clarabel.ZeroConeT(n_eq)]
            + ([clarabel.NonnegativeConeT(n_nonneg)] if n_nonneg else [])
            + cones_of_v
        )
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # keeps the data updatable
        solver = clarabel.DefaultSolver(
            sp.diags(weights, format="csc"), np.zeros(n), a, np.zeros(a.shape[0]), cones, settings
        )
        return _Structure(solver, np.zeros(n), n_eq, horizon)

    def _vectors(self, structure: _Structure, start, goal, waypoints: np.ndarray, bounded: bool):
        """q and b of a solve: the goal enters q (the state weight) and b (the end), the start and
        waypoints b."""
        c, horizon = self.config, structure.horizon
        q = structure.base_q.copy()
        q[: 4 * horizon] = -2 * c.state_weight * np.tile(goal, horizon)
        b = [np.asarray(start, float), np.zeros(4 * horizon), np.asarray(goal, float)]
        flat = waypoints.ravel()
        if c.waypoint_tolerance == 0:
            b.append(flat)
        else:
            b += [flat + c.waypoint_tolerance, -flat + c.waypoint_tolerance]
        if bounded and c.v_norm == "2":
            b.append(np.tile([c.v_max, 0.0, 0.0], horizon))
        elif bounded:
            b.append(np.full(4 * horizon, c.v_max))
        return q, np.concatenate(b)

    def plan(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        waypoints: tuple[Waypoint, ...] = (),
        horizon: int | None = None,
        explain: bool = True,
    ) -> Plan:
        """Plan from ξ ``start`` to ξ ``goal`` in ``horizon`` steps (default: the config's).

        Raises:
            PlanInfeasible: the goal or a waypoint cannot be met within ‖v‖_∞ ≤ v_max in time; with
                ``explain`` its message says by how much (one more solve, which a caller that falls
                back to another plan does not need).
        """
        horizon = horizon or self.horizon
        for w in waypoints:
            if not 0 < w.step < horizon:
                raise PlanInfeasible(
                    f"waypoint step {w.step} lies outside the plan's steps 1 … {horizon - 1}"
                )
        bounded = bool(np.isfinite(self.config.v_max))
        structure = self._problem(horizon, tuple(w.step for w in waypoints), bounded)
        positions = np.array([w.position for w in waypoints], dtype=float).reshape(-1, 2)
        q, b = self._vectors(structure, start, goal, positions, bounded)
        began = time.perf_counter()
        structure.solver.update(q=q, b=b)
        solution = structure.solver.solve()
        seconds = time.perf_counter() - began
        status = str(solution.status)
        if status not in ("Solved", "AlmostSolved"):
            if not explain:
                raise PlanInfeasible(f"the bounded plan is infeasible ({status})")
            raise PlanInfeasible(self._explain(start, goal, waypoints, horizon, status))
        x = np.asarray(solution.x)
        split = 4 * (horizon + 1)
        return Plan(
            xi=x[:split].reshape(horizon + 1, 4), v=x[split:].reshape(horizon, 2), solve_seconds=seconds
        )

    def _explain(self, start, goal, waypoints, horizon, status) -> str:
        """Name the constraint that cannot be met: without the bound the problem is always feasible
        (the double integrator is controllable), so the bound is what fails; say by how much."""
        if not np.isfinite(self.config.v_max):
            return (
                f"the planner's QP ended with status '{status}' (unbounded v): check the start, goal and "
                "waypoints"
            )
        free = Planner(dataclasses.replace(self.config, v_max=float("inf")), self.dt, horizon)
        free_v = free.plan(start, goal, waypoints, horizon).v
        circle = self.config.v_norm == "2"
        needed = np.linalg.norm(free_v, axis=1).max() if circle else np.abs(free_v).max()
        what = "the goal" + (f" and {len(waypoints)} waypoint(s)" if waypoints else "")
        return (
            f"{what} cannot be reached in {horizon} steps ({horizon * self.dt:g} s) with "
            f"‖v‖_{'2' if circle else '∞'} ≤ v_max = {self.config.v_max:g} m/s²; the unbounded plan "
            f"needs {needed:.3g}. "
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
