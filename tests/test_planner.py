"""The constrained DLQR planner and the CARE tracker against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.control.planner import (
    PlanInfeasible,
    Planner,
    PlannerConfig,
    TrackerConfig,
    Waypoint,
    minimum_energy_plan,
    tracker_gain,
)
from collectors.plants.bicycle import BicycleParams
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.linear import continuous_reference, discrete_reference, residual
from lfbl_data.schema import columns
from lfbl_data.tracking import episode_tracking
from tests.helpers import jerk

DT, N = 0.02, 250
START = np.array([0.0, 0.0, 0.0, 1.0])  # E1: origin, heading +y at 1 m/s
GOAL = np.array([5.0, 0.0, 5.0, 0.0])  # (5, 5) at rest


def kkt_plan(q: float, r: float, start, goal, horizon=N, dt=DT, w: float = 0.0, reference=None) -> np.ndarray:
    """min Σ q‖ξ_k − ξ_f‖² + r‖v_k‖² + w Σ_{k≤N} ‖ξ_k − ξ_ref,k‖² s.t. ξ_N = ξ_f, by one dense KKT
    solve over v (no QP solver)."""
    a, b = discrete_reference(dt)
    phi = [np.eye(4)]
    gamma = [np.zeros((4, 2 * horizon))]
    for k in range(horizon):
        phi.append(a @ phi[-1])
        g = a @ gamma[-1]
        g[:, 2 * k : 2 * k + 2] += b
        gamma.append(g)
    hess = r * np.eye(2 * horizon) + q * sum(g.T @ g for g in gamma[:horizon])
    grad = q * sum(g.T @ (p @ start - goal) for p, g in zip(phi[:horizon], gamma[:horizon], strict=True))
    if w > 0:
        hess = hess + w * sum(g.T @ g for g in gamma)
        grad = grad + w * sum(
            g.T @ (p @ start - ref) for p, g, ref in zip(phi, gamma, reference, strict=True)
        )
    kkt = np.block([[hess, gamma[horizon].T], [gamma[horizon], np.zeros((4, 4))]])
    rhs = np.concatenate([-grad, goal - phi[horizon] @ start])
    return np.linalg.solve(kkt, rhs)[: 2 * horizon].reshape(horizon, 2)


def test_unconstrained_plan_is_the_minimum_energy_plan():
    plan = Planner().plan(START, GOAL)
    closed = minimum_energy_plan(START, GOAL, N, DT)
    assert_allclose(plan.v, closed.v, atol=1e-6)
    assert_allclose(plan.xi, closed.xi, atol=1e-6)
    assert_allclose(plan.v, kkt_plan(0.0, 1.0, START, GOAL), atol=1e-6)


def test_state_weighted_plan_matches_the_kkt_solution():
    plan = Planner(PlannerConfig(state_weight=0.5, input_weight=2.0)).plan(START, GOAL)
    assert_allclose(plan.v, kkt_plan(0.5, 2.0, START, GOAL), atol=1e-6)


def test_a_plan_held_to_a_reference_trajectory_matches_the_kkt_solution_and_follows_it():
    """With reference_weight w the plan minimizes Σ‖v‖² + w Σ‖ξ_k − ξ_ref,k‖²: the KKT solution; a
    reference that slows down midway and speeds up again holds the plan's speed to it, within a fifth
    of the minimum-energy plan's miss (which dips to 35, not 30) at w = 1000."""
    horizon, dt = 40, 0.02
    t = np.arange(horizon + 1) * dt
    speed = 50.0 - 20.0 * np.sin(np.pi * t / t[-1]) ** 2  # along x: 50, down to 30 midway, back to 50
    reference = np.stack([np.cumsum(speed) * dt - speed[0] * dt, speed, 0 * t, 0 * t], axis=1)
    start, goal = reference[0], reference[-1]
    config = PlannerConfig(reference_weight=100.0)
    plan = Planner(config, dt, horizon).plan(start, goal, reference=reference)
    assert_allclose(
        plan.v, kkt_plan(0.0, 1.0, start, goal, horizon, dt, w=100.0, reference=reference), atol=1e-6
    )
    free = Planner(PlannerConfig(), dt, horizon).plan(start, goal)
    held = Planner(PlannerConfig(reference_weight=1000.0), dt, horizon).plan(start, goal, reference=reference)
    assert np.abs(held.xi[:, 1] - speed).max() < 0.2 * np.abs(free.xi[:, 1] - speed).max()
    with pytest.raises(ValueError, match=r"reference trajectory of shape \(41, 4\)"):
        Planner(config, dt, horizon).plan(start, goal)


def test_bounded_plan_respects_the_bound_and_the_end_and_differs_when_active():
    free = Planner().plan(START, GOAL)
    assert np.abs(free.v).max() > 1.1
    bounded = Planner(PlannerConfig(v_max=1.1)).plan(START, GOAL)
    assert np.abs(bounded.v).max() <= 1.1 + 1e-6
    assert_allclose(bounded.xi[-1], GOAL, atol=1e-6)
    assert_allclose(bounded.xi[0], START, atol=1e-9)
    assert np.abs(bounded.v - free.v).max() > 0.05


