"""Collect CarRacing episodes into lfbl logs: the E2 random-hold protocol (the paper's §IV-C).

``hold-random`` draws a pedal and holds it for ``hold_steps`` steps: p uniform on [−1, 1] (gas = p
for p > 0, brake = −p otherwise, so gas and brake are never pressed together). The steer is the
paper's 0 (``steer = "zero"``: straight ahead, soon off the road on most tracks), a random held steer
(``"random"``, up to ±steer_max) or, beyond the paper, ``"follow"``: a pure-pursuit steer toward the
centreline ``follow_lookahead`` tiles ahead, which keeps the car on the road so the data measure the
road's friction, not the grass's. Each step logs
the bicycle-equivalent state on ``/lfbl/step`` (u, u_cmd and v are zero: no linearizing controller
drives this policy) and the raw command, wheel speeds, env reward and tiles on ``/lfbl/carracing``;
each episode logs its track on ``/lfbl/track``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from collectors.carracing import GEOMETRY, StateCarRacing, car_state, track_centerline, wrap
from collectors.rollout import episode_seeds
from lfbl_data.config import to_toml
from lfbl_data.writer import EpisodeBatch, LogWriter


@dataclass(frozen=True)
class CarRacingCollectConfig:
    """``lfbl-collect carracing``: how CarRacing is driven and recorded."""

    policy: Literal["hold-random"] = "hold-random"
    """hold-random: a random command held for hold_steps steps (E2)"""
    episodes: int = 70
    """number of episodes (one track each; 70 × 100 holds gives over 5,000 usable holds)"""
    seed: int = 0
    """run seed; episode e's seed, logged, picks its track and its commands"""
    steps: int = 1000
    """steps per episode at most (20 s); an episode also ends when the car leaves the playfield"""
    hold_steps: int = 10
    """steps each random command is held for"""
    steer: Literal["zero", "random", "follow"] = "follow"
    """zero: straight (the paper); random: held random steer; follow: pure pursuit of the centreline"""
    steer_max: float = 0.5
    """random steer: |steer| drawn up to this"""
    follow_lookahead: int = 6
    """follow: aim at the centreline point this many tiles ahead of the nearest"""
    follow_gain: float = 2.0
    """follow: steer = −gain × heading error [1/rad], clipped to ±1"""
    pedal_max: float = 0.3
    """|pedal| drawn up to this: gas and brake up to pedal_max. Above about 0.3 the acceleration
    saturates at the tyres' friction limit (about ±52 units/s² at low speed), so draws over [0, 1]
    mostly measure saturation, where no inverse map exists"""
    pixels: bool = False
    """render the 96×96 pixel observation every step (slow; physics is the same either way)"""
    pose_every: int = 10
    """write a Foxglove pose every this many steps"""

    def __post_init__(self) -> None:
        if (
            self.hold_steps < 1
            or self.steps < 1
            or not 0 <= self.steer_max <= 1
            or not 0 < self.pedal_max <= 1
        ):
            raise ValueError("need hold_steps, steps >= 1, steer_max in [0, 1] and pedal_max in (0, 1]")


