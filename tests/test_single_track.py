"""The batched single-track drift model equals CommonRoad's own function, row by row (the library is
the oracle): random states and inputs, wheels spinning, locked and turning backwards, a car at rest,
inputs past the steering's and the engine's limits, on three of the library's cars."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from vehiclemodels.utils.acceleration_constraints import acceleration_constraints
from vehiclemodels.utils.steering_constraints import steering_constraints
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std
from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

from collectors.plants.single_track import STATE, SUBSTEP, car_params, derivative, held_inputs, rk4_step, step


def _states(rng: np.random.Generator, n: int, p) -> tuple[np.ndarray, np.ndarray]:
    """States across the library's regimes, and inputs beyond the car's limits."""
    v = np.concatenate([rng.uniform(0.0, 0.3, n // 8), rng.uniform(0.3, 50.0, n - n // 8)])
    rolling = v / p.R_w

    def wheels() -> np.ndarray:  # rolling, spinning, locked, turning backwards
        kind = rng.integers(0, 4, n)
        choices = [
            rolling * rng.uniform(0.9, 1.1, n),
            rolling * rng.uniform(1.5, 4.0, n) + 5,
            0 * v,
            -rng.uniform(0, 3, n),
        ]
        return np.select([kind == k for k in range(4)], choices)

    steer = rng.uniform(-1.2 * p.steer_max, 1.2 * p.steer_max, n)
    steer[: n // 10] = np.where(rng.random(n // 10) < 0.5, p.steer_min, p.steer_max)  # at the lock
    x = np.column_stack(
        [
            rng.normal(0, 50, n),
            rng.normal(0, 50, n),
            steer,
            v,
            rng.uniform(-4, 4, n),
            rng.normal(0, 1, n),
            rng.normal(0, 0.3, n),
            wheels(),
            wheels(),
        ]
    )
    u = np.column_stack([rng.uniform(-1.5, 1.5, n) * p.steer_rate_max, rng.uniform(-1.5, 1.5, n) * p.a_max])
    return x, u


@pytest.mark.parametrize("vehicle", [1, 2, 3])
def test_the_batched_derivative_is_the_librarys_to_1e_9(vehicle):
    p, library = car_params(vehicle), setup_vehicle_parameters(vehicle_id=vehicle)
    x, u = _states(np.random.default_rng(vehicle), 3000, p)
    ours = derivative(x, u, p)
    theirs = np.array(
        [vehicle_dynamics_std(list(xi), list(ui), library) for xi, ui in zip(x, u, strict=True)]
    )
    assert ours.shape == (len(x), len(STATE)) and np.isfinite(ours).all()
    assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)
    spinning = x[:, 8] * p.R_w > 1.5 * x[:, 3] + 1
    assert spinning.sum() > 100 and (x[:, 8] == 0).sum() > 100  # the regimes were drawn


def test_the_inputs_are_held_to_the_cars_limits_as_the_library_holds_them():
    p, library = car_params(2), setup_vehicle_parameters(vehicle_id=2)
    x, u = _states(np.random.default_rng(7), 2000, p)
    rate, accel = held_inputs(x, u, p)
    assert_allclose(
        rate, [steering_constraints(d, r, library.steering) for d, r in zip(x[:, 2], u[:, 0], strict=True)]
    )
    expected = [
        acceleration_constraints(v, a, library.longitudinal) for v, a in zip(x[:, 3], u[:, 1], strict=True)
    ]
    assert_allclose(accel, expected)
    assert (np.abs(accel) <= p.a_max).all() and (np.abs(rate) <= p.steer_rate_max).all()


def test_a_step_equals_the_librarys_function_stepped_the_same_way():
    p, library = car_params(2), setup_vehicle_parameters(vehicle_id=2)
    rng = np.random.default_rng(3)
    x, u = _states(rng, 200, p)
    x[:, 7:] = np.abs(x[:, 7:])  # a state the step itself produced never turns a wheel backwards
    dt = 0.01

    def theirs(xi, ui):
        f = lambda s: np.array(vehicle_dynamics_std(list(s), list(ui), library))  # noqa: E731
        k1 = f(xi)
        k2 = f(xi + dt / 2 * k1)
        k3 = f(xi + dt / 2 * k2)
        k4 = f(xi + dt * k3)
        return xi + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    expected = np.array([theirs(xi, ui) for xi, ui in zip(x, u, strict=True)])
    expected[:, 7:] = np.maximum(expected[:, 7:], 0.0)
    assert_allclose(rk4_step(x, u, p, dt), expected, rtol=1e-9, atol=1e-9)


def test_a_car_driven_gently_turns_as_the_kinematic_bicycle_and_its_wheels_roll():
    """A small steering angle and a gentle speed-up from 10 m/s: the car turns near the kinematic
    bicycle (the nominal model a team starts from), a little less, and its wheels roll with the
    percent of slip a driven tyre needs."""
    p = car_params(2)
    v = 10.0
    x = np.array([[0.0, 0.0, 0.02, v, 0.0, 0.0, 0.0, v / p.R_w, v / p.R_w]])
    for _ in range(100):  # 2 s at 1 m/s²
        x = step(x, np.array([[0.0, 1.0]]), p, 0.02)
    # 12 m/s less what spins the wheels up (I_y_w / R_w² is 1.3 % of the car's mass) and the bend's drag
    assert 11.8 < x[0, 3] < 12.0
    kinematic_yaw_rate = x[0, 3] * np.tan(0.02) / p.wheelbase
    assert 0.95 * kinematic_yaw_rate < x[0, 5] < kinematic_yaw_rate  # 0.98× here
    assert 1.0 < x[0, 8] * p.R_w / x[0, 3] < 1.02  # the driven rear wheel: 1.1 % slip
    assert abs(x[0, 7] * p.R_w / x[0, 3] - 1) < 0.005  # the front one rolls


def test_the_substep_is_short_enough_for_the_wheels():
    """Stepping at :data:`SUBSTEP` agrees with stepping at a tenth of it on a driven and braked car
    (the wheels' speeds settle in under 2 ms: a 2 ms RK4 step errs by 0.8 rad/s, one of 20 ms more)."""
    p = car_params(2)
    rng = np.random.default_rng(5)
    n = 64
    v = rng.uniform(5, 40, n)
    x = np.column_stack(
        [
            np.zeros(n),
            np.zeros(n),
            rng.uniform(-0.1, 0.1, n),
            v,
            np.zeros(n),
            rng.normal(0, 0.1, n),
            rng.normal(0, 0.02, n),
            v / p.R_w * rng.uniform(0.97, 1.03, n),
            v / p.R_w * rng.uniform(0.97, 1.03, n),
        ]
    )
    u = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-6, 3, n)])
    fine = x
    for _ in range(200):
        fine = rk4_step(fine, u, p, 0.0001)
    assert SUBSTEP <= 0.001
    assert_allclose(step(x, u, p, 0.02), fine, rtol=1e-5, atol=1e-5)
    coarse = x
    for _ in range(10):
        coarse = rk4_step(coarse, u, p, 0.002)
    assert not np.allclose(coarse, fine, rtol=1e-3, atol=1e-3)  # 2 ms steps do not
