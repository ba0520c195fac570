"""What each CarRacing driver costs per step, beside the pursuit baseline's cost in the same run.

Both drive the same track (seed 3) for the same steps in fast state mode; the env's own step is
timed apart and subtracted, and the first step (where the stack compiles its QP) is printed apart, so
the figures are the policy's own cost (planning, tracking, the
linearizing controller, the pedal net for the stack; the aim point and the speed profile for pursuit).
The stack's reference is built once per track, at reset: its cost is printed per line, the racing
line's as the baseline.

    python benchmarks/bench_drivers.py [--steps 1000] [--preprocess runs/e3/learn/preprocess]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from collectors.collection.carracing import DRIVERS, CarRacingCollectConfig
from collectors.plants.carracing import StateCarRacing, car_state, lag_state, track_centerline
from lfbl_data.config import as_override, load_config

FIXTURE_NET = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "pedal_net.pt2"


def per_step(policy: str, steps: int, preprocess: Path, *overrides: str) -> tuple[float, float, float]:
    """(policy seconds per step after the first, env seconds per step, the first step's policy
    seconds: the stack builds and compiles its planner's QP there, once per process) over one drive
    of ``steps`` steps."""
    config = load_config(
        CarRacingCollectConfig,
        overrides=[f'policy="{policy}"', as_override("preprocess", str(preprocess)), *overrides],
    )
    driver = DRIVERS[policy](config)
    env = StateCarRacing()
    env.reset(seed=3)
    driver.reset(3, track_centerline(env))
    policy_time = env_time = first = 0.0
    command = np.zeros(3)
    for k in range(steps):
        x, ydot, extra = car_state(env)
        began = time.perf_counter()
        command = driver(k, x, ydot, lag_state(command, extra)).command
        stepped = time.perf_counter()
        _, _, done, _, _ = env.step(np.asarray(command, dtype=np.float32))
        if k == 0:
            first = stepped - began
        else:
            policy_time += stepped - began
        env_time += time.perf_counter() - stepped
        if done:
            break
    return policy_time / max(k, 1), env_time / (k + 1), first


def reference_seconds(line: str, repeats: int = 3) -> float:
    """Seconds to build the stack's reference (its line and speed profile) for track seed 3."""
    import dataclasses

    from collectors.racing.reference import TrackReference
    from collectors.racing.stack_config import StackConfig

    env = StateCarRacing()
    env.reset(seed=3)
    centre, config = track_centerline(env), dataclasses.replace(StackConfig(), line=line)
    TrackReference(centre, config)  # the first build imports torch for the fastest line
    began = time.perf_counter()
    for _ in range(repeats):
        TrackReference(centre, config)
    return (time.perf_counter() - began) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--preprocess", type=Path, default=FIXTURE_NET, help="the stack's pedal net")
    args = parser.parse_args()
    pursuit, env, _ = per_step("pursuit", args.steps, args.preprocess)
    stack, _, first = per_step("stack", args.steps, args.preprocess)
    free, _, _ = per_step("stack", args.steps, args.preprocess, "stack.reference_weight = 0.0")
    print(f"env.step (fast mode), for scale        {1e3 * env:7.3f} ms/step")
    print(f"pursuit baseline (baseline)            {1e3 * pursuit:7.3f} ms/step   1.0×")
    print(f"linearized stack (plan, track, FL, net) {1e3 * stack:6.3f} ms/step  {stack / pursuit:5.1f}×")
    print(f"  its first step (imports cvxpy, compiles the planner's QP once) {1e3 * first:.0f} ms")
    print(
        f"  … with no reference term (reference_weight 0) {1e3 * free:6.3f} ms/step  {free / pursuit:5.1f}×"
    )
    racing, fastest = reference_seconds("racing"), reference_seconds("fastest")
    ratio = fastest / racing
    print(f"the stack's reference per track, racing line (baseline) {1e3 * racing:7.1f} ms   1.0×")
    print(f"the stack's reference per track, fastest line           {1e3 * fastest:7.1f} ms  {ratio:5.0f}×")


if __name__ == "__main__":
    main()