def hold_commands(rng: np.random.Generator, steps: int, config: CarRacingCollectConfig) -> np.ndarray:
    """(steps, 3) commands (steer, gas, brake): one random draw per hold, repeated over it."""
    holds = -(-steps // config.hold_steps)
    pedal = rng.uniform(-config.pedal_max, config.pedal_max, holds)
    steer = (
        rng.uniform(-config.steer_max, config.steer_max, holds) if config.steer_max > 0 else np.zeros(holds)
    )
    commands = np.stack([steer, np.maximum(pedal, 0.0), np.maximum(-pedal, 0.0)], axis=1)
    return np.repeat(commands, config.hold_steps, axis=0)[:steps]


def follow_steer(centerline: np.ndarray, x: np.ndarray, lookahead: int, gain: float) -> float:
    """Pure pursuit: steer toward the centreline point ``lookahead`` tiles past the nearest one."""
    nearest = int(np.argmin(np.sum((centerline - x[:2]) ** 2, axis=1)))
    target = centerline[(nearest + lookahead) % len(centerline)]
    error = wrap(np.arctan2(target[1] - x[1], target[0] - x[0]) - x[2])
    return float(np.clip(-gain * error, -1.0, 1.0))  # CarRacing: a negative steer turns left


def run_episode(
    env: StateCarRacing, seed: int, commands: np.ndarray, config: CarRacingCollectConfig
) -> EpisodeBatch:
    """Drive one episode with the given commands (the steer replaced by pure pursuit when
    ``config.steer == "follow"``); the batch holds this one episode."""
    env.reset(seed=seed)
    steps = len(commands)
    x = np.zeros((steps, 5))
    ydot = np.zeros((steps, 2))
    extra = np.zeros((steps, 7))
    reward = np.zeros(steps)
    tiles = np.zeros(steps, dtype=np.int64)
    terminated = False
    length = steps
    commands = commands.copy()
    centerline = track_centerline(env)
    for k in range(steps):
        x[k], ydot[k], extra[k] = car_state(env)
        if config.steer == "follow":
            commands[k, 0] = follow_steer(centerline, x[k], config.follow_lookahead, config.follow_gain)
        _, reward[k], terminated, _, _ = env.step(commands[k].astype(np.float32))
        tiles[k] = env.tile_visited_count
        if terminated:
            length = k + 1
            break
    final_x, final_ydot, _ = car_state(env)
    zeros = np.zeros((1, steps, 2))
    return EpisodeBatch(
        x=x[None],
        u=zeros,
        u_cmd=zeros,
        v=zeros,
        y=x[None, :, :2].copy(),
        ydot=ydot[None],
        clipped=np.zeros((1, steps), dtype=bool),
        speed_guard=np.zeros((1, steps), dtype=bool),
        length=np.array([length]),
        terminated=np.array([terminated]),
        truncated=np.array([not terminated]),
        seed=np.array([seed]),
        final_x=final_x[None],
        final_y=final_x[None, :2].copy(),
        final_ydot=final_ydot[None],
        dt=GEOMETRY.dt,
        carracing={
            "command": commands[None],
            "extra": extra[None],
            "reward": reward[None],
            "tiles": tiles[None],
        },
        tracks=[(centerline, GEOMETRY.track_half_width)],
    )


def collect_carracing(config: CarRacingCollectConfig, out: Path, progress: bool = True) -> dict:
    """Record ``config.episodes`` CarRacing episodes to ``out``; write the resolved config beside it."""
    out = Path(out)
    env = StateCarRacing(pixels=config.pixels)
    seeds = episode_seeds(config.seed, 0, config.episodes)
    metadata = {
        "lfbl.run": {
            "command": "lfbl-collect carracing",
            "plant_kind": "carracing",
            "policy": config.policy,
            "seed": str(config.seed),
            "dt": repr(GEOMETRY.dt),
            "hold_steps": str(config.hold_steps),
            "config": to_toml(config),
            "geometry": json.dumps({**asdict(GEOMETRY), "wheelbase": GEOMETRY.wheelbase}),
        }
    }
    began = time.perf_counter()
    bar = tqdm(total=config.episodes, unit="episode", disable=not progress, file=sys.stderr, mininterval=1.0)
    with LogWriter(out, metadata, pose_every=config.pose_every) as log:
        for seed in seeds:
            commands = hold_commands(np.random.default_rng(int(seed)), config.steps, config)
            log.write(run_episode(env, int(seed), commands, config), on_episode=bar.update)
    bar.close()
    env.close()
    out.with_suffix(".config.toml").write_text(to_toml(config))
    return {
        "path": str(out),
        "episodes": log.episodes_written,
        "steps": log.steps_written,
        "seconds": time.perf_counter() - began,
    }
