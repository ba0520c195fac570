"""How reading and learning grow with a log's size: 10⁵, 10⁶, 10⁷ steps.

Each size is collected with ``--workers 2`` (a folder of two logs, the random bicycle policy, 250
steps an episode), then, each in a fresh process so its peak memory is its own: ``read_log`` of the
folder (time, peak resident memory, the steps frame's size in memory), and ``lfbl-learn lstsq`` and
``lfbl-learn direct`` on it (time, peak memory). The goal the log contract sets: reading's peak
memory at most 2× the steps frame, time linear in steps.

    python benchmarks/bench_scale.py [--steps 100000 1000000 10000000] [--direct-steps 1000000]
        [--direct-set max_epochs=2 polish_iterations=0]

``--direct-set`` passes settings to ``lfbl-learn direct`` (its epochs pass over every step, so a
10⁷-step log at the default 300 epochs takes hours: fewer epochs bound it).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

READ = """
import json, resource, sys, time
from lfbl_data import read_log
start = time.perf_counter()
log = read_log(sys.argv[1])
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
frame = log.steps.estimated_size()
print(json.dumps({"seconds": seconds, "peak": peak, "frame": frame, "rows": log.steps.height}))
"""
BASELINE = """
import json, resource
import lfbl_data, polars, numpy, learners.cli
print(json.dumps({"peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""
LEARN = """
import json, resource, runpy, sys, time
sys.argv = ["lfbl-learn", *sys.argv[1:]]
start = time.perf_counter()
try:
    runpy.run_module("learners.cli", run_name="__main__")
except SystemExit as end:
    assert not end.code, end.code
seconds = time.perf_counter() - start
print(json.dumps({"seconds": seconds, "peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def child(code: str, *args: str) -> dict:
    result = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if result.returncode:
        raise SystemExit(f"{args}: {result.stderr.strip().splitlines()[-1]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def collect(folder: Path, steps: int) -> float:
    episodes = steps // 250
    start = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "collectors.cli",
            "bicycle",
            "--out",
            str(folder / "log"),
            "--workers",
            "2",
            "--episodes",
            str(episodes),
            "--seed",
            "0",
            "--quiet",
        ],
        check=True,
    )
    return time.perf_counter() - start


def gb(n: float) -> str:
    return f"{n / 1e9:.2f} GB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[100_000, 1_000_000, 10_000_000])
    parser.add_argument("--direct-steps", type=int, default=1_000_000, help="largest log direct learns from")
    parser.add_argument("--direct-set", nargs="*", default=[], help="lfbl-learn direct settings: KEY=VALUE")
    args = parser.parse_args()
    base = child(BASELINE)["peak"]
    print(f"a process with lfbl imported: {gb(base)} resident")
    for steps in args.steps:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            collected = collect(folder, steps)
            logs = folder / "log"
            size = sum(f.stat().st_size for f in logs.glob("*.mcap"))
            read = child(READ, str(logs))
            per = read["seconds"] / steps * 1e6
            beyond = (read["peak"] - base) / read["frame"]
            line = (
                f"{steps:>11,} steps: collect {collected:7.1f} s, files {gb(size)}; "
                f"read_log {read['seconds']:6.2f} s ({per:.2f} s per 10⁶), peak {gb(read['peak'])}, "
                f"frame {gb(read['frame'])} ({beyond:.2f}× the frame beyond the imports)"
            )
            print(line, flush=True)
            learners = ["lstsq"] + (["direct"] if steps <= args.direct_steps else [])
            for learner in learners:
                argv = [learner, "--log", str(logs), "--out", str(folder / learner), "--set", "seed=0"]
                if learner == "direct":
                    argv += [*(x for setting in args.direct_set for x in ("--set", setting)), "--quiet"]
                learned = child(LEARN, *argv)
                print(
                    f"{'':>19}lfbl-learn {learner}: {learned['seconds']:7.1f} s, peak {gb(learned['peak'])}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
