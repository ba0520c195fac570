"""SAC gradient steps per second and time to 90 % / 99 % of the gap closed, beside least squares.

One E1 training log (400 episodes, exploration noise on the applied input); least squares is fitted
and timed, then offline SAC trains for --steps with a held-out evaluation every --eval-every steps.
The gap closed is measured on the held-out LFBL loss: (nominal − learner) / (nominal − oracle).

    python benchmarks/bench_learners.py [--steps 20000] [--eval-every 1000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.control.controller import ControllerConfig, LinearizingController
from learners.evaluate import model_of, one_step_loss, plant_of
from learners.lstsq import LstsqConfig, fit_lstsq
from learners.sac import Trainer
from learners.sac_config import SACConfig
from lfbl_data import read_log
from lfbl_data.config import load_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--eval-every", type=int, default=1000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(
            BicycleCollectConfig, overrides=["episodes=400", "exploration.input_noise=[0.3, 0.6]"]
        )
        log = read_log(collect_bicycle(config, Path(tmp) / "train.mcap", progress=False)["path"])
        sac = load_config(
            SACConfig,
            overrides=[
                f"steps={args.steps}",
                f"eval_every={args.eval_every}",
            ],
        )
        trainer = Trainer(sac, log, Path(tmp) / "sac")
        plant, model = plant_of(log), model_of(log)
        heldout = trainer.heldout
        nominal = one_step_loss(LinearizingController(model), plant, heldout, log.dt).mean()
        oracle = one_step_loss(LinearizingController(plant), plant, heldout, log.dt).mean()

        began = time.perf_counter()
        correction, _ = fit_lstsq(trainer.train_steps, log.episodes, model, log.dt, LstsqConfig())
        lstsq_seconds = time.perf_counter() - began
        lstsq = LinearizingController(model, ControllerConfig(), correction=correction)
        lstsq_gap = (nominal - one_step_loss(lstsq, plant, heldout, log.dt).mean()) / (nominal - oracle)

        trainer.run(progress=False)
        curve = pl.read_csv(Path(tmp) / "sac" / "metrics.csv").filter(pl.col("step") > 0)
    gap = (nominal - curve["heldout_loss"].to_numpy()) / (nominal - oracle)
    seconds = curve["wall_seconds"].to_numpy()
    rate = curve["step"][-1] / seconds[-1]
    print(f"least squares: fit {lstsq_seconds:.3f} s, gap closed {100 * lstsq_gap:.1f} % (held-out loss)")
    print(
        f"offline SAC:   {rate:.0f} gradient steps/s (with evaluations), "
        f"{args.steps} steps in {seconds[-1]:.0f} s"
    )
    for target in (0.9, 0.99):
        reached = np.flatnonzero(gap >= target)
        when = (
            f"{seconds[reached[0]]:.0f} s ({curve['step'][int(reached[0])]} steps)"
            if reached.size
            else "not reached"
        )
        ratio = f", {seconds[reached[0]] / lstsq_seconds:,.0f}× the least-squares fit" if reached.size else ""
        print(f"  {100 * target:.0f} % of the gap: {when}{ratio}")
    print(f"  best: {100 * gap.max():.1f} % of the gap")


if __name__ == "__main__":
    main()
