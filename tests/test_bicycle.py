from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env
from numpy.testing import assert_allclose, assert_array_equal

from collectors.control.controller import LinearizingController, clip_input
from collectors.plants.bicycle import (
    ENV_ID,
    BicycleEnv,
    BicycleParams,
    InitialStateBox,
    InputLimits,
    register,
    steering_angle,
)
from tests.helpers import WIDE, run_batch


def test_env_passes_check_env_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(BicycleEnv(), skip_render_check=True)


def test_registered_id_makes_the_env():
    register()
    env = gym.make(ENV_ID, params=BicycleParams(l_r=0.7))
    assert env.unwrapped.params.l_r == 0.7


def test_seeded_reset_is_reproducible():
    a, _ = BicycleEnv().reset(seed=3)
    b, _ = BicycleEnv().reset(seed=3)
    c, _ = BicycleEnv().reset(seed=4)
    assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_batched_rollout_equals_stepping_the_env():
    plant, model = BicycleParams(l_r=1.0), BicycleParams(l_r=0.5)
    batch = run_batch(plant, model, n=3, steps=50)
    for e in range(3):
        env = BicycleEnv(params=plant, limits=WIDE, initial_states=InitialStateBox(V=(1.0, 3.0)))
        x, _ = env.reset(seed=int(batch.seed[e]))
        assert_array_equal(x, batch.x[e, 0])
        for k in range(50):
            x, *_ = env.step(batch.u[e, k] / np.array([WIDE.accel, WIDE.slip_rate]))
            expected = batch.x[e, k + 1] if k + 1 < 50 else batch.final_x[e]
            assert_allclose(x, expected, rtol=0, atol=1e-12)


def test_episode_depends_on_its_seed_only():
    plant, model = BicycleParams(l_r=1.0), BicycleParams(l_r=0.5)
    whole = run_batch(plant, model, n=6, steps=20)
    part = run_batch(plant, model, n=2, steps=20)
    assert_array_equal(whole.x[:2], part.x)


def test_steering_angle_of_the_symmetric_bicycle():
    p = BicycleParams(l_r=1.0, l_f=1.0)
    assert_allclose(steering_angle(np.array(0.3), p), np.arctan(2 * np.tan(0.3)))


def test_clip_keeps_beta_inside_its_limit_and_flags_it():
    x = np.array([[0.0, 0.0, 0.0, 1.0, 0.95]])
    u, clipped = clip_input(np.array([[0.0, 10.0]]), x, InputLimits(), beta_max=1.0, dt=0.02)
    assert clipped[0]
    assert 0.95 + 0.02 * u[0, 1] <= 1.0 + 1e-12


def test_controller_works_on_a_single_state():
    u = LinearizingController(BicycleParams())(np.array([0, 0, 0, 1.0, 0.1]), np.array([0.5, 0.5])).u_cmd
    assert u.shape == (2,)


def test_the_speed_pull_drives_the_speed_to_its_target_geometrically():
    # model = plant, so the linearized car answers v exactly; v is held over each step, so
    # V_k+1 = V_k + Δt·gain·(s* − V_k): V_k = s* + (V0 − s*)(1 − gain·Δt)^k
    from collectors.collection.bicycle import BicycleCollectConfig, rollout_batches
    from lfbl_data.config import load_config

    overrides = [
        "episodes=3",
        "steps=100",
        "plant.l_r=0.5",
        "exploration.v_max=0",
        "exploration.speed_gain=1.5",
        "exploration.speed_range=[2.0,2.0]",
        "initial.V=[1.0,1.0]",
        "initial.beta=[0.0,0.0]",
    ]
    config = load_config(BicycleCollectConfig, overrides=overrides)
    controller = LinearizingController(config.model, config.controller)
    (batch,) = rollout_batches(config, controller)
    expected = 2.0 - (1.0 - 1.5 * config.dt) ** np.arange(100)
    assert_allclose(batch.x[:, :, 3], np.broadcast_to(expected, (3, 100)), rtol=1e-6)


def test_the_speed_pull_off_leaves_the_random_draws_unchanged():
    from collectors.collection.policies import RandomBallPolicy

    plain, pulled_off = RandomBallPolicy(1.0, 2), RandomBallPolicy(1.0, 2, speed_gain=0.0, speed_range=(1, 2))
    a, b = plain.draw(np.random.default_rng(3), 9), pulled_off.draw(np.random.default_rng(3), 9)
    assert_array_equal(a, b)
    assert a.shape == (9, 2)
