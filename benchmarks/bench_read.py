"""MCAP → polars read throughput, cold and warm (Parquet cache), beside mcap's own message iteration.

Baseline, in the same run on the same file: iterating every message with mcap's NonSeekingReader
(log_time_order=False) and decoding nothing, the floor any reader built on the mcap package pays.
The baseline and the cold read are timed in turn, round after round, so each ratio compares runs
made a moment apart (the other core's load on a shared machine changes from one second to the
next); the rates are the rounds' medians, the ratio the median and range of the rounds' ratios.

    python benchmarks/bench_read.py [--episodes 400] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from mcap.reader import NonSeekingReader
from timing import best_of

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from lfbl_data import read_log
from lfbl_data.config import load_config
from lfbl_data.scan import ScanReport, checked_records


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=400, help="episodes of 250 steps in the test log")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of baseline and cold read")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        config = load_config(BicycleCollectConfig, overrides=[f"episodes={args.episodes}"])
        path = Path(collect_bicycle(config, Path(tmp) / "bench.mcap", progress=False)["path"])
        steps = read_log(path).steps.height

        def iterate_only():
            with open(path, "rb") as f:
                for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                    pass

        def walk_only():  # lfbl's CRC-checked record walk, payloads by channel, nothing parsed
            data = path.read_bytes()
            for _ in checked_records(data, ScanReport(file_size=len(data)), grouped=True):
                pass

        floors, walks, colds = [], [], []
        for _ in range(args.rounds):
            floors.append(timed(iterate_only))
            walks.append(timed(walk_only))
            colds.append(timed(lambda: read_log(path)))
        cache = Path(tmp) / "cache"
        read_log(path, cache_dir=cache)
        warm = best_of(5, lambda: read_log(path, cache_dir=cache))
        size = path.stat().st_size / 1e6
    floor, cold = statistics.median(floors), statistics.median(colds)
    ratios = [f / c for f, c in zip(floors, colds, strict=True)]
    print(f"log: {steps:,} steps, {size:.1f} MB, {args.rounds} rounds")
    print(f"mcap NonSeekingReader, iterate only (baseline): {steps / floor:>12,.0f} steps/s")
    walk = statistics.median(walks)
    print(
        f"lfbl record walk alone (CRCs, no parsing):       {steps / walk:>12,.0f} steps/s  "
        f"({floor / walk:.2f}× the baseline's rate)"
    )
    print(
        f"read_log cold (MCAP → polars):                   {steps / cold:>12,.0f} steps/s  "
        f"({statistics.median(ratios):.2f}× the baseline's rate; rounds {min(ratios):.2f}–{max(ratios):.2f}×)"
    )
    print(
        f"read_log warm (Parquet cache):                   {steps / warm:>12,.0f} steps/s  "
        f"({floor / warm:.1f}× the baseline's rate)"
    )


if __name__ == "__main__":
    main()
