"""CarRacing steps/s: gymnasium's default env (renders 96×96 pixels every step) against lfbl's fast
state mode (same physics, no render) in the same run, and collection with MCAP logging.

    python benchmarks/bench_carracing.py [--steps 500]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing
from collectors.plants.carracing import StateCarRacing
from lfbl_data.config import load_config


def rate(env, steps: int, seed: int = 0) -> float:
    env.reset(seed=seed)
    actions = (
        np.random.default_rng(seed).uniform([-1, 0, 0], [1, 0.3, 0.1], size=(steps, 3)).astype(np.float32)
    )
    began = time.perf_counter()
    for action in actions:
        env.step(action)
    return steps / (time.perf_counter() - began)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500, help="steps of the default env (fast: 10×)")
    args = parser.parse_args()
    default = rate(gym.make("CarRacing-v3").unwrapped, args.steps)
    fast = rate(StateCarRacing(), 10 * args.steps)
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(CarRacingCollectConfig, overrides=["episodes=10", "steps=1000"])
        summary = collect_carracing(config, Path(tmp) / "bench.mcap", progress=False)
    logged = summary["steps"] / summary["seconds"]
    print(f"CarRacing-v3 default (pixels every step), baseline {default:>9,.0f} steps/s   1.0×")
    print(f"StateCarRacing fast mode (no render)             {fast:>9,.0f} steps/s  {fast / default:5.1f}×")
    print(
        f"lfbl-collect carracing (fast mode + MCAP log)     {logged:>9,.0f} steps/s  {logged / default:5.1f}×"
    )


if __name__ == "__main__":
    main()
