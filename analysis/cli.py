"""``lfbl-report``: summarize recorded logs (figures and run reports grow here)."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

from analysis.summary import format_summary, summarize
from lfbl_data import read_log
from lfbl_data.cli import run_command


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lfbl-report",
        description=(
            "Summarize lfbl MCAP logs: episodes, steps, clipping, the V → 0 guard and the discrete "
            "LFBL loss ‖B̄v − H‖² per step. Figures and run-folder reports are not built yet."
        ),
    )
    parser.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap", help="logs to summarize")
    parser.add_argument("--cache", type=Path, metavar="DIR", help="keep a Parquet copy of each log here")
    parser.add_argument("--json", action="store_true", help="print the numbers as JSON")
    return parser


def _report(args: argparse.Namespace) -> None:
    results = {}
    for i, path in enumerate(args.logs):
        if i and not args.json:
            print()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            log = read_log(path, cache_dir=args.cache)
        for warning in caught:
            print(f"lfbl-report: warning: {warning.message}")
        results[str(path)] = summarize(log)
        if not args.json:
            print(format_summary(path, results[str(path)]))
    if args.json:
        print(json.dumps(results, indent=2))


def main() -> int:
    args = _parser().parse_args()
    return run_command("lfbl-report", lambda: _report(args))


if __name__ == "__main__":
    raise SystemExit(main())
