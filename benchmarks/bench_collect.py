"""Bicycle collection throughput with logging, beside baselines measured in the same run.

- gymnasium loop: the plain ``env.step`` loop of BicycleEnv with a fixed action, no controller, no log;
- batched rollout: plant + linearizing controller + random v, all episodes stepping together, no log;
- mcap writer floor: mcap's Writer re-writing this log's own messages, already encoded (nothing else);
- lfbl ChunkWriter: lfbl's own chunk writer (lfbl_data/mcap_file.py) on the same encoded messages;
- lfbl-collect: the whole collector, rollout + encoding + MCAP writing;
- fanned out: the same episodes on 2 worker processes, one MCAP file each (``--workers 2``), process
  start-up included.

    python benchmarks/bench_collect.py [--episodes 256]
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import NonSeekingReader
from mcap.writer import Writer

from collectors.bicycle import BicycleEnv
from collectors.collect_bicycle import BicycleCollectConfig, collect_bicycle, rollout_batches
from collectors.controller import LinearizingController
from collectors.fanout import plan_jobs, run_jobs
from lfbl_data.config import load_config
from lfbl_data.mcap_file import ChunkWriter


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256, help="episodes of 250 steps")
    args = parser.parse_args()
    config = load_config(BicycleCollectConfig, overrides=[f"episodes={args.episodes}"])
    steps = args.episodes * config.steps

    env = BicycleEnv(params=config.plant)
    env.reset(seed=0)
    gym_steps = 20_000
    action = np.array([0.01, 0.0])
    gym_time = timed(lambda: [env.step(action) for _ in range(gym_steps)])

    controller = LinearizingController(config.model, config.controller)

    def batched():
        for _ in rollout_batches(config, controller):
            pass

    rollout_time = timed(batched)

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        collect_time = timed(lambda: collect_bicycle(config, path, progress=False))
        overrides = [f"episodes={args.episodes}"]
        jobs = plan_jobs("bicycle", BicycleCollectConfig, None, overrides, {}, 2, Path(tmp) / "fan")
        fan_time = timed(lambda: run_jobs(jobs, 2, Path(tmp) / "fan", progress=False))
        with open(path, "rb") as f:
            messages = [(c.topic, m) for _, c, m in NonSeekingReader(f).iter_messages(log_time_order=False)]

    def writer_floor():
        writer = Writer(io.BytesIO(), chunk_size=64 * 1024)
        writer.start()
        schema = writer.register_schema("s", "jsonschema", b"{}")
        channels = {t: writer.register_channel(t, "json", schema) for t in {t for t, _ in messages}}
        for topic, m in messages:
            writer.add_message(channels[topic], m.log_time, m.data, m.publish_time, m.sequence)
        writer.finish()

    def chunk_writer():  # lfbl's own writer on the same messages, a chunk per 2,000 of them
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

    floor_time = timed(writer_floor)
    chunk_time = timed(chunk_writer)
    print(f"{args.episodes} episodes × {config.steps} steps = {steps:,} steps")
    rows = [
        ("gymnasium env.step loop, no log (baseline)", gym_steps / gym_time),
        ("batched rollout (plant + controller), no log", steps / rollout_time),
        ("mcap Writer alone, pre-encoded messages (floor)", steps / floor_time),
        ("lfbl ChunkWriter alone, the same messages", steps / chunk_time),
        ("lfbl-collect bicycle (rollout + encode + MCAP)", steps / collect_time),
        ("lfbl-collect bicycle --workers 2 (two files)", steps / fan_time),
    ]
    base = rows[0][1]
    for name, rate in rows:
        print(f"{name:<50} {rate:>12,.0f} steps/s  {rate / base:6.2f}× baseline")
    print(
        f"lfbl-collect (rollout + encode + write) at {floor_time / collect_time:.2f}× the mcap Writer's "
        f"own rate; lfbl's ChunkWriter alone at {floor_time / chunk_time:.2f}×"
    )


if __name__ == "__main__":
    main()
