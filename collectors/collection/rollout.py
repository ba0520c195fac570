"""Batched rollouts of the bicycle plant under a linearizing controller and a virtual-input policy.

All episodes of a batch step together through the same vectorized RK4 step the gymnasium env uses,
so simulating costs far less than logging. Each episode draws its initial state, its policy's
randomness and its input noise from its own generator, seeded by its logged seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from collectors.collection.policies import VirtualInputPolicy
from collectors.control.controller import LinearizingController, clip_input
from collectors.plants.bicycle import BicycleParams, Bounds, InitialStateBox, InputLimits, outputs, rk4_step
from lfbl_data.encode import EpisodeBatch


@dataclass(frozen=True)
class SimulatedPlant:
    """The plant a rollout steps: its parameters, the step, the input limits and where episodes end."""

    params: BicycleParams
    dt: float
    limits: InputLimits = InputLimits()
    bounds: Bounds = Bounds()


@dataclass(frozen=True, eq=False)
class Episodes:
    """Which episodes a rollout runs, one per seed, and how they start and explore."""

    seeds: np.ndarray
    steps: int
    initial_states: InitialStateBox = field(default_factory=InitialStateBox)
    input_noise: tuple[float, float] = (0.0, 0.0)
    """standard deviation of the Gaussian noise added to each input channel before clipping"""
    x0: np.ndarray | None = None
    """initial states (n, 5); None: drawn from ``initial_states`` with each episode's generator"""


def episode_seeds(seed: int, first: int, count: int) -> np.ndarray:
    """Seeds of episodes first … first+count−1 of a run seeded ``seed`` (independent of batching)."""
    words = np.random.SeedSequence(seed).generate_state(first + count, dtype=np.uint32)
    return words[first:].astype(np.int64)


def _draws(
    seeds: np.ndarray,
    initial_states: InitialStateBox,
    policy: VirtualInputPolicy,
    steps: int,
    input_noise: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each episode's random draws from its own generator, in a fixed order (initial state, the
    policy's draws, input noise), so an episode does not depend on the batch it is simulated in:
    initial states (n, 5), policy draws (steps, n, the policy's width), input noise (steps, n, 2)."""
    rngs = [np.random.default_rng(int(s)) for s in seeds]
    starts = np.stack([initial_states.sample(rng) for rng in rngs])
    drawn = np.stack([policy.draw(rng, steps) for rng in rngs], axis=1)
    noise = np.stack([rng.normal(size=(steps, 2)) for rng in rngs], axis=1) * np.asarray(input_noise)
    return starts, drawn, noise


def _empty_record(n: int, steps: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Zeroed per-step arrays of a batch: the logged quantities, and the clipped and guard flags."""
    widths = {"x": 5, "u": 2, "u_cmd": 2, "v": 2, "y": 2, "ydot": 2}
    record = {name: np.zeros((n, steps, width)) for name, width in widths.items()}
    return record, np.zeros((n, steps), dtype=bool), np.zeros((n, steps), dtype=bool)


def rollout(
    plant: SimulatedPlant, controller: LinearizingController, policy: VirtualInputPolicy, episodes: Episodes
) -> EpisodeBatch:
    """Run one episode per seed, ``episodes.steps`` steps each unless the state leaves the plant's
    bounds, the controller's input clipped to the plant's limits."""
    seeds, steps, dt, limits, bounds = episodes.seeds, episodes.steps, plant.dt, plant.limits, plant.bounds
    n = len(seeds)
    x, drawn, noise = _draws(seeds, episodes.initial_states, policy, steps, episodes.input_noise)
    x = x if episodes.x0 is None else np.asarray(episodes.x0, dtype=float).copy()
    record, clipped, guard = _empty_record(n, steps)
    follows_plan = hasattr(policy, "reference")
    xi_ref = np.zeros((n, steps, 4)) if follows_plan else None
    v_ref = np.zeros((n, steps, 2)) if follows_plan else None
    length = np.full(n, steps)
    terminated = np.zeros(n, dtype=bool)
    active = np.ones(n, dtype=bool)
    beta_max = controller.config.beta_max
    for k in range(steps):
        v = policy(k, x, drawn[k])
        out = controller(x, v)
        u, clipped[:, k] = clip_input(out.u_cmd + noise[k], x, limits, beta_max, dt)
        y, ydot = outputs(x)
        for name, value in (("x", x), ("u", u), ("u_cmd", out.u_cmd), ("v", v), ("y", y), ("ydot", ydot)):
            record[name][:, k] = value
        guard[:, k] = out.speed_guard
        if follows_plan:
            xi_ref[:, k], v_ref[:, k] = policy.reference(k)
        x_next = rk4_step(x, u, plant.params, dt)
        ended = active & bounds.violated(x_next)
        terminated |= ended
        length[ended] = k + 1
        # An ended episode keeps its final state; its later (padding) steps are never logged.
        x = np.where(active[:, None], x_next, x)
        active &= ~ended
        if not active.any():
            break
    plan = (xi_ref, v_ref, np.broadcast_to(policy.goal, (n, 4)).copy()) if follows_plan else (None,) * 3
    return _batch(record, clipped, guard, length, terminated, seeds, x, dt, plan)


def _batch(record, clipped, guard, length, terminated, seeds, x, dt, plan) -> EpisodeBatch:
    """The rollout's arrays as a batch (``x``: the final states; ``plan``: ξ_ref, v_ref, goal or Nones)."""
    final_y, final_ydot = outputs(x)
    return EpisodeBatch(
        **record,
        clipped=clipped,
        speed_guard=guard,
        length=length,
        terminated=terminated,
        truncated=~terminated,
        seed=np.asarray(seeds),
        final_x=x,
        final_y=final_y,
        final_ydot=final_ydot,
        dt=dt,
        xi_ref=plan[0],
        v_ref=plan[1],
        goal=plan[2],
    )
