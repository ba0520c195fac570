"""A fleet's folder read two ways, per 10⁶ steps: whole (``read_log``, the baseline) against the first
pass of a learner that streams (``LogFiles.open``: each file decoded once, checked, and copied to a
Parquet spool that later passes read back), timed in turn round after round on the same files; and
what the spool's copy costs per file, lz4 (what it writes) beside polars' default zstd.

    python benchmarks/bench_folder_read.py --folder DIR [--rounds 3]

``DIR``: a folder of logs, e.g. ``bench_scale.py --keep``'s (the first ``--files`` files are linked
into a temporary folder, so a 10⁸-step fleet can be read 10⁷ steps at a time).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from lfbl_data import read_log
from lfbl_data.folder import LogFiles
from lfbl_data.reader import read_log_file


def timed(fn) -> float:
    began = time.perf_counter()
    fn()
    return time.perf_counter() - began


def first_pass(folder: Path) -> None:
    with tempfile.TemporaryDirectory() as spool:
        LogFiles.open(folder, cache_dir=Path(spool))


def copy_costs(files: list[Path]) -> dict[str, float]:
    """Seconds per file to write each file's steps as Parquet with lz4 and with zstd."""
    times: dict[str, list[float]] = {"lz4": [], "zstd": []}
    with tempfile.TemporaryDirectory() as tmp:
        for f in files:
            steps = read_log_file(f).steps
            for compression, spent in times.items():
                write = lambda c=compression: steps.write_parquet(Path(tmp) / "s.parquet", compression=c)  # noqa: E731, B023
                spent.append(timed(write))
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, required=True)
    parser.add_argument("--files", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    files = sorted(args.folder.glob("*.mcap"))[: args.files]
    if args.files < 1 or args.rounds < 1 or not files:
        parser.error(f"--folder {args.folder} holds no .mcap files, or --files/--rounds is below 1")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for f in files:
            (folder / f.name).symlink_to(f.resolve())
        steps = read_log(folder).steps.height
        rates: dict[str, list[float]] = {"whole": [], "first pass": []}
        for _ in range(args.rounds):
            rates["whole"].append(timed(lambda: read_log(folder)) / steps * 1e6)
            rates["first pass"].append(timed(lambda: first_pass(folder)) / steps * 1e6)
    whole, streamed = (statistics.median(rates[k]) for k in ("whole", "first pass"))
    ratios = [b / a for a, b in zip(rates["whole"], rates["first pass"], strict=True)]
    print(f"{len(files)} files, {steps:,} steps, median of {args.rounds} rounds (s per 10⁶ steps):")
    print(f"  read_log whole (baseline)          {whole:6.2f}")
    print(f"  first pass, lz4 spool              {streamed:6.2f}   {statistics.median(ratios):.2f}× "
          f"(rounds {min(ratios):.2f}–{max(ratios):.2f})")  # fmt: skip
    costs = copy_costs(files[:10])
    per_file = steps / len(files) / 1e6
    print(f"  the copy's write per 10⁶ steps: lz4 {costs['lz4'] / per_file:.2f}, zstd (polars' default) "
          f"{costs['zstd'] / per_file:.2f}  (median of 10 files)")  # fmt: skip


if __name__ == "__main__":
    main()
