"""Collect bicycle episodes under the linearizing controller and an exploratory policy into an MCAP log."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from tqdm import tqdm

from collectors.collection.policies import (
    PlanPolicy,
    RandomBallPolicy,
    RecedingPolicy,
    VirtualInputPolicy,
    xi_of_state,
)
from collectors.collection.rollout import Episodes, SimulatedPlant, episode_seeds, rollout
from collectors.control.controller import ControllerConfig, LinearizingController
from collectors.control.corrections import correction_path, learned_controller
from collectors.control.planner import Planner, PlannerConfig, TrackerConfig, Waypoint, tracker_gain
from collectors.plants.bicycle import BicycleParams, Bounds, InitialStateBox, InputLimits
from collectors.plants.registry import PLANTS
from lfbl_data.config import Domain, to_toml
from lfbl_data.encode import EpisodeBatch
from lfbl_data.files import write_text
from lfbl_data.run_info import RUN_RECORD, RunInfo
from lfbl_data.writer import LogWriter


@dataclass(frozen=True)
class ExplorationConfig:
    """How the exploratory policy excites the plant."""

    v_max: Annotated[float, Domain(ge=0, le=1e6)] = 1.0
    """radius of the disc the virtual input v is drawn from [m/s²]"""
    hold_steps: Annotated[int, Domain(ge=1, le=1_000_000)] = 1
    """steps each draw of v is held for"""
    input_noise: Annotated[tuple[float, ...], Domain(length=2, ge=0, le=1e6)] = (0.0, 0.0)
    """standard deviation of Gaussian noise on the applied (a, β̇), per channel"""
    speed_gain: Annotated[float, Domain(ge=0, le=100)] = 0.0
    """random policy: pull each episode's speed toward a target drawn from speed_range, with this
    gain [1/s] (0: off), so the log covers stops and slow starts; v gains gain · (target − V) along
    the direction of travel"""
    speed_range: Annotated[tuple[float, float], Domain(length=2, ordered=True, ge=0, le=1e3)] = (0.0, 3.0)
    """random policy: the range target speeds are drawn from [m/s]"""


@dataclass(frozen=True)
class TaskConfig:
    """The planning task the planner policies drive (the paper's E1 by default)."""

    start: Annotated[tuple[float, ...], Domain(length=5, ge=-1e6, le=1e6)] = (0.0, 0.0, 0.5 * np.pi, 1.0, 0.0)
    """initial state x = (p_x, p_y, ψ, V, β): the origin, heading +y at 1 m/s"""
    goal: Annotated[tuple[float, ...], Domain(length=2, ge=-1e6, le=1e6)] = (5.0, 5.0)
    """goal position (p_x, p_y) [m]"""
    goal_velocity: Annotated[tuple[float, ...], Domain(length=2, ge=-1e3, le=1e3)] = (0.0, 0.0)
    """velocity at the goal (ṗ_x, ṗ_y) [m/s]: at rest"""
    waypoints: tuple[tuple[float, ...], ...] = ()
    """(step, p_x, p_y) positions to pass, e.g. [[125, 4.0, 1.0]]"""
    replan_every: Annotated[int, Domain(ge=1)] = 25
    """receding policy: steps between re-plans from the measured state"""

    def __post_init__(self) -> None:
        if any(len(w) != 3 or not np.isfinite(w).all() or w[0] < 0 for w in self.waypoints):
            raise ValueError("each task waypoint is [step, p_x, p_y]: a step ≥ 0 and two finite numbers")
        steps = [int(w[0]) for w in self.waypoints]
        if repeated := sorted({s for s in steps if steps.count(s) > 1}):
            raise ValueError(
                f"task.waypoints: {steps.count(repeated[0])} waypoints are at step {repeated[0]}: the car is "
                "at one place at each step; give each waypoint its own step"
            )

    def check_waypoints(self, steps: int) -> None:
        """Refuse a waypoint outside an episode of ``steps`` steps (plans pass them at 1 … steps − 1)."""
        for step, _, _ in self.waypoints:
            if not 0 < step < steps:
                raise ValueError(
                    f"task.waypoints: step {step:g} is outside the episode's steps 1 … {steps - 1}: "
                    "give each waypoint a step inside it, or more steps"
                )

    def goal_xi(self) -> np.ndarray:
        return np.array([self.goal[0], self.goal_velocity[0], self.goal[1], self.goal_velocity[1]])

    def waypoint_list(self) -> tuple[Waypoint, ...]:
        return tuple(Waypoint(int(step), (px, py)) for step, px, py in self.waypoints)


PolicyName = Literal["random", "planner", "tracked", "receding", "receding-tracked"]


@dataclass(frozen=True)
class BicycleCollectConfig:
    """``lfbl-collect bicycle``: the plant, the controller's (wrong) model, and how to explore."""

    policy: PolicyName = "random"
    """random: v uniform on a disc; planner: the task's plan open loop (the paper's way); tracked:
    the plan through the CARE tracker; receding, receding-tracked: re-planned every
    task.replan_every steps from the measured state"""
    correction: str = ""
    """a correction.json from lfbl-learn to add to the controller (empty: the nominal controller)"""
    correction_coverage: bool = False
    """hold the correction to the states it was fitted on (the box its correction.json records as
    ``coverage``: beyond it the correction keeps its value at the data's edge); false: it
    extrapolates"""
    episodes: Annotated[int, Domain(ge=1, le=10_000_000)] = 20
    """number of episodes to record"""
    seed: Annotated[int, Domain(ge=0, le=2**32 - 1)] = 0
    """run seed; episode e's seed is derived from it and logged, so any episode can be replayed"""
    steps: Annotated[int, Domain(ge=1, le=1_000_000)] = 250
    """steps per episode (250 × 0.02 s = the paper's 5 s)"""
    dt: Annotated[float, Domain(ge=1e-4, le=1)] = 0.02
    """plant step [s]; the controller's input is held over it"""
    batch: Annotated[int, Domain(ge=1, le=65_536)] = 256
    """episodes simulated together (speed only: the log is the same for any batch)"""
    pose_every: Annotated[int, Domain(ge=1)] = 10
    """write a Foxglove pose every this many steps (10 at dt = 0.02 s is 5 Hz)"""
    plant: BicycleParams = BicycleParams(l_r=1.0)
    """the real car"""
    model: BicycleParams = BicycleParams(l_r=0.5)
    """what the nominal controller believes (E1: l_r = 0.5 against the plant's 1.0)"""
    controller: ControllerConfig = ControllerConfig()
    limits: InputLimits = InputLimits()
    initial: InitialStateBox = InitialStateBox()
    bounds: Bounds = Bounds()
    exploration: ExplorationConfig = ExplorationConfig()
    task: TaskConfig = TaskConfig()
    planner: PlannerConfig = PlannerConfig()
    tracker: TrackerConfig = TrackerConfig()

    def __post_init__(self) -> None:
        if self.policy != "random":
            self.task.check_waypoints(self.steps)
        if self.correction_coverage and not self.correction:
            raise ValueError(
                "correction_coverage holds a learned correction to its data: add --controller FILE, or "
                "leave correction_coverage out"
            )
        if ignored := self.ignored_settings():
            raise ValueError(
                f"policy {self.policy!r} does not use {', '.join(ignored)}, so the log would be the same "
                f"without them: drop them, or choose the policy that uses them ({USED_BY[ignored[0]]})"
            )
        self._check_starts_within_bounds()
        in_memory = min(self.batch, self.episodes) * self.steps
        if in_memory > MAX_STEPS_IN_MEMORY:
            raise ValueError(
                f"batch × steps = {in_memory:,} steps would be simulated at once (over "
                f"{MAX_STEPS_IN_MEMORY:,}, several GB): lower batch"
            )

    def _check_starts_within_bounds(self) -> None:
        """Refuse bounds that every episode's start already leaves (each would end at its first step)."""
        if self.policy == "random":
            low, high = self.initial.bounds()
            starts = {
                "position": (float(np.abs([*low[:2], *high[:2]]).max()), "initial.p_x or initial.p_y"),
                "speed": (float(max(abs(low[3]), abs(high[3]))), "initial.V"),
            }
        else:
            start = np.asarray(self.task.start, dtype=float)
            starts = {
                "position": (float(np.abs(start[:2]).max()), "task.start"),
                "speed": (abs(start[3]), "task.start"),
            }
        for name, (value, where) in starts.items():
            bound = getattr(self.bounds, name)
            if value > bound:
                raise ValueError(
                    f"bounds.{name} = {bound:g} is below the episodes' starts ({where} reaches {value:g}): "
                    f"every episode would end at its first step; raise bounds.{name} above {value:g}, or "
                    f"lower {where}"
                )

    def ignored_settings(self) -> list[str]:
        """The settings changed from their defaults that this config's policy never reads."""
        planned = self.policy != "random"
        sections = {
            "task": not planned,
            "planner": not planned,
            "tracker": not self.policy.endswith("tracked"),
            "initial": planned,  # a plan starts at task.start
        }
        ignored = [
            f"{name}.{key}"
            for name, unused in sections.items()
            if unused
            for key in _changed(getattr(self, name), getattr(BicycleCollectConfig, name))
        ]
        if planned:
            exploring = ("v_max", "hold_steps", "speed_gain", "speed_range")
            ignored += [
                f"exploration.{k}" for k in _changed(self.exploration, ExplorationConfig()) if k in exploring
            ]
        if (
            planned
            and not self.policy.startswith("receding")
            and self.task.replan_every != TaskConfig().replan_every
        ):
            ignored.append("task.replan_every")
        if planned and self.planner.reference_weight != PlannerConfig().reference_weight:
            ignored.append("planner.reference_weight")  # a bicycle task has a goal, not a line to follow
        return ignored


def _changed(section: object, default: object) -> list[str]:
    return [f.name for f in fields(section) if getattr(section, f.name) != getattr(default, f.name)]


USED_BY = {
    **{f"task.{f}": "planner, tracked, receding" for f in ("start", "goal", "goal_velocity", "waypoints")},
    "task.replan_every": "receding, receding-tracked",
    **{f"planner.{f.name}": "planner, tracked, receding" for f in fields(PlannerConfig)},
    "planner.reference_weight": "none here: CarRacing's stack plans near its racing line, set it there as "
    "stack.reference_weight",
    **{f"tracker.{f.name}": "tracked, receding-tracked" for f in fields(TrackerConfig)},
    **{f"initial.{f.name}": "random" for f in fields(InitialStateBox)},
    **{f"exploration.{f.name}": "random" for f in fields(ExplorationConfig)},
}
"""Which policies read each setting a policy may ignore (named in the refusal)."""


MAX_STEPS_IN_MEMORY = 20_000_000
"""Steps one batch holds in memory (about 170 bytes each)."""


def make_policy(config: BicycleCollectConfig) -> VirtualInputPolicy:
    """The virtual-input policy the config names; planner policies plan the task once, here."""
    if config.policy == "random":
        e = config.exploration
        return RandomBallPolicy(e.v_max, e.hold_steps, e.speed_gain, e.speed_range)
    planner = Planner(config.planner, config.dt, config.steps)
    gain = tracker_gain(config.tracker) if config.policy.endswith("tracked") else None
    task = config.task
    if config.policy.startswith("receding"):
        return RecedingPolicy(planner, task.goal_xi(), task.replan_every, task.waypoint_list(), gain)
    start = xi_of_state(np.asarray(task.start))
    plan = planner.plan(start, task.goal_xi(), task.waypoint_list())
    return PlanPolicy(plan.xi, plan.v, gain)


def run_info(config: BicycleCollectConfig, command: str, extra: dict[str, str] | None = None) -> RunInfo:
    """What a bicycle log is recorded with (its ``lfbl.run`` record)."""
    return RunInfo(
        plant_kind="bicycle",
        units=PLANTS["bicycle"].units,
        command=command,
        policy=config.policy,
        seed=config.seed,
        dt=config.dt,
        model=asdict(config.model),
        controller=asdict(config.controller),
        limits=asdict(config.limits),
        plant=asdict(config.plant),
        config=to_toml(config),
        correction=correction_path(config.correction).read_text() if config.correction else "",
        extra=extra or {},
    )


def rollout_batches(
    config: BicycleCollectConfig,
    controller: LinearizingController,
    first: int = 0,
    count: int | None = None,
    policy: VirtualInputPolicy | None = None,
) -> Iterator[EpisodeBatch]:
    """Episodes first … first+count−1 of the run (all by default), ``config.batch`` at a time, under
    ``controller`` and ``policy`` (default: the config's)."""
    policy = make_policy(config) if policy is None else policy
    count = config.episodes - first if count is None else count
    # Planned episodes start where the task does; random ones from the initial-state box.
    x0 = None if config.policy == "random" else np.tile(config.task.start, (count, 1))
    seeds = episode_seeds(config.seed, first, count)
    plant = SimulatedPlant(config.plant, config.dt, config.limits, config.bounds)
    for start in range(0, count, config.batch):
        episodes = Episodes(
            seeds[start : start + config.batch],
            config.steps,
            config.initial,
            config.exploration.input_noise,
            None if x0 is None else x0[start : start + config.batch],
        )
        yield rollout(plant, controller, policy, episodes)


def collect_bicycle(
    config: BicycleCollectConfig,
    out: Path,
    progress: bool = True,
    extra_metadata: dict[str, str] | None = None,
    first: int = 0,
    count: int | None = None,
    on_episode: Callable[[], object] | None = None,
    overwrite: bool = False,
) -> dict:
    """Record the run's episodes (or episodes first … first+count−1 of it, a fan-out's share) to
    ``out``; write the resolved config beside it. ``on_episode`` is called after each episode is
    written (a fan-out's progress); ``overwrite`` replaces an existing ``out``.

    Returns a short summary (episodes, steps, seconds, path). The controller and the policy (a plan
    may be infeasible) are built before any file is created; a failure while rolling out leaves
    ``out.part``: a complete MCAP file with every episode finished before it.
    """
    out = Path(out)
    controller = learned_controller(
        config.model,
        config.controller,
        config.correction or None,
        plant="bicycle",
        covered=config.correction_coverage,
    )
    policy = make_policy(config)
    count = config.episodes - first if count is None else count
    start = time.perf_counter()
    metadata = {RUN_RECORD: run_info(config, "lfbl-collect bicycle", extra_metadata).to_metadata()}
    writer = LogWriter(out, metadata, pose_every=config.pose_every, first_episode=first, overwrite=overwrite)
    bar = tqdm(total=count, unit="episode", disable=not progress, file=sys.stderr, mininterval=1.0)
    with writer as log, bar:  # the bar is closed before an error is reported
        for batch in rollout_batches(config, controller, first, count, policy):
            log.write(batch, on_episode=lambda: (bar.update(), on_episode and on_episode()))
    write_text(out.with_suffix(".config.toml"), to_toml(config))
    seconds = time.perf_counter() - start
    return {
        "path": str(out),
        "episodes": log.episodes_written,
        "steps": log.steps_written,
        "clipped_steps": log.clipped_steps,
        "seconds": seconds,
    }
