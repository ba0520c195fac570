"""``lfbl-collect``: record bicycle and CarRacing episodes to MCAP logs, the tyre car's drives as ROS 2
bags, and repair cut logs."""

from __future__ import annotations

import argparse
import json
import sys
import typing
from pathlib import Path

from collectors.collection.bicycle import BicycleCollectConfig, PolicyName, collect_bicycle
from lfbl_data.cli import Parser, add_config_command, run_command
from lfbl_data.config import ConfigError, load_config
from lfbl_data.recover import recover


def _parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="lfbl-collect",
        description="Record plant episodes to MCAP logs (one /lfbl/step message per step), or the tyre "
        "car's drives as ROS 2 bags.",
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

    _add_carracing(commands)
    _add_tyre(commands)

    fix = commands.add_parser(
        "recover",
        help="rewrite a log cut short by a crash (e.g. NAME.mcap.part) as a complete, indexed file",
        description="Copy every complete record of a cut log into a new, complete MCAP file.",
    )
    fix.add_argument("source", type=Path, help="the cut or damaged log")
    fix.add_argument("target", type=Path, help="the complete log to write")
    fix.add_argument("--overwrite", action="store_true", help="replace TARGET if it exists")
    return parser


def _add_carracing(commands: argparse._SubParsersAction) -> None:
    from collectors.collection.carracing import CarRacingCollectConfig

    racing = add_config_command(
        commands,
        "carracing",
        help="drive gymnasium's CarRacing (fast state mode) with random held commands (E2)",
        description="Drive CarRacing with a random pedal held for hold_steps steps (steer: pure pursuit "
        "of the centreline, zero, or random) and log the car's bicycle-equivalent state, the raw "
        "command and the track.",
        config=CarRacingCollectConfig(),
    )
    racing.add_argument(
        "--policy", choices=("hold-random", "stack", "pursuit"), help="command policy (overrides the config)"
    )
    racing.add_argument(
        "--controller",
        metavar="PATH",
        help="stack: add the learned correction in PATH (a correction.json or its folder, from lfbl-learn)",
    )
    racing.add_argument(
        "--preprocess", metavar="PATH", help="stack: the preprocessing net (model.pt2 or its folder)"
    )
    racing.add_argument(
        "--track-seeds",
        metavar="S,S,...|A-B",
        help="drive exactly these tracks, one episode each (e.g. 1000-1009 or 3,7,11)",
    )
    _add_run_arguments(racing)


def _add_tyre(commands: argparse._SubParsersAction) -> None:
    from collectors.recorded.tyre_drive import TyreDrive

    tyre = add_config_command(
        commands,
        "tyre",
        help="drive CommonRoad's car with Pacejka tyres, each drive recorded as a real car does (ROS 2 bags)",
        description="Drive CommonRoad's car with real tyres (its single-track drift or multi-body model, one "
        "of its parameter sets) through bends near its grip and record each drive as a real car records "
        "it: the ROS 2 bag DIR/car_NN (odometry, a biased IMU, Ackermann commands, jittered stamps, a "
        "dropout), their mapping DIR/import.toml for lfbl-import ros2, and each drive as an lfbl log "
        "from the simulator's own states (DIR/direct/).",
        config=TyreDrive(),
        example="model=mb",
    )
    tyre.add_argument("--out", required=True, type=Path, metavar="DIR", help="the folder to write")
    tyre.add_argument("--seed", type=int, help="the drives' seed (overrides the config)")
    tyre.add_argument("--cars", type=int, help="drives, one bag each (overrides the config)")
    tyre.add_argument("--quiet", action="store_true", help="no progress bar")
    tyre.add_argument("--overwrite", action="store_true", help="replace existing bags and logs in DIR")


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="PATH.mcap|DIR",
        help="log file to write; a folder with --workers/--vary (one file per worker, read as one log)",
    )
    parser.add_argument("--episodes", type=int, help="number of episodes (overrides the config)")
    parser.add_argument("--seed", type=int, help="run seed (overrides the config)")
    parser.add_argument(
        "--workers", type=int, default=1, help="worker processes, each writing its own DIR/part-NNN.mcap"
    )
    parser.add_argument(
        "--file-episodes",
        type=int,
        metavar="N",
        help="write a folder of files of at most N episodes each (a fleet's logs; a learner reads a "
        "folder larger than its --memory a file at a time)",
    )
    parser.add_argument(
        "--engine",
        choices=("local", "ray"),
        default="local",
        help="local: worker processes on this machine; ray: the shares as Ray tasks (a local Ray "
        "instance, or the cluster at RAY_ADDRESS, whose nodes must all see --out); both write the same files",
    )
    parser.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=[V1,...]",
        help="also collect each of these settings (repeatable: every combination), each into "
        "DIR/KEY=V/, e.g. --vary plant.l_r=[0.8,1.0,1.2]",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace existing output files (refused otherwise)"
    )


