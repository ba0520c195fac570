"""The linearizing controller against closed forms, finite differences and the ZOH loss floor.

Zero-order-hold floor. With model = plant the law gives ÿ(0) = v exactly, but u is held over the step
while A(x(t)) and b(x(t)) move, so ÿ(t) = v + j·t + O(t²) with j the jerk d/dt[b(x) + A(x)u] at the
step's start. Integrating, ẏ misses by j·Δt²/2 and y by j·Δt³/6, so

    ℓ_k = ‖B̄ v_k − H_k‖² = (Δt⁴/4 + Δt⁶/36)·‖j_k‖² · (1 + O(Δt)).

With V̇ = k_a a − c_d V =: α and θ̇ = (V/l_r) sin β + k_b β̇ (u held, so α̇ = −c_d α):
j = (−c_d α − V θ̇²)·e(θ) + (2 α θ̇ + V θ̈)·e⊥(θ), θ̈ = (α sin β + V cos β · k_b β̇)/l_r.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from collectors.control.controller import (
    ControllerConfig,
    LinearizingController,
    decoupling_matrix,
    drift,
    nominal_terms,
)
from collectors.plants.bicycle import BicycleParams, dynamics, outputs
from lfbl_data import LogWriter, lfbl_loss, read_log
from lfbl_data.schema import columns
from tests.helpers import jerk, run_batch

DT = 0.02
PLANTS = {
    "paper": BicycleParams(l_r=1.0),
    "gains_and_drag": BicycleParams(l_r=0.8, accel_gain=0.7, slip_rate_gain=1.3, drag=0.2),
}


def random_states(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.uniform(-5, 5, n),
            rng.uniform(-5, 5, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0.3, 5.0, n),
            rng.uniform(-1.0, 1.0, n),
        ],
        axis=-1,
    )


@pytest.mark.parametrize("name", PLANTS)
def test_decoupling_and_drift_match_finite_differences(name):
    p = PLANTS[name]
    x = random_states(50)
    u = np.random.default_rng(1).normal(size=(50, 2))
    xdot = dynamics(x, u, p)
    h = 1e-6
    ydd = (outputs(x + h * xdot)[1] - outputs(x - h * xdot)[1]) / (2 * h)
    predicted = drift(x, p) + np.einsum("nij,nj->ni", decoupling_matrix(x, p), u)
    assert_allclose(predicted, ydd, rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("name", PLANTS)
def test_nominal_terms_invert_the_decoupling_matrix(name):
    p = PLANTS[name]
    x = random_states(50)
    offset, gain, guard = nominal_terms(x, p, speed_floor=0.1)
    assert not guard.any()
    a = decoupling_matrix(x, p)
    assert_allclose(gain, np.linalg.inv(a), rtol=1e-12, atol=1e-12)
    assert_allclose(offset, -np.einsum("nij,nj->ni", np.linalg.inv(a), drift(x, p)), atol=1e-12)


def test_closed_loop_gives_the_commanded_output_acceleration():
    p = PLANTS["gains_and_drag"]
    x = random_states(20)
    v = np.random.default_rng(2).normal(size=(20, 2))
    u = LinearizingController(p)(x, v).u_cmd
    ydd = drift(x, p) + np.einsum("nij,nj->ni", decoupling_matrix(x, p), u)
    assert_allclose(ydd, v, atol=1e-12)


@pytest.mark.parametrize("speed", [0.0, -0.0, 1e-12, -1e-9, 0.05, -0.5, -3.0])
def test_low_and_negative_speed_give_finite_bounded_inputs(speed):
    x = np.array([[0.0, 0.0, 0.3, speed, 0.2]])
    v = np.array([[1.0, -1.0]])
    out = LinearizingController(BicycleParams(l_r=0.5), ControllerConfig(speed_floor=0.1))(x, v)
    assert np.isfinite(out.u_cmd).all()
    assert np.abs(out.u_cmd).max() <= 1.0 / 0.1 * np.sqrt(2) + 10.0
    assert out.speed_guard[0] == (abs(speed) < 0.1)


def logged_loss(tmp_path, batch):
    path = tmp_path / "log.mcap"
    with LogWriter(path) as writer:
        writer.write(batch)
    log = read_log(path)
    return log, lfbl_loss(log.steps, log.episodes, DT)


def zoh_floor(log, p: BicycleParams) -> np.ndarray:
    x = log.steps.select(columns("x")).to_numpy()
    u = log.steps.select(columns("u")).to_numpy()
    return (DT**4 / 4 + DT**6 / 36) * np.sum(jerk(x, u, p) ** 2, axis=1)


@pytest.mark.parametrize("name", PLANTS)
def test_model_equal_plant_sits_on_the_zero_order_hold_floor(tmp_path, name):
    p = PLANTS[name]
    log, loss = logged_loss(tmp_path, run_batch(p, p))
    assert not log.steps["clipped"].any() and not log.steps["speed_guard"].any()
    ratio = loss / zoh_floor(log, p)
    # Leading-order bound, with the O(Δt) remainder: never above 1.25× it, and on it on average.
    assert ratio.max() < 1.25
    assert 0.9 < np.median(ratio) < 1.1


def test_nominal_controller_is_far_above_the_floor(tmp_path):
    plant, model = BicycleParams(l_r=1.0), BicycleParams(l_r=0.5)
    log, loss = logged_loss(tmp_path, run_batch(plant, model))
    assert np.median(loss / zoh_floor(log, plant)) > 20


def test_exact_l_r_correction_returns_the_loss_to_the_floor(tmp_path):
    plant, model = BicycleParams(l_r=1.0), BicycleParams(l_r=0.5)

    def exact(x):
        speed, beta = x[..., 3], x[..., 4]
        d_offset = np.stack(
            [np.zeros_like(speed), speed * np.sin(beta) * (1 / model.l_r - 1 / plant.l_r)], axis=-1
        )
        return d_offset, np.zeros((*x.shape[:-1], 2, 2))

    log, loss = logged_loss(tmp_path, run_batch(plant, model, correction=exact))
    assert (loss / zoh_floor(log, plant)).max() < 1.25


def test_a_weighted_correction_drives_the_blend_of_the_nominal_and_learned_laws(tmp_path):
    """correction_weight w: u = (1 − w)·u_nominal + w·u_learned, through either hook."""
    import json

    from collectors.control.corrections import (
        PolicyResidual,
        WeightedResidual,
        learned_controller,
        with_correction,
    )

    model, x = BicycleParams(l_r=0.5), random_states(64, seed=3)
    v = np.random.default_rng(4).normal(size=(64, 2))
    rng = np.random.default_rng(5)
    spec = {"kind": "structured-linear", "features": ["one", "V"], "offset": rng.normal(size=(2, 2)).tolist()}
    spec["gain"] = rng.normal(size=(2, 2, 2)).tolist()
    (tmp_path / "correction.json").write_text(json.dumps(spec))
    nominal = LinearizingController(model, ControllerConfig())(x, v).u_cmd

    def law(w):
        return learned_controller(model, ControllerConfig(), tmp_path, plant="bicycle", weight=w)(x, v).u_cmd

    learned = law(1.0)
    assert np.abs(learned - nominal).max() > 0.1  # the correction does change the law
    assert_allclose(law(0.0), nominal, atol=1e-12)
    assert_allclose(law(0.3), 0.7 * nominal + 0.3 * learned, rtol=1e-12, atol=1e-12)

    residual = PolicyResidual(("V", "sin_beta"), lambda phi: np.tanh(phi), np.array([2.0, 0.5]))
    full = with_correction(model, ControllerConfig(), residual)(x, v).u_cmd
    part = with_correction(model, ControllerConfig(), WeightedResidual(residual, 0.3))(x, v).u_cmd
    assert_allclose(part, 0.7 * nominal + 0.3 * full, rtol=1e-12, atol=1e-12)