def test_the_friction_circle_bounds_the_norm_of_v_where_the_box_does_not():
    free = Planner().plan(START, GOAL)
    assert np.linalg.norm(free.v, axis=1).max() > 1.4 and np.abs(free.v).max() < 1.2
    box = Planner(PlannerConfig(v_max=1.2)).plan(START, GOAL)  # inactive: the box holds the free plan
    assert_allclose(box.v, free.v, atol=1e-5)
    circle = Planner(PlannerConfig(v_max=1.2, v_norm="2")).plan(START, GOAL)
    norms = np.linalg.norm(circle.v, axis=1)
    assert norms.max() <= 1.2 + 1e-6 and norms.max() > 1.2 - 1e-3  # the cone is met and active
    assert_allclose(circle.xi[-1], GOAL, atol=1e-6)
    wide = Planner(PlannerConfig(v_max=10.0, v_norm="2")).plan(START, GOAL)  # inactive cone
    assert_allclose(wide.v, free.v, atol=1e-5)
    with pytest.raises(PlanInfeasible, match=r"‖v‖_2 ≤ v_max = 0\.5 .*needs 1\.4"):
        Planner(PlannerConfig(v_max=0.5, v_norm="2")).plan(START, GOAL)


@pytest.mark.parametrize("tolerance", [0.0, 0.2])
def test_waypoints_are_met(tolerance):
    waypoints = (Waypoint(80, (3.0, 0.5)), Waypoint(160, (4.0, 3.0)))
    plan = Planner(PlannerConfig(waypoint_tolerance=tolerance)).plan(START, GOAL, waypoints)
    for w in waypoints:
        assert np.abs(plan.xi[w.step, [0, 2]] - w.position).max() <= tolerance + 1e-6
    if tolerance == 0.0:
        assert_allclose(plan.xi[80, [0, 2]], (3.0, 0.5), atol=1e-6)


def test_resolving_reuses_the_compiled_problem():
    planner = Planner()
    planner.plan(START, GOAL)
    planner.plan(START + 0.5, GOAL - 0.2)
    assert len(planner._problems) == 1


def test_infeasible_request_names_the_bound():
    with pytest.raises(PlanInfeasible, match=r"v_max = 0\.5 .*the unbounded plan needs 1\.2"):
        Planner(PlannerConfig(v_max=0.5)).plan(START, GOAL)
    with pytest.raises(PlanInfeasible, match="waypoint step 300"):
        Planner().plan(START, GOAL, (Waypoint(300, (1.0, 1.0)),))


def test_care_gain_and_closed_loop_stability():
    config = TrackerConfig(position_weight=50.0, velocity_weight=5.0, input_weight=0.5)
    k = tracker_gain(config)
    a, b = continuous_reference()
    q = np.diag([50.0, 5.0, 50.0, 5.0])
    p = scipy.linalg.solve_continuous_are(a, b, q, 0.5 * np.eye(2))
    assert_allclose(k, np.linalg.solve(0.5 * np.eye(2), b.T @ p), rtol=1e-12)
    # The Riccati residual vanishes and the closed loop is Hurwitz.
    assert_allclose(a.T @ p + p @ a - p @ b @ k + q, 0.0, atol=1e-9)
    assert np.linalg.eigvals(a - b @ k).real.max() < 0
    # Per axis the gain is the scalar-LQR closed form: k_p = √(q_p/r), k_v = √((q_v + 2 r k_p)/r).
    kp = np.sqrt(50.0 / 0.5)
    assert_allclose(k[0, :2], [kp, np.sqrt((5.0 + 2 * 0.5 * kp) / 0.5)], rtol=1e-9)
    # Sampled at Δt, the loop still drives the double integrator to rest.
    a_bar, b_bar = discrete_reference(DT)
    state = np.array([1.0, -0.5, -2.0, 0.3])
    for _ in range(1000):
        state = a_bar @ state - b_bar @ (k @ state)
    assert np.abs(state).max() < 1e-6


def e1_tracking(tmp_path, policy: str, model_l_r: float):
    log = e1_log(tmp_path, policy, model_l_r)
    return episode_tracking(log.steps, log.episodes)


def e1_log(tmp_path, policy: str, model_l_r: float):
    config = load_config(
        BicycleCollectConfig, overrides=[f'policy="{policy}"', "episodes=1", f"model.l_r={model_l_r}"]
    )
    return read_log(collect_bicycle(config, tmp_path / f"{policy}-{model_l_r}.mcap", progress=False)["path"])


