"""``lfbl-import``: turn a real car's ROS 2 bag or CSV log into an lfbl log the learners read."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from collectors.recorded.mapping import ImportMap, units_table
from lfbl_data.cli import Parser, add_set_argument, run_command
from lfbl_data.config import describe, load_config
from lfbl_data.files import json_safe

SOURCES = {
    "ros2": "a ROS 2 bag: its folder (metadata.yaml), or one .mcap or .db3 file; read without a ROS install",
    "csv": "a CSV file with a header row, one column per signal (empty cells where a signal has no sample)",
    "log": "a log lfbl-import wrote: its raw topics again, e.g. with a new mapping (the source not needed)",
}


def _parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="lfbl-import",
        description="Import a recorded drive into an lfbl log: resample the mapped signals onto one "
        "grid, cut episodes, derive x, u, v, y, ẏ through the vehicle geometry, keep the raw values.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="SOURCE")
    for name, what in SOURCES.items():
        sub = commands.add_parser(
            name,
            help=f"import {what.split(':')[0]}",
            description=f"Import {what}. The mapping file says where each quantity is and in which unit "
            "(examples: examples/import/*.toml).",
            epilog="mapping keys (in --map FILE.toml, or --set KEY=VALUE):\n"
            + "\n".join(describe(ImportMap()))
            + "\n\nunits:\n"
            + units_table(),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        sub.add_argument("source", type=Path, help="the bag or file to import")
        sub.add_argument("--map", required=True, type=Path, metavar="MAP.toml", help="the mapping file")
        sub.add_argument("--out", required=True, type=Path, metavar="LOG.mcap", help="the log to write")
        add_set_argument(sub, "mapping key, e.g. --set align.rate=100 (repeatable; applied after --map)")
        sub.add_argument("--overwrite", action="store_true", help="replace LOG.mcap if it exists")
        sub.add_argument("--json", action="store_true", help="print the import's summary as JSON")
    commands.add_parser("units", help="list the units a mapping may name")
    return parser


def _print_summary(summary: dict) -> None:
    samples = ", ".join(f"{name} {count:,}" for name, count in summary["samples"].items())
    lost = ", ".join(f"{count:,} {reason}" for reason, count in summary["lost"].items() if count)
    stale = ", ".join(f"{n} {c:,}" for n, c in summary["stale"].items() if c)
    print(f"read {samples} samples")
    print(
        f"{summary['grid']:,} grid times → {summary['episodes']} episodes, {summary['steps']:,} steps"
        + (f"; grid times left out: {lost}" if lost else "")
        + (f" (stale per signal: {stale})" if stale else "")
    )
    if summary["pedal_map"] is not None:
        fit = summary["pedal_map"]
        held = "" if fit["heldout_r2"] is None else f", held-out R² {fit['heldout_r2']:.3f}"
        fitted = f"RMSE {fit['rmse']:.3f} m/s², R² {fit['r2']:.3f}{held}"
        print(f"pedal map fitted on the training episodes: {fitted}")
    print(f"wrote {summary['path']} in {summary['seconds']:.2f} s")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    def run() -> None:
        if args.command == "units":
            print(units_table())
            return
        from collectors.recorded.import_log import import_recording

        mapping = load_config(ImportMap, args.map, args.overrides)
        command = f"lfbl-import {args.command} {args.source} --map {args.map}"
        summary = import_recording(args.command, args.source, mapping, args.out, args.overwrite, command)
        if args.json:
            print(json.dumps(json_safe(summary), indent=2))
        else:
            _print_summary(summary)
        for warning in summary["warnings"]:  # on stderr, so --json stays pure JSON
            print(f"lfbl-import: warning: {warning}", file=sys.stderr)

    return run_command("lfbl-import", run)


if __name__ == "__main__":
    raise SystemExit(main())
