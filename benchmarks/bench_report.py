"""lfbl-report on a run folder of 1,000,000 logged steps (target ≤ 30 s), beside reading the log alone.

The run folder holds one training log of --episodes × 250 steps and a least-squares learner; the
report replays nominal, oracle and learned controllers and draws every figure. Cold: no Parquet
cache yet; warm: the second report, reading the log from the cache.

    python benchmarks/bench_report.py [--episodes 4000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from analysis.report import build_report
from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from learners.evaluate import model_of
from learners.learner_folder import RunDir
from learners.lstsq import LstsqConfig, fit_lstsq
from lfbl_data import read_log
from lfbl_data.config import load_config


def timed(fn) -> float:
    began = time.perf_counter()
    fn()
    return time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        config = load_config(
            BicycleCollectConfig,
            overrides=[f"episodes={args.episodes}", "exploration.input_noise=[0.3, 0.6]"],
        )
        path = Path(collect_bicycle(config, run / "logs" / "train.mcap", progress=False)["path"])
        log = read_log(path)
        correction, _ = fit_lstsq(log.steps, log.episodes, model_of(log), log.dt, LstsqConfig())
        learner = RunDir(run / "learn" / "lstsq")
        learner.write_config(LstsqConfig())
        learner.write_json("correction.json", correction.to_json())
        read = timed(lambda: read_log(path))
        cold = timed(lambda: build_report(run))
        warm = timed(lambda: build_report(run))
        print(
            f"run folder: {log.steps.height:,} logged steps ({path.stat().st_size / 1e6:.0f} MB), 1 learner"
        )
        print(f"read_log alone, cold (baseline)   {read:6.1f} s")
        print(f"lfbl-report, cold (builds cache)  {cold:6.1f} s   {cold / read:5.2f}× the baseline")
        print(f"lfbl-report, warm (Parquet cache) {warm:6.1f} s   {warm / read:5.2f}× the baseline")


if __name__ == "__main__":
    main()
