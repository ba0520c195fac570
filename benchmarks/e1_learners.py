"""E1 learning quality: nominal, least squares, offline SAC, online SAC and oracle, per seed.

For each mismatch, one training log is collected (the nominal controller with wide exploration noise
on the applied input), then every learner is fitted and scored on the same held-out states and on the
noise-free E1 open-loop episode. Prints a table per mismatch (held-out LFBL loss, E1 return, gap
closed, wall time) and writes every number to --json.

    python benchmarks/e1_learners.py --seeds 5 --offline-steps 15000 --online-steps 15000
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from collectors.control.controller import ControllerConfig
from collectors.control.corrections import learned_controller
from learners.evaluate import compare, model_of, split_episodes
from learners.learner_folder import RunDir
from learners.lstsq import LstsqConfig, fit_lstsq
from learners.sac import Trainer
from learners.sac_config import SACConfig
from lfbl_data import read_log
from lfbl_data.config import load_config

MISMATCHES = {
    "l_r": ["model.l_r=0.5", "plant.l_r=1.0"],
    "l_r+gains+drag": [
        "model.l_r=0.5",
        "plant.l_r=1.0",
        "plant.accel_gain=0.8",
        "plant.slip_rate_gain=1.2",
        "plant.drag=0.1",
    ],
}
EXPLORATION = ["episodes=400", "seed=100", "exploration.input_noise=[0.3, 0.6]"]


def score(log, heldout, correction_path: Path) -> dict:
    controller = learned_controller(model_of(log), ControllerConfig(), correction_path, plant="bicycle")
    return compare(controller, log, heldout).as_dict()


def run_mismatch(name: str, overrides: list[str], args, tmp: Path) -> list[dict]:
    config = load_config(BicycleCollectConfig, overrides=[*overrides, *EXPLORATION])
    log = read_log(collect_bicycle(config, tmp / f"{name}.mcap", progress=False)["path"])
    rows = []
    train, heldout = split_episodes(log, 0.2, seed=0)
    began = time.perf_counter()
    correction, _ = fit_lstsq(train, log.episodes, model_of(log), log.dt, LstsqConfig())
    seconds = time.perf_counter() - began
    run = RunDir(tmp / name / "lstsq")
    run.write_json("correction.json", correction.to_json())
    rows.append({"learner": "lstsq", "seed": 0, "seconds": seconds, **score(log, heldout, run.correction)})
    for mode, steps in (("offline", args.offline_steps), ("online", args.online_steps)):
        for seed in range(args.seeds if steps else 0):
            sac = load_config(
                SACConfig,
                overrides=[
                    f'mode="{mode}"',
                    f"seed={seed}",
                    f"steps={steps}",
                    f"eval_every={max(steps // 10, 1)}",
                ],
            )
            out = tmp / name / f"sac-{mode}-{seed}"
            began = time.perf_counter()
            try:
                result = Trainer(sac, log, out).run(progress=False)
            except Exception as err:  # a diverged seed is a result, not a crash of the study
                rows.append({"learner": f"sac-{mode}", "seed": seed, "failed": repr(err)})
                continue
            seconds = time.perf_counter() - began
            rows.append(
                {
                    "learner": f"sac-{mode}",
                    "seed": seed,
                    "seconds": seconds,
                    "nan": not np.isfinite(result["heldout_loss"]),
                    **score(log, heldout, out / "correction.json"),
                }
            )
            r = rows[-1]
            print(
                f"  {name} sac-{mode} seed {seed}: {seconds:.0f} s, gap closed: E1 return "
                f"{100 * r['gap_closed_e1_return']:.1f} %, "
                f"held-out loss {100 * r['gap_closed_heldout_loss']:.1f} %",
                flush=True,
            )
    return rows


def print_table(name: str, rows: list[dict]) -> None:
    first = next(r for r in rows if "heldout_loss" in r)
    print(
        f"\nmismatch {name}: nominal held-out loss {first['heldout_loss']['nominal']:.3e}, "
        f"oracle {first['heldout_loss']['oracle']:.3e}; E1 return nominal "
        f"{first['e1_return']['nominal']:.2f}, oracle {first['e1_return']['oracle']:.2f}"
    )
    print(
        "| learner | seed | held-out loss | E1 return | gap closed (E1 return) | gap closed (loss) | wall s |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        if "failed" in r:
            print(f"| {r['learner']} | {r['seed']} | failed: {r['failed']} | | | | |")
            continue
        print(
            f"| {r['learner']} | {r['seed']} | {r['heldout_loss']['learned']:.3e} | "
            f"{r['e1_return']['learned']:.2f} | {100 * r['gap_closed_e1_return']:.1f} % | "
            f"{100 * r['gap_closed_heldout_loss']:.1f} % | {r['seconds']:.1f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--offline-steps", type=int, default=15000)
    parser.add_argument("--online-steps", type=int, default=15000)
    parser.add_argument("--mismatch", choices=[*MISMATCHES, "all"], default="all")
    parser.add_argument("--json", type=Path, default=Path("e1_learners.json"))
    args = parser.parse_args()
    names = list(MISMATCHES) if args.mismatch == "all" else [args.mismatch]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            results[name] = run_mismatch(name, MISMATCHES[name], args, Path(tmp))
            print_table(name, results[name])
    args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
