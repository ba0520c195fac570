"""The arguments several ``lfbl-learn`` commands share, and the checks of a resumed run's."""

from __future__ import annotations

import argparse
from pathlib import Path

from learners.learner_folder import RESUMABLE
from lfbl_data.config import ConfigError, load_config


def add_log_and_out(parser: argparse.ArgumentParser, logs_help: str = "") -> None:
    """--log (one log; with ``logs_help``, one or more), --out, --overwrite and --threads."""
    if logs_help:
        parser.add_argument("--log", required=True, type=Path, nargs="+", metavar="PATH", help=logs_help)
    else:
        parser.add_argument("--log", required=True, type=Path, metavar="PATH.mcap", help="log to learn from")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    add_overwrite(parser)
    add_threads(parser)


def add_threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--threads", type=int, metavar="N", help="torch threads (default 1: fastest while other work runs)"
    )


def add_memory(parser: argparse.ArgumentParser) -> None:
    from learners.streamed import MEMORY_GB

    parser.add_argument(
        "--memory",
        type=float,
        default=MEMORY_GB,
        metavar="GB",
        help=f"memory the log may take (default {MEMORY_GB:g}): a folder of logs larger than a quarter of "
        "it is learned from a file at a time",
    )


def check_memory(gb: float) -> float:
    if not 0.001 <= gb <= 1e6:
        raise ConfigError(f"--memory is in GB, from 0.001 to 1e6; got {gb}")
    return gb


def add_tasks(parser: argparse.ArgumentParser) -> None:
    from collectors.collection.tasks import add_task_argument

    add_task_argument(parser, "also score nominal, learned and oracle on this task")


def add_resumable(parser: argparse.ArgumentParser) -> None:
    """The arguments of a learner that checkpoints: a new run's log and folder, or --resume DIR."""
    parser.add_argument("--log", type=Path, metavar="PATH.mcap", help="log to learn from (not with --resume)")
    parser.add_argument("--out", type=Path, metavar="DIR", help="output folder (not with --resume)")
    parser.add_argument("--seed", type=int, help="overrides the config's seed")
    parser.add_argument(
        "--resume", type=Path, metavar="DIR", help="continue the run in DIR from its checkpoint"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_overwrite(parser)
    add_threads(parser)
    add_tasks(parser)


def add_overwrite(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a run already in --out (every file it wrote is deleted first)",
    )


def resumed_config(cls: type, folder: Path, overrides: list[str], may_change: tuple[str, ...]):
    """The config a run in ``folder`` began with, with ``overrides`` of the settings a resumed run may
    change (how long it trains, where); any other change is refused, since the checkpoint holds a run
    of the settings it began with (a resumed offline run has no online environment to restore)."""
    import dataclasses

    began = load_config(cls, folder / "config.toml")
    config = load_config(cls, folder / "config.toml", overrides)
    changed = [
        f"{f.name} {getattr(began, f.name)!r} → {getattr(config, f.name)!r}"
        for f in dataclasses.fields(cls)
        if f.name not in may_change and getattr(began, f.name) != getattr(config, f.name)
    ]
    if changed:
        raise ConfigError(
            f"--resume continues {folder} with the settings it began with; it may change only "
            f"{', '.join(may_change)}, not {'; '.join(changed)}: drop those settings, or start a new run "
            "with --log and --out"
        )
    return config


def resumable(args: argparse.Namespace, prog: str) -> None:
    """Refuse --resume mixed with a new run's arguments, or a new run without its log and folder."""
    if args.resume is not None:
        if args.log or args.out or args.config or args.overwrite:
            raise FileExistsError(
                "--resume DIR takes its log and config from DIR: drop --log, --out, --config, --overwrite"
            )
        if not (args.resume / "inputs.json").is_file():
            raise FileNotFoundError(f"cannot resume: {args.resume} is not an {prog} folder (no inputs.json)")
        from learners.learner_folder import learner_of

        learner, other = prog.split()[-1], learner_of(args.resume)
        if other not in (learner, "unknown"):
            raise FileExistsError(
                f"cannot resume: {args.resume} holds an lfbl-learn {other} run, not a {learner} run"
                + (
                    f": resume it with lfbl-learn {other} --resume {args.resume}"
                    if other in RESUMABLE
                    else ""
                )
            )
    elif args.log is None or args.out is None:
        raise FileNotFoundError(f"{prog} needs --log PATH.mcap and --out DIR (or --resume DIR)")
