"""What the step topic's JSON costs against a fixed-layout binary encoding of the same fields.

A question for the log contract, not a feature: the binary layout here (a 4-byte header, then every
field at its natural alignment, as ROS 2 CDR lays out a message of fixed-size fields) is written only
by this script. On the 64,000 steps of the collector's default 256 episodes it times, for each
encoding of ``/lfbl/step`` (the other topics stay JSON):

- encoding the steps (lfbl: polars ``json_encode``; binary: one numpy structured array);
- decoding them (lfbl: polars ``read_ndjson`` against the step schema; binary: ``np.frombuffer``);
- the whole collection (rollout, encoding, lfbl's chunk writer) and mcap's Writer on the same
  messages, already encoded: the ratio the log contract's target is set on;
- mcap's NonSeekingReader iterating the file, and lfbl's CRC-checked record walk over it.

Each line is the median of the rounds; every round times both encodings, one after the other.

    python benchmarks/bench_step_encoding.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import polars as pl
from bench_collect import writer_floor
from mcap.reader import NonSeekingReader

import lfbl_data.encode as encode
from collectors.collect_bicycle import BicycleCollectConfig, collect_bicycle
from lfbl_data import schema
from lfbl_data.config import load_config
from lfbl_data.scan import ChunkPayloads, ScanReport, checked_records

FIELDS = [("episode", "<i8"), ("step", "<i8"), ("t", "<f8")]
FIELDS += [(f"{g}.{f}", "<f8") for g, fields in schema.STEP_GROUPS.items() for f in fields]
FIELDS += [("clipped", "u1"), ("speed_guard", "u1")]
BINARY = np.dtype([("header", "<u4"), *FIELDS])
JSON_STEPS = encode._steps


def binary_steps(batch, valid, rows) -> list[bytes]:
    record = np.zeros(len(rows.step), BINARY)
    record["header"] = 0x0100  # CDR's little-endian encapsulation
    record["episode"], record["step"], record["t"] = rows.episode, rows.step, rows.step * batch.dt
    for group, fields in schema.STEP_GROUPS.items():
        values = getattr(batch, group)[valid]
        for i, field in enumerate(fields):
            record[f"{group}.{field}"] = values[:, i]
    record["clipped"], record["speed_guard"] = batch.clipped[valid], batch.speed_guard[valid]
    data, size = record.tobytes(), BINARY.itemsize
    return [data[i : i + size] for i in range(0, len(data), size)]


def step_payloads(path: Path) -> list[bytes]:
    data = path.read_bytes()
    step = schema.CHANNEL_IDS[schema.STEP_TOPIC]
    chunks = checked_records(data, ScanReport(file_size=len(data)), grouped=True)
    return [p for _, r in chunks if isinstance(r, ChunkPayloads) for p in r.by_channel.get(step, [])]


DECODERS = {
    "json": lambda lines: pl.read_ndjson(b"\n".join(lines), schema=schema.step_polars_schema()),
    "binary": lambda lines: pl.from_numpy(np.frombuffer(b"".join(lines), BINARY)[[n for n, _ in FIELDS]]),
}


def timed(fn, *args, **kwargs) -> float:
    start = time.perf_counter()
    fn(*args, **kwargs)
    return time.perf_counter() - start


def iterate_only(path: Path) -> None:
    with open(path, "rb") as f:
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            pass


def encoded_messages(path: Path) -> list:
    with open(path, "rb") as f:
        return [(c.topic, m) for _, c, m in NonSeekingReader(f).iter_messages(log_time_order=False)]


def one_round(config, out: Path, r: int, times: defaultdict) -> None:
    """Collect, write with mcap, iterate, walk and decode once with each step encoding."""
    for name, steps in (("json", JSON_STEPS), ("binary", binary_steps)):
        encode._steps = steps
        path = out / f"{name}-{r}.mcap"
        times[name, COLLECT].append(timed(collect_bicycle, config, path, progress=False))
        times[name, WRITER].append(timed(writer_floor, encoded_messages(path)))
        times[name, ITERATE].append(timed(iterate_only, path))
        times[name, WALK].append(timed(step_payloads, path))
        lines = step_payloads(path)
        times[name, DECODE].append(timed(DECODERS[name], lines))
        times[name, BYTES].append(statistics.mean(map(len, lines)))
    encode._steps = JSON_STEPS


COLLECT, WRITER = "collection (rollout + encode + write)", "mcap Writer, messages pre-encoded"
ITERATE, WALK = "mcap NonSeekingReader, iterate only", "lfbl record walk (CRCs checked)"
DECODE, BYTES = "decode the steps", "bytes a step"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds, each timing both encodings")
    args = parser.parse_args()
    config = load_config(BicycleCollectConfig, overrides=["episodes=256"])
    times: defaultdict = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            one_round(config, Path(tmp), r, times)
    median = {key: statistics.median(values) for key, values in times.items()}
    print(f"/lfbl/step encodings, {config.episodes * config.steps:,} steps, median of {args.rounds} rounds")
    print(f"{'':<42}{'JSON (lfbl)':>14}{'binary':>14}")
    for what in (BYTES, COLLECT, WRITER, ITERATE, WALK, DECODE):
        unit = "" if what == BYTES else " s"
        print(f"{what:<42}{median['json', what]:>12.3f}{unit:<2}{median['binary', what]:>12.3f}{unit:<2}")
    for name in ("json", "binary"):
        read = median[name, WALK] + median[name, DECODE]
        print(
            f"{name}: collection at {median[name, WRITER] / median[name, COLLECT]:.2f}× the Writer's rate; "
            f"record walk + step decoding at {median[name, ITERATE] / read:.2f}× the iterate-only rate"
        )


if __name__ == "__main__":
    main()
