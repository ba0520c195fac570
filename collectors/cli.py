"""``lfbl-collect``: record bicycle and CarRacing episodes to MCAP logs, and repair cut logs."""

from __future__ import annotations

import argparse
import json
import typing
from pathlib import Path

from collectors.collect_bicycle import BicycleCollectConfig, PolicyName, collect_bicycle
from lfbl_data.cli import add_config_command, run_command
from lfbl_data.config import load_config
from lfbl_data.reader import recover


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lfbl-collect",
        description="Record plant episodes to MCAP logs (one /lfbl/step message per step).",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bicycle = add_config_command(
        commands,
        "bicycle",
        help="roll out the kinematic bicycle under the nominal linearizing controller and random v",
        description=(
            "Roll out the extended kinematic bicycle (RK4) under the feedback-linearizing controller "
            "of a (wrong) model, driven by a random virtual input v on a disc or by the linear "
            "planner (open loop, tracked, receding horizon) on a task (E1 by default), and log every "
            "step with the planner's references."
        ),
        config=BicycleCollectConfig(),
    )
    bicycle.add_argument(
        "--policy",
        choices=typing.get_args(PolicyName),
        help="virtual-input policy (overrides the config; see 'policy' below)",
    )
    bicycle.add_argument(
        "--controller",
        metavar="PATH",
        help="add the learned correction in PATH (a correction.json or its folder, from lfbl-learn)",
    )
    _add_run_arguments(bicycle)

    from collectors.collect_carracing import CarRacingCollectConfig

    racing = add_config_command(
        commands,
        "carracing",
        help="drive gymnasium's CarRacing (fast state mode) with random held commands (E2)",
        description="Drive CarRacing with a random pedal held for hold_steps steps (steer: pure pursuit "
        "of the centreline, zero, or random) and log the car's bicycle-equivalent state, the raw "
        "command and the track.",
        config=CarRacingCollectConfig(),
    )
    racing.add_argument("--policy", choices=("hold-random",), help="command policy (overrides the config)")
    _add_run_arguments(racing)

    fix = commands.add_parser(
        "recover",
        help="rewrite a log cut short by a crash (e.g. NAME.mcap.part) as a complete, indexed file",
        description="Copy every complete record of a cut log into a new, complete MCAP file.",
    )
    fix.add_argument("source", type=Path, help="the cut log")
    fix.add_argument("target", type=Path, help="the complete log to write")
    return parser


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, metavar="PATH.mcap", help="log file to write")
    parser.add_argument("--episodes", type=int, help="number of episodes (overrides the config)")
    parser.add_argument("--seed", type=int, help="run seed (overrides the config)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _overrides(args: argparse.Namespace) -> list[str]:
    """--set overrides plus the shortcut flags every collector shares."""
    overrides = list(args.overrides)
    if args.policy is not None:
        overrides.append(f'policy="{args.policy}"')
    if getattr(args, "controller", None) is not None:
        overrides.append(f"correction={json.dumps(str(args.controller))}")
    if args.episodes is not None:
        overrides.append(f"episodes={args.episodes}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.out.suffix != ".mcap":
        raise FileNotFoundError(f"--out must name an .mcap file, got '{args.out}'")
    return overrides


def _print_summary(summary: dict, out: Path) -> None:
    rate = summary["steps"] / summary["seconds"]
    print(
        f"wrote {summary['episodes']} episodes, {summary['steps']} steps to {summary['path']} "
        f"in {summary['seconds']:.2f} s ({rate:,.0f} steps/s); config in {out.with_suffix('.config.toml')}"
    )


def _collect_carracing(args: argparse.Namespace) -> None:
    from collectors.collect_carracing import CarRacingCollectConfig, collect_carracing

    config = load_config(CarRacingCollectConfig, args.config, _overrides(args))
    _print_summary(collect_carracing(config, args.out, progress=not args.quiet), args.out)


def _collect_bicycle(args: argparse.Namespace) -> None:
    config = load_config(BicycleCollectConfig, args.config, _overrides(args))
    summary = collect_bicycle(config, args.out, progress=not args.quiet)
    _print_summary(summary, args.out)


def _recover(args: argparse.Namespace) -> None:
    if not args.source.is_file():
        raise FileNotFoundError(f"log file '{args.source}' does not exist")
    report = recover(args.source, args.target)
    state = (
        "was complete" if report.complete else f"was cut after byte {report.bytes_read} of {report.file_size}"
    )
    print(f"{args.source} {state}; wrote {report.records} records to {args.target}")


def main() -> int:
    args = _parser().parse_args()
    handlers = {"bicycle": _collect_bicycle, "carracing": _collect_carracing, "recover": _recover}
    return run_command("lfbl-collect", lambda: handlers[args.command](args))


if __name__ == "__main__":
    raise SystemExit(main())
