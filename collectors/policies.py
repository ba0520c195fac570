"""Exploratory virtual-input policies.

A policy gives the virtual input v for a batch of episodes. Its randomness is drawn up front, per
episode, from that episode's own generator (:meth:`draw`), so an episode is reproduced by its seed
alone, whatever batch it ran in. Planner policies (closed loop in x) draw nothing and read x instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class VirtualInputPolicy(Protocol):
    def draw(self, rng: np.random.Generator, steps: int) -> np.ndarray:
        """This episode's random draws, shape (steps, 2)."""
        ...

    def __call__(self, k: int, x: np.ndarray, drawn: np.ndarray) -> np.ndarray:
        """v at step ``k`` for states x (n, 5), given each episode's draws at step k (n, 2)."""
        ...


def sample_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """n points uniform on the disc ‖v‖ ≤ radius."""
    angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, size=n))
    return np.stack([r * np.cos(angle), r * np.sin(angle)], axis=-1)


@dataclass(frozen=True)
class RandomBallPolicy:
    """v uniform on the disc ‖v‖ ≤ v_max, a fresh draw every ``hold_steps`` steps."""

    v_max: float = 1.0
    hold_steps: int = 1

    def draw(self, rng: np.random.Generator, steps: int) -> np.ndarray:
        holds = -(-steps // self.hold_steps)
        return np.repeat(sample_ball(rng, holds, self.v_max), self.hold_steps, axis=0)[:steps]

    def __call__(self, k: int, x: np.ndarray, drawn: np.ndarray) -> np.ndarray:
        return drawn
