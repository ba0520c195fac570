"""CarRacing as an lfbl plant: the adapter against Box2D, the fast mode's physics, the E2 data and
the preprocessing net."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import polars as pl
import pytest
import torch
from numpy.testing import assert_allclose, assert_array_equal

from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing
from collectors.plants.carracing import GEOMETRY, StateCarRacing, car_state, steer_of_wheel_angle
from learners.preprocess import PedalNet, PreprocessConfig, fit_preprocess, training_samples
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.holds import hold_samples, with_hold_acceleration

pytestmark = pytest.mark.slow  # make test-fast skips this module


def test_geometry_matches_the_box2d_car():
    env = StateCarRacing()
    env.reset(seed=0)
    local = [env.car.hull.GetLocalPoint(w.position) for w in env.car.wheels]
    # The wheels hang on revolute joints, which give a little under load: within a millimetre.
    assert_allclose([p[1] for p in local], [GEOMETRY.front_axle] * 2 + [GEOMETRY.rear_axle] * 2, atol=1e-3)
    assert GEOMETRY.wheelbase == pytest.approx(3.24)
    assert env.car.hull.localCenter[1] == pytest.approx(GEOMETRY.centre_of_mass, abs=1e-4)
    assert GEOMETRY.l_r == pytest.approx(1.56, abs=0.01) and GEOMETRY.l_f == pytest.approx(1.68, abs=0.01)


@pytest.mark.parametrize("steer", [-0.3, -0.1, 0.2])
def test_the_steer_is_the_front_wheels_target_angle_in_radians(steer):
    # CarRacing steers the joint toward −steer rad (not −steer × 0.4): what steer_of_wheel_angle inverts.
    env = StateCarRacing()
    env.reset(seed=0)
    for _ in range(40):
        env.step(np.array([steer, 0.0, 0.0], dtype=np.float32))
    assert env.car.wheels[0].joint.angle == pytest.approx(-steer, abs=0.01)
    assert steer_of_wheel_angle(env.car.wheels[0].joint.angle) == pytest.approx(steer, abs=0.01)
    assert steer_of_wheel_angle(1.0) == -GEOMETRY.steer_max  # beyond the joint's limit: full lock


def test_adapter_state_matches_the_bodies_on_a_scripted_left_turn():
    env = StateCarRacing()
    env.reset(seed=0)
    for _ in range(30):
        env.step(np.array([0.0, 0.1, 0.0], dtype=np.float32))  # gently forward
    psi_before = car_state(env)[0][2]
    for _ in range(15):
        env.step(np.array([-1.0, 0.0, 0.0], dtype=np.float32))  # CarRacing: negative steer is left
    x, ydot, extra = car_state(env)
    hull = env.car.hull
    assert_allclose(x[:2], tuple(hull.worldCenter))
    assert_allclose(ydot, tuple(hull.linearVelocity))
    assert x[3] == pytest.approx(math.hypot(*hull.linearVelocity))
    assert math.cos(x[2] - (hull.angle + math.pi / 2)) == pytest.approx(1.0)
    # The nose points along Box2D's body +y axis: at low speed the velocity nearly follows it.
    forward = np.array(hull.GetWorldVector((0, 1)))
    assert_allclose(forward, [math.cos(x[2]), math.sin(x[2])], atol=1e-9)
    assert extra[0] > 0 and x[2] > psi_before  # turning left: positive yaw rate, growing heading
    assert extra[5] > 0.2  # front wheel angle ≈ +0.4 rad for steer −1
    assert 0 < x[4] < 0.3  # kinematic-like: the centre of mass slips to the inside (β > 0)


def test_fast_mode_physics_and_rewards_equal_the_default_env():
    default = gym.make("CarRacing-v3").unwrapped
    fast = StateCarRacing()
    default.reset(seed=42)
    fast.reset(seed=42)
    rng = np.random.default_rng(0)
    for _ in range(1000):
        action = rng.uniform([-1, 0, 0], [1, 1, 1]).astype(np.float32)
        _, r_default, t_default, _, _ = default.step(action)
        _, r_fast, t_fast, _, _ = fast.step(action)
        assert r_fast == r_default and t_fast == t_default
        for a, b in zip(car_state(default), car_state(fast), strict=True):
            assert_array_equal(a, b)
        if t_default:
            break
    assert default.tile_visited_count == fast.tile_visited_count


def test_pixels_stay_available():
    env = StateCarRacing(pixels=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (96, 96, 3)


def test_hold_acceleration_on_a_synthetic_log():
    dt, hold = 0.02, 4
    speeds = np.array([0.0, 1, 2, 3, 4, 4, 4, 4, 3.0])  # +1 per step, then flat (8 steps, final 3.0)
    steps = pl.DataFrame(
        {
            "episode": [0] * 8,
            "step": list(range(8)),
            "x.V": speeds[:8],
            "command.steer": [0.0] * 8,
            "command.gas": [0.2] * 4 + [0.0] * 4,
            "command.brake": [0.0] * 8,
            "extra.on_road": [1.0] * 8,
        }
    )
    episodes = pl.DataFrame({"episode": [0], "steps": [8], "final.x.V": [3.0]})
    holds = hold_samples(steps, episodes, hold, dt)
    assert holds["accel"].to_list() == pytest.approx([(4 - 0) / (hold * dt), (3 - 4) / (hold * dt)])
    assert holds["speed"].to_list() == [0.0, 4.0]
    column = with_hold_acceleration(steps, episodes, hold, dt)["hold_accel"].to_list()
    assert column == pytest.approx([50.0] * 4 + [-12.5] * 4)


@pytest.fixture(scope="module")
def e2_log(tmp_path_factory) -> Path:
    config = load_config(CarRacingCollectConfig, overrides=["episodes=6", "steps=500", "seed=1"])
    return Path(collect_carracing(config, tmp_path_factory.mktemp("cr") / "e2.mcap", progress=False)["path"])


def test_carracing_log_has_the_bicycle_columns_and_the_raw_command(e2_log):
    log = read_log(e2_log)
    assert log.steps.height == 3000 and log.tracks.height == 6
    assert log.steps.select(pl.col("x.V").is_null().sum()).item() == 0
    commands = log.steps.select("command.gas", "command.brake").to_numpy()
    assert ((commands[:, 0] == 0) | (commands[:, 1] == 0)).all()  # never both pressed
    first_hold = log.steps.filter((pl.col("episode") == 0) & (pl.col("step") < 10))["command.gas"]
    assert first_hold.n_unique() == 1  # held for hold_steps
    assert log.steps["extra.on_road"].mean() > 0.9  # pure pursuit keeps it on the road


def test_net_outputs_stay_in_range_and_never_press_both():
    net = PedalNet(16, torch.zeros(2), torch.ones(2))
    inputs = torch.cat([torch.randn(500, 2) * 100, torch.tensor([[1e6, -1e6], [-1e6, 1e6], [0.0, 0.0]])])
    out = net(inputs)
    assert ((out >= 0) & (out <= 1)).all()
    assert (out.prod(dim=1) == 0).all()


def test_a_tiny_net_beats_the_best_constant_predictor(tmp_path, e2_log):
    samples = training_samples(read_log(e2_log))
    assert samples.height > 150
    _, stats = fit_preprocess(samples, PreprocessConfig(hidden=32, epochs=60), tmp_path / "pre")
    assert stats["heldout_mse"] < 0.25 * stats["constant_mse"]
    assert (tmp_path / "pre" / "metrics.csv").is_file() and (tmp_path / "pre" / "model.pt2").is_file()