def test_oracle_open_loop_ends_within_the_zero_order_hold_error(tmp_path):
    log = e1_log(tmp_path, "planner", model_l_r=1.0)
    # ξ_{k+1} = Ā ξ_k + B̄ v_k − r_k on the plant and ξ_ref,k+1 = Ā ξ_ref,k + B̄ v_k on the plan, so
    # the end error is exactly −Σ Ā^{N−1−k} r_k; each ‖r_k‖ is bounded by the ZOH floor of
    # tests/test_controller.py, which bounds the end error.
    r = residual(log.steps, log.episodes, DT)
    a_bar, _ = discrete_reference(DT)
    powers = [np.linalg.matrix_power(a_bar, N - 1 - k) for k in range(N)]
    end_error = -sum(p @ rk for p, rk in zip(powers, r, strict=True))
    row = log.episodes.row(0, named=True)
    final_xi = np.array(
        [row["final.y.p_x"], row["final.ydot.v_x"], row["final.y.p_y"], row["final.ydot.v_y"]]
    )
    assert_allclose(final_xi - GOAL, end_error, atol=1e-9)
    x = log.steps.select(columns("x")).to_numpy()
    u = log.steps.select(columns("u")).to_numpy()
    step_bound = np.sqrt(1.25 * (DT**4 / 4 + DT**6 / 36)) * np.linalg.norm(
        jerk(x, u, BicycleParams()), axis=1
    )
    # The leading-order floor holds while the car moves; arriving at rest (the last few steps, V → 0
    # and the speed guard) its remainder is not small, so there the measured residual is used.
    moving = (x[:, 3] > 0.3) & ~log.steps["speed_guard"].to_numpy()
    assert moving[:200].all() and (np.linalg.norm(r, axis=1)[moving] <= step_bound[moving]).all()
    per_step = np.where(moving, step_bound, np.linalg.norm(r, axis=1))
    bound = sum(np.linalg.norm(p[[0, 2]], 2) * b for p, b in zip(powers, per_step, strict=True))
    error = episode_tracking(log.steps, log.episodes)["final_position_error"][0]
    assert error <= bound
    assert 0.01 < error < 0.1  # the ZOH error is real: about 4.5 cm for E1


def test_e1_baselines_nominal_and_oracle(tmp_path):
    returns = {
        (policy, l_r): e1_tracking(tmp_path, policy, l_r)
        for policy in ("planner", "tracked")
        for l_r in (0.5, 1.0)
    }
    nominal, oracle = returns[("planner", 0.5)], returns[("planner", 1.0)]
    # The independent implementation gets nominal ≈ −312 and oracle ≈ −7 on this task.
    assert nominal["tracking_return"][0] == pytest.approx(-312, abs=2)
    assert oracle["tracking_return"][0] == pytest.approx(-7, abs=0.5)
    assert returns[("tracked", 0.5)]["final_position_error"][0] < 0.01
    assert returns[("tracked", 1.0)]["tracking_return"][0] > returns[("tracked", 0.5)]["tracking_return"][0]


def test_references_are_logged_with_the_plan(tmp_path):
    log = e1_log(tmp_path, "planner", model_l_r=0.5)
    plan = Planner().plan(START, GOAL)
    assert_allclose(log.steps.select(columns("xi_ref")).to_numpy(), plan.xi[:-1], atol=1e-9)
    assert_allclose(log.steps.select(columns("v_ref")).to_numpy(), plan.v, atol=1e-9)
    assert_allclose(log.steps.select(columns("v")).to_numpy(), plan.v, atol=1e-9)  # open loop: v = v_ref
    assert_allclose(
        log.episodes.select("goal.p_x", "goal.v_x", "goal.p_y", "goal.v_y").to_numpy()[0], GOAL, atol=1e-9
    )


@pytest.mark.parametrize("policy", ["receding", "receding-tracked"])
def test_receding_horizon_reaches_the_goal_despite_the_mismatch(tmp_path, policy):
    tracking = e1_tracking(tmp_path, policy, 0.5)
    assert tracking["final_position_error"][0] < 0.05


@pytest.mark.parametrize(
    "config",
    [
        PlannerConfig(v_max=3.0, v_norm="2", state_weight=0.5),
        PlannerConfig(v_max=3.0, waypoint_tolerance=0.2),
        PlannerConfig(v_max=3.0, v_norm="2", waypoint_tolerance=0.2, reference_weight=10.0),
    ],
)
def test_the_compiled_maps_give_cvxpy_own_data_for_any_plan(config):
    """q and b from the maps read off once equal what cvxpy compiles for the same data, and P and A
    do not move with it (the parameters enter q and b alone)."""
    import cvxpy as cp

    planner = Planner(config, 0.05, 30)
    structure = planner._problem(30, (10, 20), True)
    problem, _, parameters = planner._model(30, (10, 20), True)
    rng = np.random.default_rng(3)
    start, goal, positions = rng.normal(size=4), rng.normal(size=4), rng.normal(size=(2, 2))
    reference = rng.normal(size=(31, 4)) if config.reference_weight > 0 else None
    values = (start, goal, positions) + ((reference,) if reference is not None else ()) + (3.0,)
    for p, value in zip(parameters, values, strict=True):
        p.value = value
    data = problem.get_problem_data(cp.CLARABEL)[0]
    q, b = planner._vectors(structure, start, goal, positions, True, reference)
    assert_allclose(q, data["c"], atol=1e-12)
    assert_allclose(b, data["b"], atol=1e-12)
    for p in parameters:
        p.value = np.zeros(p.shape)
    base = problem.get_problem_data(cp.CLARABEL)[0]
    assert (abs(base["A"] - data["A"]).max(), abs(base["P"] - data["P"]).max()) == (0, 0)
