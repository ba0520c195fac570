"""The batched multi-body model equals CommonRoad's own ``vehicle_dynamics_mb``, row by row (the library
is the oracle): random states around the car at rest on its suspension and far from it, wheels
rolling, spinning, locked and turning backwards, the low-speed switch to the kinematic model, inputs
past the car's limits, on three of the library's cars; and a drive stepped from the library's own
initial state stays on its suspension."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
from vehiclemodels.vehicle_parameters import setup_vehicle_parameters

from collectors.plants.multi_body import STATE, body_params, derivative, initial_state, step
from collectors.plants.single_track import car_params


def _states(rng: np.random.Generator, n: int, vehicle: int) -> tuple[np.ndarray, np.ndarray]:
    p = car_params(vehicle)
    v = np.concatenate([rng.uniform(-0.1, 0.1, n // 8), rng.uniform(-3, 45, n - n // 8)])
    start = np.column_stack(
        [rng.normal(0, 50, n), rng.normal(0, 50, n), rng.uniform(-1.2, 1.2, n) * p.steer_max, v,
         rng.uniform(-4, 4, n), rng.normal(0, 0.5, n), rng.normal(0, 0.1, n)]
    )  # fmt: skip
    x = initial_state(start, vehicle)
    x[:, 6:23] += rng.normal(0, 1, (n, 17)) * np.array(
        [0.05, 0.3, 0.03, 0.3, 0.5, 0.02, 0.2] + [0.03, 0.3, 0.5, 0.01, 0.2] * 2
    )
    rolling = np.abs(v)[:, None] / p.R_w
    kind = rng.integers(0, 4, (n, 4))  # rolling, spinning, locked, turning backwards
    wheels = [rolling * rng.uniform(0.9, 1.1, (n, 4)), rolling * rng.uniform(1.5, 4, (n, 4)) + 5,
              0 * rolling + np.zeros((n, 4)), -rng.uniform(0, 3, (n, 4))]  # fmt: skip
    x[:, 23:27] = np.select([kind == k for k in range(4)], wheels)
    x[:, 27:29] = rng.normal(0, 0.01, (n, 2))
    u = np.column_stack([rng.uniform(-1.5, 1.5, n) * p.steer_rate_max, rng.uniform(-1.5, 1.5, n) * p.a_max])
    return x, u


def _library(x: np.ndarray, u: np.ndarray, vehicle: int) -> tuple[np.ndarray, np.ndarray]:
    """The library's derivative of each row it is defined at (it divides by a wheel's rolling speed,
    which raises where that is 0: a car going backwards faster than 0.1 m/s), and those rows."""
    library = setup_vehicle_parameters(vehicle_id=vehicle)
    rows, out = [], []
    for i, (xi, ui) in enumerate(zip(x, u, strict=True)):
        try:
            out.append(vehicle_dynamics_mb(xi.tolist(), ui.tolist(), library))  # a copy: it clamps wheels
            rows.append(i)
        except ZeroDivisionError:
            continue
    return np.array(rows), np.array(out)


@pytest.mark.parametrize("vehicle", [1, 2, 3])
def test_the_batched_multi_body_derivative_is_the_librarys_to_1e_9(vehicle):
    x, u = _states(np.random.default_rng(vehicle), 2000, vehicle)
    rows, theirs = _library(x, u, vehicle)
    ours = derivative(x, u, car_params(vehicle), body_params(vehicle))
    assert ours.shape == (len(x), len(STATE)) and len(rows) > 0.9 * len(x)
    assert np.isfinite(ours[rows]).all()
    assert_allclose(ours[rows], theirs, rtol=1e-9, atol=1e-9)
    kinematic, backwards = np.abs(x[rows, 3]) < 0.1, (x[rows, 23:27] < 0).any(axis=1)
    assert kinematic.sum() > 100 and backwards.sum() > 100  # the regimes were drawn


def test_a_drive_stepped_here_is_the_librarys_function_stepped_the_same_way():
    """From the library's own initial state at 20 m/s, 0.5 s of gentle acceleration in RK4 steps of
    1 ms: the same states as the library's function in the same steps (1e-9), the car speeding up as
    commanded, level (roll and pitch under a degree) and its wheels rolling. (Both drift into a slow
    yaw on a straight, 0.006 rad in 2 s: the model's own behaviour.)"""
    p, q, library = car_params(2), body_params(2), setup_vehicle_parameters(vehicle_id=2)
    ours = theirs = initial_state(np.array([[0.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0]]))[0]
    u, dt = np.array([0.0, 1.0]), 0.001

    def f(x: np.ndarray) -> np.ndarray:
        return np.array(vehicle_dynamics_mb(x.tolist(), u.tolist(), library))

    for _ in range(500):
        k1 = f(theirs)
        k2 = f(theirs + dt / 2 * k1)
        k3 = f(theirs + dt / 2 * k2)
        k4 = f(theirs + dt * k3)
        theirs = theirs + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        theirs[23:27] = np.maximum(theirs[23:27], 0.0)
    ours = step(ours[None], u[None], p, q, 0.5)[0]
    assert_allclose(ours, theirs, rtol=1e-9, atol=1e-9)
    assert 20.4 < ours[3] < 20.6 and abs(ours[6]) < np.radians(1) and abs(ours[8]) < np.radians(1)
    assert_allclose(ours[23:27] * p.R_w, ours[3], rtol=0.03)


def test_either_tyre_model_starts_and_reads_the_same_planar_motion():
    """TyreCar: both models start from the same (x, y, δ, V, ψ, ψ̇, β) and read it back, and a car
    speeding up at 1 m/s² on a straight feels about 1 m/s² forward in either (the IMU's reading)."""
    from collectors.plants.tyre_car import TyreCar

    start = np.array([[3.0, -2.0, 0.02, 15.0, 0.4, 0.1, 0.03], [0.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0]])
    for model in ("std", "mb"):
        car = TyreCar.of(model)
        x = car.from_planar(start)
        planar = car.planar(x)
        got = np.column_stack([planar[k] for k in ("x", "y", "v", "psi", "r", "beta")])
        assert x.shape == (2, car.width)
        assert_allclose(got, start[:, [0, 1, 3, 4, 5, 6]], atol=1e-12)
        straight = x[1:]
        for _ in range(4):
            straight = car.step(straight, np.array([[0.0, 1.0]]), 0.05)
        along, across = car.body_acceleration(straight, np.array([[0.0, 1.0]]))[0]
        assert along == pytest.approx(1.0, abs=0.1) and abs(across) < 0.05, (model, along, across)
    with pytest.raises(ValueError, match="std, mb"):
        TyreCar.of("bicycle")


def test_a_tyre_without_load_fails_its_own_car_and_not_the_batch():
    """The magic formula divides by a tyre's load (the library raises ZeroDivisionError there): the
    compiled step keeps numpy's float semantics, so an unloaded front axle makes its own car NaN and
    every other car of the batch steps as it does alone."""
    p, q = car_params(2), body_params(2)
    x = initial_state(np.array([[0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0]] * 2))
    x[1, 13], x[1, 16] = 0.0, 0.0  # the front axle's roll and heave at zero: its tyres carry nothing
    u = np.array([[0.1, 1.0], [0.1, 1.0]])
    both = step(x, u, p, q, 0.01)
    assert np.array_equal(both[0], step(x[:1], u[:1], p, q, 0.01)[0]) and np.isfinite(both[0]).all()
    assert not np.isfinite(both[1]).all()
