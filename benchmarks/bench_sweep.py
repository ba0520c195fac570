"""Sweep wall time with 1 and 2 local workers (and the Ray engine with 2), on the same sweep.

The sweep: offline SAC on a small E1 log, 2 settings × 4 seeds of --steps gradient steps each. Every
trial runs torch on one thread, so the trials give the same numbers on any engine; the ratio is the
speedup of running them side by side.

    python benchmarks/bench_sweep.py [--steps 1500] [--ray]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from learners.sweep_engines import run_sweep
from lfbl_data.config import load_config

SWEEP = """
learner = "sac"
log = "{log}"
seeds = [0, 1, 2, 3]
[base]
steps = {steps}
eval_every = {steps}
checkpoint_every = {steps}
[grid]
initial_temperature = [0.1, 0.3]
"""


def timed(sweep: Path, out: Path, engine: str, workers: int) -> float:
    began = time.perf_counter()
    trials = run_sweep(sweep, out, engine=engine, workers=workers, progress=False)
    assert (trials["status"] == "ok").all(), trials
    return time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500, help="SAC gradient steps per trial")
    parser.add_argument("--ray", action="store_true", help="also time the Ray engine with 2 workers")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        config = load_config(
            BicycleCollectConfig, overrides=["episodes=100", "exploration.input_noise=[0.3,0.6]"]
        )
        collect_bicycle(config, tmp / "train.mcap", progress=False)
        sweep = tmp / "sweep.toml"
        sweep.write_text(SWEEP.format(log=tmp / "train.mcap", steps=args.steps))
        one = timed(sweep, tmp / "one", "local", 1)
        two = timed(sweep, tmp / "two", "local", 2)
        print(f"8 trials of {args.steps} offline SAC steps each:")
        print(f"  local engine, 1 worker (baseline)   {one:7.1f} s   1.00×")
        print(f"  local engine, 2 workers             {two:7.1f} s   {one / two:.2f}× faster")
        if args.ray:
            ray = timed(sweep, tmp / "ray", "ray", 2)
            print(f"  Ray Tune engine, 2 workers          {ray:7.1f} s   {one / ray:.2f}× faster")


if __name__ == "__main__":
    main()
