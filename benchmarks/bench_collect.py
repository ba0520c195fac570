"""Bicycle collection throughput with logging, beside baselines measured in the same run.

- gymnasium loop: the plain ``env.step`` loop of BicycleEnv with a fixed action, no controller, no log;
- batched rollout: plant + linearizing controller + random v, all episodes stepping together, no log;
- mcap writer floor: mcap's Writer re-writing this log's own messages, already encoded (nothing else);
- lfbl ChunkWriter: lfbl's own chunk writer (lfbl_data/mcap_file.py) on the same encoded messages;
- lfbl-collect: the whole collector, rollout + encoding + MCAP writing;
- fanned out: the same episodes on 2 worker processes, one MCAP file each (``--workers 2``), process
  start-up included.

The mcap Writer, lfbl's ChunkWriter and lfbl-collect are timed in turn, round after round, so each
ratio compares runs made a moment apart (on a shared machine the other core's load changes from one
second to the next); the rates are the medians of the rounds, the ratios the median and range of
the rounds' ratios.

    python benchmarks/bench_collect.py [--episodes 256] [--rounds 5]
"""

from __future__ import annotations

import argparse
import functools
import io
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import NonSeekingReader
from mcap.writer import Writer
from timing import best_of

from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle, rollout_batches
from collectors.collection.fanout import plan_jobs, run_jobs
from collectors.control.controller import LinearizingController
from collectors.plants.bicycle import BicycleEnv
from lfbl_data.config import load_config
from lfbl_data.mcap_file import ChunkWriter


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def writer_floor(messages) -> None:
    """mcap's Writer on already encoded messages: the rate the collector is measured against."""
    writer = Writer(io.BytesIO(), chunk_size=64 * 1024)
    writer.start()
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = {t: writer.register_channel(t, "json", schema) for t in {t for t, _ in messages}}
    for topic, m in messages:
        writer.add_message(channels[topic], m.log_time, m.data, m.publish_time, m.sequence)
    writer.finish()


def chunk_writer(messages) -> None:
    """lfbl's own writer on the same messages, a chunk per 2,000 of them."""
    writer = ChunkWriter(io.BytesIO(), "bench", "bench")
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = {t: writer.register_channel(t, "json", schema) for t in {t for t, _ in messages}}
    for lo in range(0, len(messages), 2000):
        part = messages[lo : lo + 2000]
        writer.add_chunk(
            np.array([channels[t] for t, _ in part]),
            np.array([m.log_time for _, m in part]),
            [m.data for _, m in part],
        )
    writer.finish()


def baselines(config: BicycleCollectConfig) -> tuple[float, float]:
    """Steps/s of the plain gymnasium loop and of the batched rollout without a log."""
    env = BicycleEnv(params=config.plant)
    env.reset(seed=0)
    action = np.array([0.01, 0.0])
    gym_time = best_of(3, lambda: [env.step(action) for _ in range(20_000)])
    controller = LinearizingController(config.model, config.controller)
    rollout_time = best_of(3, lambda: [None for _ in rollout_batches(config, controller)])
    return 20_000 / gym_time, config.episodes * config.steps / rollout_time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256, help="episodes of 250 steps")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of Writer, ChunkWriter, collector")
    args = parser.parse_args()
    config = load_config(BicycleCollectConfig, overrides=[f"episodes={args.episodes}"])
    steps = args.episodes * config.steps
    gym_rate, rollout_rate = baselines(config)
    times: dict[str, list[float]] = {"floor": [], "chunk": [], "collect": []}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        collect_bicycle(config, out / "messages.mcap", progress=False)
        with open(out / "messages.mcap", "rb") as f:
            messages = [(c.topic, m) for _, c, m in NonSeekingReader(f).iter_messages(log_time_order=False)]
        for r in range(args.rounds):
            times["floor"].append(timed(lambda: writer_floor(messages)))
            times["chunk"].append(timed(lambda: chunk_writer(messages)))
            times["collect"].append(
                timed(functools.partial(collect_bicycle, config, out / f"{r}.mcap", progress=False))
            )
        jobs = plan_jobs(
            "bicycle", BicycleCollectConfig, None, [f"episodes={args.episodes}"], {}, 2, out / "fan"
        )
        fan_time = timed(lambda: run_jobs(jobs, 2, out / "fan", progress=False))
    median = {name: statistics.median(t) for name, t in times.items()}
    print(f"{args.episodes} episodes × {config.steps} steps = {steps:,} steps, {args.rounds} rounds")
    rows = [
        ("gymnasium env.step loop, no log (baseline)", gym_rate),
        ("batched rollout (plant + controller), no log", rollout_rate),
        ("mcap Writer alone, pre-encoded messages (floor)", steps / median["floor"]),
        ("lfbl ChunkWriter alone, the same messages", steps / median["chunk"]),
        ("lfbl-collect bicycle (rollout + encode + MCAP)", steps / median["collect"]),
        ("lfbl-collect bicycle --workers 2 (two files, once)", steps / fan_time),
    ]
    for name, rate in rows:
        print(f"{name:<50} {rate:>12,.0f} steps/s  {rate / gym_rate:6.2f}× baseline")
    for name, what in (
        ("collect", "lfbl-collect (rollout + encode + write)"),
        ("chunk", "lfbl's ChunkWriter alone"),
    ):
        ratios = [f / t for f, t in zip(times["floor"], times[name], strict=True)]
        print(
            f"{what} at {statistics.median(ratios):.2f}× the mcap Writer's own rate "
            f"(rounds: {min(ratios):.2f}–{max(ratios):.2f}×)"
        )


if __name__ == "__main__":
    main()
