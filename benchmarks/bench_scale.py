"""How reading and learning grow with a log's size: a fleet's folder of logs, 10⁵ → 10⁸ steps.

Each size is collected as a folder of files of 400 episodes (10⁵ steps) each (``--workers 2
--file-episodes 400``, the random bicycle policy), then, each in a fresh process so its peak memory is
its own: the read (``read_log`` of the folder where its frame fits in memory, else the first pass
over its files, ``LogFiles.open``), and ``lfbl-learn lstsq``, ``direct`` and ``sac`` at their
defaults (``--memory 4``). Per command: wall time, peak resident memory, and the peak over the steps
frame's size (measured on the read, or extrapolated from one file's frame where the log is not read
whole). Time per 10⁶ steps shows whether the cost is linear in the steps.

    python benchmarks/bench_scale.py [--steps 100000 1000000 10000000 100000000] [--keep DIR]
        [--learners lstsq direct sac]

``--keep DIR`` keeps the collected folders in DIR and reuses one already there.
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
import json, resource, sys, tempfile, time
from pathlib import Path
from lfbl_data import read_log
from lfbl_data.folder import LogFiles
start = time.perf_counter()
if sys.argv[2] == "whole":
    log = read_log(sys.argv[1])
    rows, frame = log.steps.height, log.steps.estimated_size()
else:  # the first pass of a learner that streams, its Parquet spool deleted after
    with tempfile.TemporaryDirectory() as spool:
        files = LogFiles.open(Path(sys.argv[1]), Path(spool))
    rows = files.rows
    first = read_log(files.files[0]).steps
    frame = first.estimated_size() / first.height * rows
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"seconds": seconds, "peak": peak, "frame": frame, "rows": rows}))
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
WHOLE_READ_UP_TO = 10_000_000
"""Larger logs are not read whole here (a 10⁸-step frame is 14.5 GB): the first pass is timed instead."""


def child(code: str, *args: str) -> dict:
    result = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
    if result.returncode:
        raise SystemExit(f"{args}: {result.stderr.strip().splitlines()[-1]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def collect(logs: Path, steps: int) -> float:
    if logs.is_dir() and any(logs.glob("*.mcap")):
        return float("nan")  # kept from an earlier run
    start = time.perf_counter()
    subprocess.run(
        [
            sys.executable, "-m", "collectors.cli", "bicycle", "--out", str(logs), "--workers", "2",
            "--file-episodes", "400", "--episodes", str(steps // 250), "--seed", "0", "--quiet",
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )  # fmt: skip
    return time.perf_counter() - start


def gb(n: float) -> str:
    return f"{n / 1e9:.2f} GB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[100_000, 1_000_000, 10_000_000])
    parser.add_argument("--learners", nargs="+", default=["lstsq", "direct", "sac"])
    parser.add_argument("--keep", type=Path, help="keep (and reuse) the collected folders here")
    args = parser.parse_args()
    print(f"{'steps':>11}  {'command':<18} {'wall s':>8} {'s/10⁶':>7} {'peak':>9} {'peak/frame':>10}")
    for steps in args.steps:
        with tempfile.TemporaryDirectory() as tmp:
            root = args.keep or Path(tmp)
            logs = root / f"log{steps}"
            collected = collect(logs, steps)
            read = child(READ, str(logs), "whole" if steps <= WHOLE_READ_UP_TO else "pass")
            size = sum(f.stat().st_size for f in logs.glob("*.mcap"))
            print(
                f"{steps:>11,}  files {gb(size)} in {len(list(logs.glob('*.mcap')))} files, steps frame "
                f"{gb(read['frame'])}; collected in {collected:.1f} s",
                flush=True,
            )
            rows = [("read_log" if steps <= WHOLE_READ_UP_TO else "first pass", read)]
            print(_line(steps, *rows[0], read["frame"]), flush=True)
            for learner in args.learners:
                out = Path(tmp) / learner
                learned = child(
                    LEARN, learner, "--log", str(logs), "--out", str(out), "--set", "seed=0", "--quiet"
                )
                print(_line(steps, f"lfbl-learn {learner}", learned, read["frame"]), flush=True)


def _line(steps: int, name: str, measured: dict, frame: float) -> str:
    per = measured["seconds"] / steps * 1e6
    return (
        f"{steps:>11,}  {name:<18} {measured['seconds']:8.1f} {per:7.1f} {gb(measured['peak']):>9} "
        f"{measured['peak'] / frame:9.2f}×"
    )


if __name__ == "__main__":
    main()
