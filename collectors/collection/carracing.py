"""Collect CarRacing episodes into lfbl logs: the E2 random-hold protocol (the paper's §IV-C) and the
E3 stack.

``hold-random`` draws a pedal p uniform on [−brake_max, pedal_max] and holds it for ``hold_steps``
steps (gas = p for p > 0, brake = −p otherwise, so gas and brake are never pressed together). The
steer is the paper's 0 (``steer = "zero"``: straight ahead, soon off the road on most tracks), a
random held steer (``"random"``, up to ±steer_max) or, beyond the paper, ``"follow"``: a pure-pursuit
steer toward the centreline ``follow_lookahead`` tiles ahead, which keeps the car on the road so the
data measure the road's friction, not the grass's. u, u_cmd and v are logged as zeros (no linearizing
controller drives this policy).

``stack`` drives with :class:`collectors.racing.stack.CarRacingStack` (plan → track → linearize →
steer and pedal) and logs the model's state, u, u_cmd, v and the plan's references, with optional
held random offsets on v (``exploration``) and u (``input_noise``) for learning.

Each step also logs the raw command, wheel speeds, env reward and tiles on ``/lfbl/carracing``; each
episode logs its track on ``/lfbl/track``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from tqdm import tqdm

from collectors.collection.policies import sample_ball
from collectors.collection.rollout import episode_seeds
from collectors.control.corrections import correction_path, learned_controller
from collectors.plants.carracing import (
    CARRACING_MODEL,
    GEOMETRY,
    StateCarRacing,
    car_state,
    heading_error,
    lag_state,
    nearest_point,
    track_centerline,
    wrap,
)
from collectors.plants.registry import PLANTS
from collectors.racing.pedals import load_pedal_map
from collectors.racing.reference import TrackReference
from collectors.racing.stack import CarRacingStack, DriverStep
from collectors.racing.stack_config import StackConfig
from lfbl_data.config import Domain, to_toml
from lfbl_data.encode import EpisodeBatch
from lfbl_data.files import write_text
from lfbl_data.run_info import RUN_RECORD, RunInfo
from lfbl_data.writer import LogWriter


@dataclass(frozen=True)
class CarRacingCollectConfig:
    """``lfbl-collect carracing``: how CarRacing is driven and recorded."""

    policy: Literal["hold-random", "stack", "pursuit"] = "hold-random"
    """hold-random: a random command held for hold_steps steps (E2); stack: the full E3 stack
    (planner → tracker → linearizing controller → steering map and preprocessing net); pursuit: the
    baseline the stack must beat (pure pursuit of the centreline at a curvature speed profile)"""
    episodes: Annotated[int, Domain(ge=1, le=1_000_000)] = 70
    """number of episodes (one track each; 70 × 100 holds gives over 5,000 usable holds)"""
    track_seeds: Annotated[tuple[int, ...], Domain(ge=0, le=2**32 - 1)] = ()
    """drive exactly these tracks, one episode each (sets the number of episodes); empty: each
    episode's track seed is drawn from the run seed"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """run seed; episode e's seed, logged, picks its track and its commands"""
    steps: Annotated[int, Domain(ge=1, le=100_000)] = 1000
    """steps per episode at most (20 s, CarRacing-v3's own limit, which its score is taken over); an
    episode also ends when the lap is complete or the car leaves the playfield"""
    hold_steps: Annotated[int, Domain(ge=1, le=100_000)] = 10
    """steps each random command (hold-random) or random v offset (stack) is held for"""
    preprocess: str = ""
    """stack: the preprocessing net, model.pt2 or its folder from lfbl-learn preprocess"""
    correction: str = ""
    """stack: a learned correction (correction.json or its folder from lfbl-learn) added to the
    nominal controller"""
    correction_weight: Annotated[float, Domain(ge=0, le=1)] = 1.0
    """stack: the learned law's share w, u = (1 − w)·u_nominal + w·u_learned (w scales Δβ, Δα or Δu).
    A correction that cuts the one-step loss can still spin the car at full weight where it
    extrapolates: choose w on validation drives"""
    correction_coverage: bool = False
    """stack: hold the learned correction to the states it was fitted on (the box its correction.json
    records as ``coverage``: beyond it the correction keeps its value at the data's edge); false: it
    extrapolates"""
    exploration: Annotated[float, Domain(ge=0, le=1e4)] = 0.0
    """stack: radius of the random offset added to v, held for hold_steps steps [units/s²]"""
    input_noise: Annotated[tuple[float, float], Domain(length=2, ge=0, le=1e4)] = (0.0, 0.0)
    """stack: half-widths of the uniform random offset added to u = (a, β̇), held for hold_steps
    steps [units/s², rad/s]: what lets a learner see the plant answer other inputs than the law's"""
    pedal_holds: Annotated[float, Domain(ge=0, le=1)] = 0.0
    """stack: the share of holds whose gas and brake are a random held pedal, drawn as hold-random
    draws it (uniform on [−brake_max, pedal_max]), in place of the preprocessing net's; the stack
    still steers. Holds at the speeds and on the lines the stack drives, for fitting the pedal net
    there (``lfbl-learn preprocess``); the LFBL learners refuse such a log (its u is not what drove the
    car on those holds)"""
    stack: StackConfig = StackConfig()
    steer: Literal["zero", "random", "follow"] = "follow"
    """zero: straight (the paper); random: held random steer; follow: pure pursuit of the centreline"""
    steer_max: Annotated[float, Domain(ge=0, le=1)] = 0.5
    """random steer: |steer| drawn up to this"""
    follow_lookahead: Annotated[int, Domain(ge=1, le=1000)] = 6
    """follow: aim at the centreline point this many tiles ahead of the nearest"""
    follow_gain: Annotated[float, Domain(ge=0, le=1e3)] = 2.0
    """follow: steer = −gain × heading error [1/rad], clipped to ±1"""
    pedal_max: Annotated[float, Domain(gt=0, le=1)] = 0.3
    """the gas is drawn up to this (with brake_max: the pedal's range). Above about 0.3 the acceleration
    saturates at the tyres' friction limit (about ±52 units/s² at low speed), so draws over [0, 1]
    mostly measure saturation, where no inverse map exists"""
    brake_max: Annotated[float, Domain(gt=0, le=1)] = 0.3
    """the brake is drawn up to this (the pedal uniform on [−brake_max, pedal_max]); raising
    pedal_max above it makes the car speed up on average, so the data reach higher speeds"""
    pursuit_gain: Annotated[float, Domain(gt=0, le=100)] = 0.2
    """pursuit: pedal per unit/s of speed error (gas when slower than the profile, brake when faster)"""
    pursuit_lateral_accel: Annotated[float, Domain(gt=0, le=1e4)] = 160.0
    """pursuit: the speed profile's V²κ limit [units/s²] (the rest of the profile is stack.*'s);
    tuned on track seeds 1–5 with the three settings below"""
    pursuit_brake_max: Annotated[float, Domain(gt=0, le=1e4)] = 40.0
    """pursuit: the speed profile's largest slow-down [units/s²]"""
    pursuit_accel_max: Annotated[float, Domain(gt=0, le=1e4)] = 45.0
    """pursuit: the speed profile's largest speed-up [units/s²] (the stack's constant until its
    limits became functions of speed; the baseline keeps what it was tuned with)"""
    pursuit_top_speed: Annotated[float, Domain(gt=0, le=1e3)] = 120.0
    """pursuit: the speed profile's cap [units/s]"""
    pursuit_preview: Annotated[int, Domain(ge=0, le=100)] = 4
    """pursuit: the target speed is the profile's lowest over this many tiles ahead (brake early)"""
    pursuit_lookahead: Annotated[float, Domain(ge=0, le=10)] = 0.2
    """pursuit: the aim point is the first centreline point this many seconds of driving away [s]"""
    pursuit_lookahead_min: Annotated[float, Domain(gt=0, le=100)] = 4.0
    """pursuit: ... and at least this far [units]"""
    pursuit_steer_gain: Annotated[float, Domain(gt=0, le=100)] = 2.5
    """pursuit: the steer is this times the geometric wheel angle (1 is geometric pure pursuit; 2.5 is
    what the baseline was tuned with, when the project mistook the steer for a fraction of the
    0.4 rad lock, and it drives better than 1 on the tuning tracks:
    docs/experiments/racing-at-the-limit.md)"""
    pixels: bool = False
    """render the 96×96 pixel observation every step (slow; physics is the same either way)"""
    pose_every: Annotated[int, Domain(ge=1)] = 10
    """write a Foxglove pose every this many steps"""

    def __post_init__(self) -> None:
        if self.track_seeds:
            default = next(f.default for f in dataclasses.fields(self) if f.name == "episodes")
            if self.episodes not in (default, len(self.track_seeds)):
                raise ValueError(
                    f"--episodes {self.episodes} with --track-seeds naming {len(self.track_seeds)} tracks: "
                    f"one episode is driven per track seed; give --episodes {len(self.track_seeds)} or leave "
                    "it out"
                )
            object.__setattr__(self, "episodes", len(self.track_seeds))
        if self.correction and self.policy != "stack":
            raise ValueError(
                f"--controller corrects the stack's linearizing law; the {self.policy} policy has none: "
                "add --policy stack (or leave --controller out)"
            )
        if self.pedal_holds > 0 and self.policy != "stack":
            raise ValueError(
                f"pedal_holds replaces some of the stack's pedals; the {self.policy} policy has none (its "
                "holds are all random already): add --policy stack, or leave pedal_holds out"
            )
        if self.correction_coverage and not self.correction:
            raise ValueError(
                "correction_coverage holds a learned correction to its data: add --controller DIR (a "
                "correction from lfbl-learn), or leave correction_coverage out"
            )
        if self.correction_weight != 1.0 and not self.correction:
            raise ValueError(
                "correction_weight weighs a learned correction against the nominal law: add --controller "
                "DIR (a correction from lfbl-learn), or leave correction_weight out"
            )
        if ignored := self.ignored_settings():
            steered = {"steer_max", "follow_lookahead", "follow_gain"} & set(ignored)
            where = f" with steer = {self.steer!r}" if steered and self.policy == "hold-random" else ""
            reader = READ_BY.get(ignored[0], "--policy pursuit")
            raise ValueError(
                f"the {self.policy} policy{where} does not read {', '.join(ignored)}, so the log would be "
                f"the same without them: drop them, or choose the policy that reads them ({reader})"
            )
        if self.policy == "stack" and not self.preprocess:
            raise ValueError(
                "the stack needs the preprocessing net: --preprocess PATH (model.pt2 from lfbl-learn "
                "preprocess)"
            )

    def ignored_settings(self) -> list[str]:
        """The settings changed from their defaults that this config's policy never reads."""
        holds = self.policy == "hold-random" or (self.policy == "stack" and self.pedal_holds > 0)
        stack, steer = self.policy == "stack", self.steer if self.policy == "hold-random" else None
        read = {
            **dict.fromkeys(("preprocess", "exploration", "input_noise"), stack),
            "steer": steer is not None,
            "steer_max": steer == "random",
            **dict.fromkeys(("follow_lookahead", "follow_gain"), steer == "follow"),
            **dict.fromkeys(("hold_steps", "pedal_max", "brake_max"), holds),
            "stack": self.policy in ("stack", "pursuit"),
            **{f.name: self.policy == "pursuit" for f in dataclasses.fields(self) if "pursuit_" in f.name},
        }
        defaults = {
            f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()
            for f in dataclasses.fields(self)
        }
        return [name for name, used in read.items() if not used and getattr(self, name) != defaults[name]]


READ_BY = {
    **dict.fromkeys(("preprocess", "exploration", "input_noise"), "--policy stack"),
    "steer": "--policy hold-random",
    "steer_max": "--policy hold-random with steer = 'random'",
    **dict.fromkeys(("follow_lookahead", "follow_gain"), "--policy hold-random with steer = 'follow'"),
    **dict.fromkeys(
        ("hold_steps", "pedal_max", "brake_max"), "--policy hold-random, or stack with pedal_holds"
    ),
    "stack": "--policy stack or pursuit",
}
"""Which policy reads each setting only some policies read (the pursuit_* settings: pursuit)."""


def hold_commands(rng: np.random.Generator, steps: int, config: CarRacingCollectConfig) -> np.ndarray:
    """(steps, 3) commands (steer, gas, brake): one random draw per hold, repeated over it."""
    holds = -(-steps // config.hold_steps)
    pedal = rng.uniform(-config.brake_max, config.pedal_max, holds)
    steer = (
        rng.uniform(-config.steer_max, config.steer_max, holds) if config.steer_max > 0 else np.zeros(holds)
    )
    commands = np.stack([steer, np.maximum(pedal, 0.0), np.maximum(-pedal, 0.0)], axis=1)
    return np.repeat(commands, config.hold_steps, axis=0)[:steps]


def follow_steer(centerline: np.ndarray, x: np.ndarray, lookahead: int, gain: float) -> float:
    """Pure pursuit: steer toward the centreline point ``lookahead`` tiles past the nearest one."""
    error = heading_error(centerline, x, lookahead)
    return float(np.clip(-gain * error, -1.0, 1.0))  # CarRacing: a negative steer turns left


class HoldRandomDriver:
    """E2's policy: held random pedals (and the configured steer)."""

    planned = False
    """whether the driver follows a plan (and logs its references)"""

    def __init__(self, config: CarRacingCollectConfig) -> None:
        self.config = config

    def reset(self, seed: int, centerline: np.ndarray) -> None:
        self.commands = hold_commands(np.random.default_rng(seed), self.config.steps, self.config)
        self.centerline = centerline

    def __call__(self, k: int, x: np.ndarray, ydot: np.ndarray, lag: np.ndarray) -> DriverStep:
        command = self.commands[k].copy()
        if self.config.steer == "follow":
            c = self.config
            command[0] = follow_steer(self.centerline, x, c.follow_lookahead, c.follow_gain)
        return DriverStep(command, x)

    def final_state(self, x: np.ndarray, ydot: np.ndarray) -> np.ndarray:
        return x


class StackDriver:
    """E3's policy: the full stack, with held random offsets on v and u for exploration."""

    planned = True

    def __init__(self, config: CarRacingCollectConfig) -> None:
        controller = learned_controller(
            CARRACING_MODEL,
            config.stack.controller,
            config.correction or None,
            plant="carracing",
            lag_state=True,
            weight=config.correction_weight,
            covered=config.correction_coverage,
        )
        self.stack = CarRacingStack(config.stack, load_pedal_map(config.preprocess), controller)
        self.config = config

    def reset(self, seed: int, centerline: np.ndarray) -> None:
        self.stack.reset(centerline)
        c = self.config
        holds = -(-c.steps // c.hold_steps)
        rng = np.random.default_rng(seed)
        self.v_noise = np.repeat(sample_ball(rng, holds, c.exploration), c.hold_steps, axis=0)
        u_noise = rng.uniform(-1.0, 1.0, (holds, 2)) * np.asarray(c.input_noise)
        self.u_noise = np.repeat(u_noise, c.hold_steps, axis=0)
        held = np.full(holds, np.nan)  # NaN: the net's pedal
        if c.pedal_holds > 0:  # drawn after the noises, so a drive without pedal holds is unchanged
            pedal = rng.uniform(-c.brake_max, c.pedal_max, holds)
            held = np.where(rng.random(holds) < c.pedal_holds, pedal, np.nan)
        self.pedal = np.repeat(held, c.hold_steps)

    def __call__(self, k: int, x: np.ndarray, ydot: np.ndarray, lag: np.ndarray) -> DriverStep:
        c = self.config
        v_noise = self.v_noise[k] if c.exploration > 0 else None
        step = self.stack(x, ydot, v_noise, self.u_noise[k] if any(c.input_noise) else None, lag)
        if not (np.isnan(self.pedal[k]) or step.recovering):
            step.command[1:] = (max(self.pedal[k], 0.0), max(-self.pedal[k], 0.0))
        return step

    def final_state(self, x: np.ndarray, ydot: np.ndarray) -> np.ndarray:
        """The stack logs its model's state (measured direction of travel, commanded slip)."""
        return self.stack.model_state(x, ydot)


class PursuitDriver:
    """The baseline the stack has to beat: pure pursuit of the centreline (:func:`follow_steer`) at a
    curvature speed profile (``pursuit_*``, and the stack's ``curvature_window``), constant limits,
    its speed held by a proportional pedal. No model, no linearization, no plan."""

    planned = False

    def __init__(self, config: CarRacingCollectConfig) -> None:
        self.config = config

    def reset(self, seed: int, centerline: np.ndarray) -> None:
        self.centerline = centerline
        profile = dataclasses.replace(
            self.config.stack,
            lateral_limit=((0.0, self.config.pursuit_lateral_accel),),
            accel_limit=((0.0, self.config.pursuit_accel_max),),
            brake_limit=((0.0, self.config.pursuit_brake_max),),
            top_speed=self.config.pursuit_top_speed,
            line="centre",
        )
        self.speed = TrackReference(centerline, profile).speed

    def __call__(self, k: int, x: np.ndarray, ydot: np.ndarray, lag: np.ndarray) -> DriverStep:
        c = self.config
        nearest = nearest_point(self.centerline, x[:2])
        ahead = (nearest + np.arange(c.pursuit_preview + 1)) % len(self.speed)
        error = float(self.speed[ahead].min()) - float(x[3])
        pedal = float(np.clip(c.pursuit_gain * error, -1.0, 1.0))
        return DriverStep(np.array([self._steer(x, nearest), max(pedal, 0.0), max(-pedal, 0.0)]), x)

    def _steer(self, x: np.ndarray, nearest: int) -> float:
        """Geometric pure pursuit: the front wheel angle δ = atan(2 L sin α / d) that puts the car on
        the circle through the aim point at distance d (α its bearing from the nose, L the wheelbase)."""
        c = self.config
        reach = max(c.pursuit_lookahead_min, c.pursuit_lookahead * float(x[3]))
        ring = self.centerline[(nearest + np.arange(len(self.centerline))) % len(self.centerline)]
        far = np.flatnonzero(np.linalg.norm(ring - x[:2], axis=1) >= reach)
        target = ring[far[0]] if far.size else ring[-1]
        offset = target - x[:2]
        alpha = wrap(math.atan2(offset[1], offset[0]) - float(x[2]))
        delta = math.atan2(2.0 * GEOMETRY.wheelbase * math.sin(alpha), float(np.linalg.norm(offset)))
        return float(np.clip(-c.pursuit_steer_gain * delta, -1.0, 1.0))  # a negative steer turns left

    def final_state(self, x: np.ndarray, ydot: np.ndarray) -> np.ndarray:
        return x


Driver = HoldRandomDriver | StackDriver | PursuitDriver
DRIVERS = {"hold-random": HoldRandomDriver, "stack": StackDriver, "pursuit": PursuitDriver}


def _empty_record(steps: int) -> dict[str, np.ndarray]:
    """One episode's arrays, filled step by step (the plan's references NaN where there is none)."""
    return {
        "x": np.zeros((steps, 5)),
        "ydot": np.zeros((steps, 2)),
        "extra": np.zeros((steps, 7)),
        "command": np.zeros((steps, 3)),
        "u": np.zeros((steps, 2)),
        "u_cmd": np.zeros((steps, 2)),
        "v": np.zeros((steps, 2)),
        "xi_ref": np.full((steps, 4), np.nan),
        "v_ref": np.full((steps, 2), np.nan),
        "clipped": np.zeros(steps, dtype=bool),
        "speed_guard": np.zeros(steps, dtype=bool),
        "reward": np.zeros(steps),
        "tiles": np.zeros(steps, dtype=np.int64),
        "recovering": np.zeros(steps, dtype=bool),
    }


def run_episode(env: StateCarRacing, seed: int, driver: Driver, steps: int) -> EpisodeBatch:
    """Drive one episode of at most ``steps`` steps; the batch holds this one episode. Without a
    linearizing controller (hold-random) u, u_cmd and v are logged as zeros."""
    env.reset(seed=seed)
    centerline = track_centerline(env)
    driver.reset(seed, centerline)
    record = _empty_record(steps)
    terminated = False
    length = steps
    for k in range(steps):
        car, record["ydot"][k], record["extra"][k] = car_state(env)
        lag = lag_state(record["command"][k - 1] if k else np.zeros(3), record["extra"][k])
        out = driver(k, car, record["ydot"][k], lag)
        record["x"][k] = out.state
        for name, value in out.logged().items():
            record[name][k] = value
        _, record["reward"][k], terminated, _, _ = env.step(out.command.astype(np.float32))
        record["tiles"][k] = env.tile_visited_count
        if terminated:
            length = k + 1
            break
    final_x, final_ydot, _ = car_state(env)
    final_x = driver.final_state(final_x, final_ydot)
    planned = driver.planned
    return EpisodeBatch(
        x=record["x"][None],
        u=record["u"][None],
        u_cmd=record["u_cmd"][None],
        v=record["v"][None],
        y=record["x"][None, :, :2].copy(),
        ydot=record["ydot"][None],
        clipped=record["clipped"][None],
        speed_guard=record["speed_guard"][None],
        length=np.array([length]),
        terminated=np.array([terminated]),
        truncated=np.array([not terminated]),
        seed=np.array([seed]),
        final_x=final_x[None],
        final_y=final_x[None, :2].copy(),
        final_ydot=final_ydot[None],
        dt=GEOMETRY.dt,
        xi_ref=record["xi_ref"][None] if planned else None,
        v_ref=record["v_ref"][None] if planned else None,
        goal=record["xi_ref"][None, length - 1] if planned else None,
        carracing={
            "command": record["command"][None],
            "extra": record["extra"][None],
            "reward": record["reward"][None],
            "tiles": record["tiles"][None],
            "recovering": record["recovering"][None],
        },
        tracks=[(centerline, GEOMETRY.track_half_width)],
    )


def episode_track_seeds(config: CarRacingCollectConfig, first: int, count: int) -> np.ndarray:
    """The track seed of each episode: ``track_seeds`` when given, else drawn from the run seed."""
    if config.track_seeds:
        return np.asarray(config.track_seeds[first : first + count], dtype=np.int64)
    return episode_seeds(config.seed, first, count)


def collect_carracing(
    config: CarRacingCollectConfig,
    out: Path,
    progress: bool = True,
    first: int = 0,
    count: int | None = None,
    on_episode: Callable[[], object] | None = None,
    overwrite: bool = False,
) -> dict:
    """Record the run's CarRacing episodes (or episodes first … first+count−1, a fan-out's share) to
    ``out``; write the resolved config beside it. ``on_episode`` is called after each episode;
    ``overwrite`` replaces an existing ``out``. The driver (its files) is loaded before any file is
    created."""
    out = Path(out)
    driver = DRIVERS[config.policy](config)
    env = StateCarRacing(pixels=config.pixels)
    seeds = episode_track_seeds(config, first, config.episodes - first if count is None else count)
    info = RunInfo(
        plant_kind="carracing",
        units=PLANTS["carracing"].units,
        command="lfbl-collect carracing",
        policy=config.policy,
        seed=config.seed,
        dt=GEOMETRY.dt,
        model=asdict(CARRACING_MODEL),
        controller=asdict(config.stack.controller),
        limits=asdict(config.stack.limits),
        config=to_toml(config),
        correction=correction_path(config.correction).read_text() if config.correction else "",
        extra={
            "hold_steps": str(config.hold_steps),
            "geometry": json.dumps({**asdict(GEOMETRY), "wheelbase": GEOMETRY.wheelbase}),
        },
    )
    metadata = {RUN_RECORD: info.to_metadata()}
    began = time.perf_counter()
    writer = LogWriter(out, metadata, pose_every=config.pose_every, first_episode=first, overwrite=overwrite)
    bar = tqdm(total=len(seeds), unit="episode", disable=not progress, file=sys.stderr, mininterval=1.0)
    with writer as log, bar:  # the bar is closed before an error is reported
        for seed in seeds:
            episode = run_episode(env, int(seed), driver, config.steps)
            log.write(episode, on_episode=lambda: (bar.update(), on_episode and on_episode()))
    env.close()
    write_text(out.with_suffix(".config.toml"), to_toml(config))
    return {
        "path": str(out),
        "episodes": log.episodes_written,
        "steps": log.steps_written,
        "clipped_steps": log.clipped_steps,
        "seconds": time.perf_counter() - began,
    }
