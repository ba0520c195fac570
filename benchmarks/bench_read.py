"""MCAP → polars read throughput, cold and warm (Parquet cache), beside mcap's own message iteration.

Baseline, in the same run on the same file: iterating every message with mcap's NonSeekingReader
(log_time_order=False) and decoding nothing, the floor any reader built on the mcap package pays.

    python benchmarks/bench_read.py [--episodes 400]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from mcap.reader import NonSeekingReader
from timing import best_of

from collectors.collect_bicycle import BicycleCollectConfig, collect_bicycle
from lfbl_data import read_log
from lfbl_data.config import load_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=400, help="episodes of 250 steps in the test log")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(BicycleCollectConfig, overrides=[f"episodes={args.episodes}"])
        path = Path(collect_bicycle(config, Path(tmp) / "bench.mcap", progress=False)["path"])
        steps = read_log(path).steps.height

        def iterate_only():
            with open(path, "rb") as f:
                for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                    pass

        cache = Path(tmp) / "cache"
        floor = best_of(3, iterate_only)
        cold = best_of(3, lambda: read_log(path))
        read_log(path, cache_dir=cache)
        warm = best_of(5, lambda: read_log(path, cache_dir=cache))
        size = path.stat().st_size / 1e6
        print(f"log: {steps:,} steps, {size:.1f} MB")
        print(f"mcap NonSeekingReader, iterate only (baseline): {steps / floor:>12,.0f} steps/s")
        print(
            f"read_log cold (MCAP → polars):                   {steps / cold:>12,.0f} steps/s  "
            f"({floor / cold:.2f}× the baseline's rate)"
        )
        print(
            f"read_log warm (Parquet cache):                   {steps / warm:>12,.0f} steps/s  "
            f"({floor / warm:.1f}× the baseline's rate)"
        )


if __name__ == "__main__":
    main()