def _overrides(args: argparse.Namespace) -> list[str]:
    """--set overrides plus the shortcut flags every collector shares."""
    overrides = list(args.overrides)
    if args.policy is not None:
        overrides.append(f'policy="{args.policy}"')
    if getattr(args, "controller", None) is not None:
        overrides.append(f"correction={json.dumps(str(args.controller))}")
    if getattr(args, "preprocess", None) is not None:
        overrides.append(f"preprocess={json.dumps(str(args.preprocess))}")
    if getattr(args, "track_seeds", None) is not None:
        overrides.append(f"track_seeds={parse_seeds(args.track_seeds)}")
    if args.episodes is not None:
        overrides.append(f"episodes={args.episodes}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    fanned = _fanned(args)
    if args.workers < 1:
        raise ConfigError(f"--workers must be at least 1, got {args.workers}")
    if args.file_episodes is not None and not 1 <= args.file_episodes <= 10**9:
        raise ConfigError(f"--file-episodes must be at least 1, got {args.file_episodes}")
    if fanned and args.out.suffix == ".mcap":
        raise FileExistsError(
            "with --workers, --file-episodes, --vary or --engine ray, --out names a folder (got the file "
            f"'{args.out}')"
        )
    if not fanned and args.out.suffix != ".mcap":
        raise FileNotFoundError(
            f"--out must name an .mcap file (or a folder with --workers N), got '{args.out}'"
        )
    return overrides


def _fanned(args: argparse.Namespace) -> bool:
    """Whether the command writes a folder of files rather than one file."""
    return bool(args.workers > 1 or args.vary or args.engine == "ray" or args.file_episodes is not None)


def _fan_out(args: argparse.Namespace, kind: str, config_cls: type) -> bool:
    """Run a --workers/--vary collection; False when the command asked for one file."""
    from collectors.collection.fanout import parse_vary, plan_jobs, run_jobs

    if not _fanned(args):
        return False
    vary = parse_vary(args.vary)
    jobs = plan_jobs(
        kind, config_cls, args.config, _overrides(args), vary, args.workers, args.out, args.overwrite,
        args.file_episodes,
    )  # fmt: skip
    if args.engine == "ray":
        from collectors.collection.cluster import check_storage

        check_storage(args.out)
    summary = run_jobs(jobs, args.workers, args.out, progress=not args.quiet, engine=args.engine)
    rate = summary["steps"] / summary["seconds"]
    print(
        f"wrote {summary['episodes']} episodes, {summary['steps']} steps in {summary['files']} files under "
        f"{args.out} in {summary['seconds']:.2f} s ({rate:,.0f} steps/s) with {args.workers} worker(s); "
        "read a folder as one log with read_log(DIR) or --log DIR"
    )
    return True


def parse_seeds(text: str) -> list[int]:
    """``1000-1009`` or ``3,7,11`` (or both, comma-separated) → the list of seeds."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            first, sep, last = part.strip().partition("-")
            if sep and int(last) < int(first):
                raise ConfigError(
                    f"--track-seeds '{part}' is an empty range: write it low-high, e.g. 1000-1009"
                )
            seeds += list(range(int(first), int(last) + 1)) if sep else [int(first)]
    except ValueError:
        raise ConfigError(f"--track-seeds '{text}' is not a list like 1000-1009 or 3,7,11") from None
    if len(seeds) > 1_000_000:
        raise ConfigError(f"--track-seeds '{text}' names {len(seeds):,} tracks; at most 1,000,000")
    return seeds


CLIPPED_WARNING = 0.5
"""Warn when more than this fraction of the logged steps had their input clipped."""


def _print_summary(summary: dict, out: Path) -> None:
    rate = summary["steps"] / summary["seconds"]
    print(
        f"wrote {summary['episodes']} episodes, {summary['steps']} steps to {summary['path']} "
        f"in {summary['seconds']:.2f} s ({rate:,.0f} steps/s); config in {out.with_suffix('.config.toml')}"
    )
    clipped = summary.get("clipped_steps", 0) / max(summary["steps"], 1)
    if clipped > CLIPPED_WARNING:
        print(
            f"lfbl-collect: warning: the limits clipped the input on {100 * clipped:.0f} % of the steps: "
            "the controller (or its correction) asks for more than the plant takes; check limits.* and "
            "the correction",
            file=sys.stderr,
        )


def _collect(args: argparse.Namespace, kind: str, config_class: type, collect) -> None:
    """One collector's command: fanned out (--workers, --vary, --engine) or in this process."""
    if _fan_out(args, kind, config_class):
        return
    config = load_config(config_class, args.config, _overrides(args))
    summary = collect(config, args.out, progress=not args.quiet, overwrite=args.overwrite)
    _print_summary(summary, args.out)


def _collect_carracing(args: argparse.Namespace) -> None:
    from collectors.collection.carracing import CarRacingCollectConfig, collect_carracing

    _collect(args, "carracing", CarRacingCollectConfig, collect_carracing)


def _collect_bicycle(args: argparse.Namespace) -> None:
    _collect(args, "bicycle", BicycleCollectConfig, collect_bicycle)


def _collect_tyre(args: argparse.Namespace) -> None:
    from collectors.recorded.tyre_drive import MAPPING, TyreDrive, collect_tyre

    if args.out.suffix == ".mcap":
        raise FileExistsError(f"--out names the folder the bags go into, got the file '{args.out}'")
    overrides = list(args.overrides)
    overrides += [f"seed={args.seed}"] if args.seed is not None else []
    overrides += [f"cars={args.cars}"] if args.cars is not None else []
    config = load_config(TyreDrive, args.config, overrides)
    summary = collect_tyre(config, args.out, progress=not args.quiet, overwrite=args.overwrite)
    logs = f", their lfbl logs from the simulator in {args.out / 'direct'}" if config.simulator_logs else ""
    print(
        f"wrote {summary['bags']} bag{'s' if summary['bags'] > 1 else ''} of {config.seconds:g} s of vehicle "
        f"{config.vehicle} ({config.model}) "
        f"in {args.out}{logs} in {summary['seconds']:.1f} s; import each with lfbl-import ros2 BAG "
        f"--map {args.out / MAPPING} --out LOG.mcap; config in {args.out / 'config.toml'}"
    )


def _recover(args: argparse.Namespace) -> None:
    report = recover(args.source, args.target, overwrite=args.overwrite)
    state = (
        "was complete" if report.complete else f"was cut after byte {report.bytes_read} of {report.file_size}"
    )
    if report.damage:
        state += f" and damaged in {len(report.damage)} place(s), left out ({report.damage[0]})"
    if report.bad_indexes:
        state += f"; the message indexes of {len(report.bad_indexes)} chunk(s) were wrong: written anew"
    print(
        f"{args.source} {state}; wrote the {report.records} records that passed their checks to {args.target}"
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    handlers = {
        "bicycle": _collect_bicycle,
        "carracing": _collect_carracing,
        "tyre": _collect_tyre,
        "recover": _recover,
    }
    return run_command("lfbl-collect", lambda: handlers[args.command](args))


if __name__ == "__main__":
    raise SystemExit(main())
