"""Transitions as numpy arrays, sampled in one vectorized draw.

d3rlpy's ReplayBuffer picks a minibatch one transition at a time in Python (about 6 ms for 256 on
this machine, as long as the SAC update itself); this buffer draws the indices at once, from its own
generator, whose state a checkpoint saves so that a resumed run draws the same minibatches.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from learners.quiet_d3rlpy import d3rlpy

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")


class TransitionBuffer:
    """A fixed-capacity ring of (observation, action, reward, next observation, terminal)."""

    def __init__(self, observation_size: int, action_size: int, capacity: int, seed: int = 0) -> None:
        self.capacity = capacity
        self.rng = np.random.default_rng(seed)
        self.data = {
            "observations": np.zeros((capacity, observation_size), np.float32),
            "actions": np.zeros((capacity, action_size), np.float32),
            "rewards": np.zeros((capacity, 1), np.float32),
            "next_observations": np.zeros((capacity, observation_size), np.float32),
            "terminals": np.zeros((capacity, 1), np.float32),
        }
        self.size = 0
        self.cursor = 0

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], seed: int = 0) -> TransitionBuffer:
        n = len(arrays["observations"])
        buffer = cls(arrays["observations"].shape[1], arrays["actions"].shape[1], n, seed)
        for name in FIELDS:
            buffer.data[name][:] = np.asarray(arrays[name], np.float32).reshape(n, -1)
        buffer.size = buffer.cursor = n
        return buffer

    def add(self, observation, action, reward: float, next_observation, terminal: bool) -> None:
        i = self.cursor % self.capacity
        for name, value in zip(
            FIELDS, (observation, action, reward, next_observation, terminal), strict=True
        ):
            self.data[name][i] = value
        self.cursor += 1
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> d3rlpy.dataset.TransitionMiniBatch:
        index = self.rng.integers(self.size, size=batch_size)
        picked = {name: self.data[name][index] for name in FIELDS}
        return d3rlpy.dataset.TransitionMiniBatch(
            observations=picked["observations"],
            actions=picked["actions"],
            rewards=picked["rewards"],
            next_observations=picked["next_observations"],
            next_actions=picked["actions"],  # only SARSA-style algorithms read it
            terminals=picked["terminals"],
            intervals=np.ones((batch_size, 1), np.float32),
            transitions=[],
        )

    def save(self, path: Path, contents: bool = True) -> None:
        """Save the sampling state, and the transitions too unless they are rebuilt from a log."""
        arrays = {k: v[: self.size] for k, v in self.data.items()} if contents else {}
        state = json.dumps(self.rng.bit_generator.state)
        np.savez(path, size=self.size, cursor=self.cursor, rng=state, **arrays)

    def load(self, path: Path) -> None:
        saved = np.load(path)
        self.size, self.cursor = int(saved["size"]), int(saved["cursor"])
        self.rng.bit_generator.state = json.loads(str(saved["rng"]))
        for name in FIELDS:
            if name in saved:
                self.data[name][: self.size] = saved[name]
