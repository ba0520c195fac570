"""Planning tasks as data: a TOML file names a task (start, goal, waypoints, duration) that learners
and reports score controllers on, beside the paper's E1.

A task file holds a ``name``, the episode's ``steps`` and a ``[task]`` table of
:class:`collectors.collection.bicycle.TaskConfig` keys::

    name = "stop-left"
    steps = 300                        # 6 s at dt = 0.02
    [task]
    start = [0.0, 0.0, 1.5708, 1.0, 0.0]
    goal = [-4.0, 6.0]
    goal_velocity = [0.0, 0.0]
"""

from __future__ import annotations

import argparse
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

from collectors.collection.bicycle import TaskConfig
from lfbl_data.config import ConfigError, Domain, load_config, read_toml


@dataclass(frozen=True)
class TaskFile:
    """A task to score controllers on (the default is the paper's E1)."""

    name: str = "E1"
    """how reports and evaluation.json name the task (default: the file's name)"""
    steps: Annotated[int, Domain(ge=2, le=1_000_000)] = 250
    """the episode's length in plant steps (250 × 0.02 s = E1's 5 s)"""
    task: TaskConfig = TaskConfig()

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.name):
            raise ValueError(
                f"task name {self.name!r} is not a plain name (it names the task's files under report/ and "
                "its key in evaluation.json): use letters, digits, '.', '_' and '-', a letter or digit first"
            )
        self.task.check_waypoints(self.steps)


E1 = TaskFile()


def load_task(path: str | Path) -> TaskFile:
    """A task file, its name defaulting to the file's stem.

    Raises:
        ConfigError: an unknown key, a value out of its domain, or a file that is not TOML.
    """
    path = Path(path)
    try:
        task = load_config(TaskFile, path)
        table = read_toml(path, "task file")
    except ConfigError as error:  # several files may be given: name the one at fault
        raise ConfigError(f"task file {path}: {error}") from None
    if "task" not in table:  # the defaults are E1's: it would be E1 under another name
        raise ConfigError(
            f"task file {path} has no [task] table (start, goal, ...): a task file names a task; see "
            "tasks/*.toml"
        )
    if task.name == "E1" and path.stem != "e1":
        task = replace(task, name=path.stem)
    return task


def add_task_argument(parser: argparse.ArgumentParser, what: str) -> None:
    """``--task TASK.toml`` (repeatable) into ``args.tasks``; ``what`` says what is done with each."""
    parser.add_argument(
        "--task",
        dest="tasks",
        type=Path,
        action="append",
        default=[],
        metavar="TASK.toml",
        help=f"{what} (repeatable; tasks/*.toml; E1 always)",
    )


def load_tasks(paths: list[Path] | tuple[Path, ...]) -> tuple[TaskFile, ...]:
    """Task files in order, refusing two of the same name (their results would overwrite each other);
    a file equal to E1 (tasks/e1.toml) is E1, which is always scored."""
    tasks = tuple(t for t in (load_task(p) for p in paths) if t != E1)  # E1 itself: scored anyway
    names = [t.name for t in tasks]
    if repeated := sorted({n for n in names if names.count(n) > 1 or n == "E1"}):
        raise ConfigError(
            f"two tasks are named {repeated[0]!r} (E1 is always scored): give each its own name"
        )
    return tasks
