"""Format 2's JSON steps beside format 3's ROS 2 CDR steps: size, CPU time to collect and to read.

Format 3 writes ``/lfbl/step`` as CDR (:mod:`lfbl_data.cdr`); format 2 wrote it as JSON, encoded by
polars' ``json_encode`` and parsed by ``read_ndjson``. This script puts format 2's step encoding back
for its JSON rounds (the reader still reads format 2), so both formats are written and read by
today's code and differ only in the step encoding. On the collector's default 256 episodes it times,
each round both formats one after the other:

- the whole collection (rollout + encoding + writing), in CPU-seconds per 10⁶ steps (the writer
  thread's included), and in wall time against mcap's Writer on the same messages, already encoded;
- ``read_log`` cold, in CPU-seconds per 10⁶ steps, and against mcap's NonSeekingReader iterating
  the same file (decoding nothing), the ratio the log contract's goal is set on.

    python benchmarks/bench_step_encoding.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import polars as pl
from bench_collect import writer_floor
from mcap.reader import NonSeekingReader

import lfbl_data.encode as encode
from collectors.collection.bicycle import BicycleCollectConfig, collect_bicycle
from lfbl_data import read_log, schema
from lfbl_data.config import load_config

CDR_STEPS = encode._steps


def json_steps(batch, valid, rows) -> list[bytes]:
    """Format 2's /lfbl/step: one JSON object a step, groups as sub-objects, encoded by polars."""
    columns = {"episode": rows.episode, "step": rows.step, "t": rows.step * batch.dt}
    for group, fields in schema.STEP_GROUPS.items():
        values = getattr(batch, group)[valid]
        columns[group] = pl.DataFrame({f: values[:, i] for i, f in enumerate(fields)}).to_struct()
    columns |= {"clipped": batch.clipped[valid], "speed_guard": batch.speed_guard[valid]}
    return encode.json_payloads(pl.DataFrame(columns))


@contextlib.contextmanager
def step_format(name: str):
    """Write /lfbl/step as format 3 does (``cdr``) or as format 2 did (``json``)."""
    if name == "cdr":
        yield
        return
    spec = schema.TOPICS[schema.STEP_TOPIC]
    legacy = schema.STEP_MESSAGE.json_schema
    schema.TOPICS[schema.STEP_TOPIC] = schema.TopicSchema(
        legacy["title"], "jsonschema", json.dumps(legacy).encode(), "json"
    )
    encode._steps = json_steps
    try:
        yield
    finally:
        schema.TOPICS[schema.STEP_TOPIC], encode._steps = spec, CDR_STEPS


def cpu(fn, *args, **kwargs) -> tuple[float, float]:
    """(wall seconds, CPU seconds of every thread of this process)."""
    wall, used = time.perf_counter(), time.process_time()
    fn(*args, **kwargs)
    return time.perf_counter() - wall, time.process_time() - used


def iterate_only(path: Path) -> None:
    with open(path, "rb") as f:
        for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            pass


def encoded_messages(path: Path) -> list:
    with open(path, "rb") as f:
        return [(c.topic, m) for _, c, m in NonSeekingReader(f).iter_messages(log_time_order=False)]


def one_round(config, out: Path, r: int, times: defaultdict) -> None:
    for name in ("json", "cdr"):
        path = out / f"{name}-{r}.mcap"
        with step_format(name):
            times[name, "collect"].append(cpu(collect_bicycle, config, path, progress=False))
        times[name, "writer"].append(cpu(writer_floor, encoded_messages(path)))
        times[name, "iterate"].append(cpu(iterate_only, path))
        times[name, "read"].append(cpu(read_log, path))
        times[name, "bytes"].append((path.stat().st_size, 0.0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds, each timing both formats")
    args = parser.parse_args()
    config = load_config(BicycleCollectConfig, overrides=["episodes=256"])
    steps = config.episodes * config.steps
    times: defaultdict = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            one_round(config, Path(tmp), r, times)

    def median(name: str, what: str, part: int) -> float:
        return statistics.median(t[part] for t in times[name, what])

    def ratio(name: str, base: str, what: str) -> str:
        ratios = [b[0] / w[0] for b, w in zip(times[name, base], times[name, what], strict=True)]
        return f"{statistics.median(ratios):.2f}× (rounds {min(ratios):.2f}–{max(ratios):.2f}×)"

    per = 1e6 / steps
    print(f"{steps:,} steps (bicycle, random v), median of {args.rounds} rounds")
    print(f"{'':<52}{'format 2 (JSON)':>17}{'format 3 (CDR)':>17}")
    rows = [
        ("file size [bytes a step]", lambda n: median(n, "bytes", 0) / steps),
        ("collection [CPU-s per 10⁶ steps]", lambda n: median(n, "collect", 1) * per),
        ("collection [wall s per 10⁶ steps]", lambda n: median(n, "collect", 0) * per),
        ("read_log cold [CPU-s per 10⁶ steps]", lambda n: median(n, "read", 1) * per),
        ("mcap NonSeekingReader, iterate only [CPU-s per 10⁶]", lambda n: median(n, "iterate", 1) * per),
    ]
    for label, value in rows:
        print(f"{label:<52}{value('json'):>17.2f}{value('cdr'):>17.2f}")
    for name, title in (("json", "format 2"), ("cdr", "format 3")):
        print(
            f"{title}: read_log cold at {ratio(name, 'iterate', 'read')} the iterate-only rate; "
            f"collection at {ratio(name, 'writer', 'collect')} the mcap Writer's rate"
        )


if __name__ == "__main__":
    main()
