"""Linear planning and tracking on the linearized car (the paper's constrained DLQR).

Planner: over ξ = (p_x, ṗ_x, p_y, ṗ_y) and v, with the exact zero-order-hold model ξ⁺ = Ā ξ + B̄ v,

    minimize    Σ_{k<N} q·‖ξ_k − ξ_f‖² + r·‖v_k‖² + w·Σ_{k≤N} ‖ξ_k − ξ_ref,k‖²
    subject to  ξ_0 = ξ_start,  ξ_N = ξ_f,  ξ_{k+1} = Ā ξ_k + B̄ v_k,
                waypoints: (p_x, p_y) at step k equal to w (or within a tolerance, ∞-norm),
                ‖v_k‖_∞ ≤ v_max (a box), or ‖v_k‖₂ ≤ v_max (the friction circle: a second-order cone).

The QP is written once in cvxpy (:meth:`Planner._model`) and compiled once per structure (horizon,
waypoint steps, whether v is bounded) to Clarabel's own data (P, A and the cones over z = (ξ, v)) by
cvxpy's ``get_problem_data``; q and b are affine in the solve's data θ (start, goal, waypoint
positions, a reference trajectory, bound), and their maps are read off the compiled program once.
A new start, goal, waypoint position, reference or bound then changes only q and b, which Clarabel
updates in place before it re-solves. (Solving the parameterized cvxpy problem each time cost about
5 ms of canonicalization per solve, four times Clarabel's own solve.)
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
    reference_weight: Annotated[float, Domain(ge=0, le=1e9)] = 0.0
    """w, weight on ‖ξ_k − ξ_ref,k‖², the plan against a reference trajectory at each step (0: none;
    a plan then takes the trajectory, ``reference``)"""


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
    """One QP structure compiled to Clarabel's form: minimize ½ zᵀPz + qᵀz subject to Az + s = b, s in
    the cones. q and b are affine in the parameters θ (start, goal, waypoint positions, bound): q = q₀ +
    Q θ, b = b₀ + M θ, found once from cvxpy's compiled program; the solver keeps its factorization
    symbolics between solves."""

    solver: clarabel.DefaultSolver
    q: tuple[np.ndarray, sp.csr_matrix]
    b: tuple[np.ndarray, sp.csr_matrix]
    columns: tuple[slice, slice]
    """where ξ and v lie in z"""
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

    def _model(self, horizon: int, waypoint_steps: tuple[int, ...], bounded: bool):
        """The plan as a cvxpy problem over ξ_0 … ξ_N and v_0 … v_{N−1}, with the data of a solve as
        parameters: (problem, variables, parameters in θ's order)."""
        import cvxpy as cp  # here, not at the top: it takes most of a second to import, once per process

        c = self.config
        a_bar, b_bar = discrete_reference(self.dt)
        xi, v = cp.Variable((horizon + 1, 4)), cp.Variable((horizon, 2))
        start, goal = cp.Parameter(4), cp.Parameter(4)
        parameters = [start, goal]
        # Written so that cvxpy adds no variable beyond ξ and v: each variable squared whole, the goal in
        # a linear term (Σ_k ‖ξ_k − ξ_f‖² less its constant; k = N adds nothing, as ξ_N = ξ_f), bounds
        # as plain rows and cones.
        cost = c.input_weight * cp.sum_squares(v)
        if c.state_weight > 0:
            cost += c.state_weight * (cp.sum_squares(xi) - 2 * cp.sum(xi @ goal))
        constraints = [xi[0] == start, xi[horizon] == goal, xi[1:] == xi[:-1] @ a_bar.T + v @ b_bar.T]
        if waypoint_steps:
            positions = cp.Parameter((len(waypoint_steps), 2))
            parameters.append(positions)
            passed = xi[list(waypoint_steps)][:, [0, 2]]
            if c.waypoint_tolerance == 0:
                constraints.append(passed == positions)
            else:
                tolerance = c.waypoint_tolerance
                constraints += [passed <= positions + tolerance, passed >= positions - tolerance]
        if c.reference_weight > 0:  # Σ_k ‖ξ_k − ξ_ref,k‖² less its constant, as the goal's term
            reference = cp.Parameter((horizon + 1, 4))
            parameters.append(reference)
            cost += c.reference_weight * (cp.sum_squares(xi) - 2 * cp.sum(cp.multiply(xi, reference)))
        if bounded:
            v_max = cp.Parameter(nonneg=True)
            parameters.append(v_max)
            if c.v_norm == "2":  # the friction circle: ‖v_k‖₂ ≤ v_max, one cone per step
                constraints.append(cp.SOC(v_max * np.ones(horizon), v, axis=1))
            else:
                constraints += [v <= v_max, v >= -v_max]
        return cp.Problem(cp.Minimize(cost), constraints), (xi, v), parameters

    def _build(self, horizon: int, waypoint_steps: tuple[int, ...], bounded: bool) -> _Structure:
        import cvxpy as cp

        problem, (xi, v), parameters = self._model(horizon, waypoint_steps, bounded)
        for p in parameters:
            p.value = np.zeros(p.shape)
        data = problem.get_problem_data(cp.CLARABEL)[0]  # Clarabel's own form at θ = 0
        compiled = data["param_prob"]
        q_map, b_map = _affine_maps(compiled, parameters)
        dims = data["dims"]
        cones = [clarabel.ZeroConeT(dims.zero)] + (
            [clarabel.NonnegativeConeT(dims.nonneg)] if dims.nonneg else []
        )
        cones += [clarabel.SecondOrderConeT(k) for k in dims.soc]
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False  # keeps the data updatable
        solver = clarabel.DefaultSolver(
            sp.csc_matrix(data["P"]), data["c"], sp.csc_matrix(data["A"]), data["b"], cones, settings
        )
        offset = compiled.var_id_to_col
        where = tuple(slice(offset[x.id], offset[x.id] + x.size) for x in (xi, v))
        return _Structure(solver, q_map, b_map, where, horizon)

    def _vectors(
        self, structure: _Structure, start, goal, waypoints: np.ndarray, bounded: bool, reference=None
    ):
        """q and b of a solve, affine in θ = (start, goal, waypoint positions, reference trajectory,
        bound), each part there only where the structure has it."""
        theta = [np.asarray(start, float), np.asarray(goal, float), waypoints.ravel(order="F")]
        if self.config.reference_weight > 0:
            theta.append(np.asarray(reference, float).ravel(order="F"))
        theta = np.concatenate(theta + ([np.array([self.config.v_max])] if bounded else []))
        (q0, q_map), (b0, b_map) = structure.q, structure.b
        return q0 + q_map @ theta, b0 + b_map @ theta

    def plan(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        waypoints: tuple[Waypoint, ...] = (),
        horizon: int | None = None,
        explain: bool = True,
        reference: np.ndarray | None = None,
    ) -> Plan:
        """Plan from ξ ``start`` to ξ ``goal`` in ``horizon`` steps (default: the config's); with a
        ``reference_weight``, near ``reference`` (ξ_ref,0 … ξ_ref,N: shape (horizon + 1, 4)).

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
        if self.config.reference_weight > 0 and np.shape(reference) != (horizon + 1, 4):
            raise ValueError(
                f"a planner with reference_weight > 0 needs a reference trajectory of shape "
                f"({horizon + 1}, 4), got {np.shape(reference)}"
            )
        bounded = bool(np.isfinite(self.config.v_max))
        structure = self._problem(horizon, tuple(w.step for w in waypoints), bounded)
        positions = np.array([w.position for w in waypoints], dtype=float).reshape(-1, 2)
        q, b = self._vectors(structure, start, goal, positions, bounded, reference)
        began = time.perf_counter()
        structure.solver.update(q=q, b=b)
        solution = structure.solver.solve()
        seconds = time.perf_counter() - began
        status = str(solution.status)
        if status not in ("Solved", "AlmostSolved"):
            if not explain:
                raise PlanInfeasible(f"the bounded plan is infeasible ({status})")
            raise PlanInfeasible(self._explain(start, goal, waypoints, horizon, status, reference))
        x = np.asarray(solution.x)
        xi, v = (x[where] for where in structure.columns)  # cvxpy lays matrices out column by column
        return Plan(
            xi=xi.reshape(horizon + 1, 4, order="F"),
            v=v.reshape(horizon, 2, order="F"),
            solve_seconds=seconds,
        )

    def _explain(self, start, goal, waypoints, horizon, status, reference=None) -> str:
        """Name the constraint that cannot be met: without the bound the problem is always feasible
        (the double integrator is controllable), so the bound is what fails; say by how much."""
        if not np.isfinite(self.config.v_max):
            return (
                f"the planner's QP ended with status '{status}' (unbounded v): check the start, goal and "
                "waypoints"
            )
        free = Planner(dataclasses.replace(self.config, v_max=float("inf")), self.dt, horizon)
        free_v = free.plan(start, goal, waypoints, horizon, reference=reference).v
        circle = self.config.v_norm == "2"
        needed = np.linalg.norm(free_v, axis=1).max() if circle else np.abs(free_v).max()
        what = "the goal" + (f" and {len(waypoints)} waypoint(s)" if waypoints else "")
        return (
            f"{what} cannot be reached in {horizon} steps ({horizon * self.dt:g} s) with "
            f"‖v‖_{'2' if circle else '∞'} ≤ v_max = {self.config.v_max:g} m/s²; the unbounded plan "
            f"needs {needed:.3g}. "
            "Raise v_max, lengthen the horizon, or move the goal"
        )


def _affine_maps(compiled, parameters: list) -> tuple[tuple, tuple]:
    """((q₀, Q), (b₀, M)) with q = q₀ + Q θ and b = b₀ + M θ, θ the parameters' values in order, each
    flattened column by column; read off cvxpy's compiled program (its parameter tensors), where b is
    the last column of the stacked [A | b] whose nonzeros the tensor maps θ to. The planner's tests
    check both against cvxpy's own compiled data at a random θ."""
    columns = np.concatenate([compiled.param_id_to_col[p.id] + np.arange(p.size) for p in parameters])
    constant = compiled.param_id_to_col[-1]
    n = compiled.x.size
    q_tensor = sp.csr_matrix(compiled.q)[:n]
    reduced = compiled.reduced_A
    reduced.cache(False)
    indices, indptr, (m, _) = reduced.problem_data_index
    last = slice(indptr[n], indptr[n + 1])  # the b column's entries in the flat [A | b] data
    pick = sp.csr_matrix(
        (np.ones(last.stop - last.start), (indices[last], np.arange(last.stop - last.start))),
        shape=(m, last.stop - last.start),
    )
    b_tensor = pick @ sp.csr_matrix(reduced.reduced_mat)[last]
    return (
        (q_tensor[:, constant].toarray().ravel(), q_tensor[:, columns]),
        (b_tensor[:, constant].toarray().ravel(), b_tensor[:, columns]),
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
